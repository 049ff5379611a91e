"""The scenario matrix (hil_mock.matrix, ``hil-mock matrix``) and the robust controller's acceptance on the
scenario library: sensors on, 30 ms ± 10 ms delay, 2 % loss, 100 Hz, several seeds."""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import pytest

from hil_mock.cli import main
from hil_mock.matrix import (
    CONDITIONS,
    Case,
    CellResult,
    cases,
    format_matrix,
    passes,
    run_matrix,
)
from onboard.fleetfile import load_scenario

LIBRARY = ("wedge-5", "chain-4", "rhombus-steps")
SEEDS = (0, 1, 2)


def cell(scenario: str, mode: str, seed: int, *, held: bool = True, rel: float | None = 0.004) -> CellResult:
    return CellResult(
        case=Case(scenario, mode, "delay+loss", seed),
        funnel_held=held,
        min_margin=0.5 if held else -0.2,
        edge_err_m=None if rel is None else rel * 0.9,
        edge_err_rel=rel,
        max_torque_nm=0.3,
        settled_s=9.0,
        leader_in_front=True,
        shaped_ticks=100,
        stale_ticks=0,
        wall_s=1.0,
    )


def test_library_shapes() -> None:
    """At least a 5-robot shape, a chain of 3 or more hops, a leader profile with steps in its turn rate."""
    wedge = load_scenario("wedge-5")
    assert len(wedge.robots) == 5
    chain = load_scenario("chain-4")
    assert chain.shape.edges == ((0, 1), (1, 2), (2, 3))  # 3 hops
    for name in ("chain-4", "rhombus-steps"):
        segs = load_scenario(name).leader.segments
        steps = [
            b
            for a, b in itertools.pairwise(segs)
            if b.omega_radps != a.omega_radps + a.domega_radps2 * (b.t_start_s - a.t_start_s)
        ]
        assert len(steps) >= 3, name
    for name in LIBRARY:
        cfg = load_scenario(name)
        assert cfg.controller.mode == "robust" and cfg.rates.control_hz == 100
        assert 40 <= cfg.duration_s <= 60


def test_table_groups_seeds_and_shows_the_worst() -> None:
    rs = [cell("chain-4", "robust", s, rel=r) for s, r in zip(SEEDS, (0.002, 0.006, 0.004), strict=True)]
    rs += [cell("chain-4", "paper", 0, held=False, rel=None)]
    text = format_matrix(rs)
    lines = text.splitlines()
    assert len(lines) == 4  # header, rule, one row per (scenario, mode, condition)
    assert "0.60%" in lines[2] and "5.40 mm" in lines[2] and " yes " in lines[2]
    assert "NO" in lines[3] and "no formed turn" in lines[3]
    assert passes(rs[1]) and not passes(rs[3]) and not passes(cell("x", "robust", 0, rel=0.011))


def test_cases_and_conditions() -> None:
    got = cases(["chain-4"], ["robust"], ["ideal", "delay+loss"], [0, 1])
    assert [(c.condition, c.seed) for c in got] == [
        ("ideal", 0),
        ("ideal", 1),
        ("delay+loss", 0),
        ("delay+loss", 1),
    ]
    assert CONDITIONS["delay+loss"] == {"sensors": True, "delay_s": 0.02, "jitter_s": 0.02, "loss": 0.02}
    with pytest.raises(ValueError, match="unknown condition"):
        cases(["chain-4"], conditions=["fog"])


def test_matrix_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "m.json"
    rc = main(
        ["matrix", "--scenarios", "chain-4", "--conditions", "ideal", "--duration", "3", "--workers", "2",
         "--json", str(out)]
    )  # fmt: skip
    assert rc == 0
    text = capsys.readouterr().out
    assert "chain-4" in text and "paper" in text and "robust" in text and "(2 runs" in text
    data = json.loads(out.read_text())
    assert {d["case"]["mode"] for d in data} == {"paper", "robust"}
    assert main(["matrix", "--scenarios", "nope"]) == 2


# --- the acceptance ---------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def library_runs() -> list[CellResult]:
    todo = cases(LIBRARY, ["robust"], ["delay+loss"], SEEDS)
    todo += cases(LIBRARY, ["paper"], ["delay+loss"], [0])
    return run_matrix(todo, workers=2)


@pytest.mark.slow
@pytest.mark.parametrize("scenario", LIBRARY)
def test_robust_holds_on_the_library(library_runs: list[CellResult], scenario: str) -> None:
    """Robust mode, sensors on, 30 ± 10 ms, 2 % loss, 100 Hz, three seeds: every η inside its funnel, the
    worst edge error while turning ≤ 1 % of the edge length, the leader in front."""
    mine = [r for r in library_runs if r.case.scenario == scenario and r.case.mode == "robust"]
    assert len(mine) == len(SEEDS)
    print("\n" + format_matrix(mine))
    for r in mine:
        assert r.funnel_held, r
        assert r.leader_in_front, r
        assert r.edge_err_rel is not None and r.edge_err_rel <= 0.01, r
        assert math.isfinite(r.settled_s)


@pytest.mark.slow
def test_paper_mode_on_the_library_is_reported(library_runs: list[CellResult]) -> None:
    """The same cells with the law as printed: run and reported, not asserted (it fails in places)."""
    paper = [r for r in library_runs if r.case.mode == "paper"]
    assert len(paper) == len(LIBRARY)
    print("\n" + format_matrix(paper))


@pytest.mark.timeout(120)
@pytest.mark.parametrize(
    ("option", "value"),
    [("--rate", "1e9"), ("--rate", "0"), ("--duration", "inf"), ("--duration", "-1"), ("--workers", "0"),
     ("--workers", "100000")],
)  # fmt: skip
def test_matrix_numeric_options_are_bounded(
    option: str, value: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as info:
        main(["matrix", "--scenarios", "chain-4", "--conditions", "ideal", option, value])
    assert info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith(
        f"hil-mock matrix: error: argument {option}: expected"
    )


@pytest.mark.timeout(120)
@pytest.mark.parametrize(
    ("args", "what"),
    [(("--seeds", "-1"), "--seeds"), (("--seeds", "1e3"), "--seeds"), (("--set", "k_s=inf"), "--set"),
     (("--set", "k_s"), "--set"), (("--set", "bogus=1"), "--set"), (("--set", "m_s=9.5"), "--set"),
     (("--set", "k_s=5"), "controller.k_s: expected a value with 0 < value < 1")],
)  # fmt: skip
def test_matrix_list_options_are_checked(
    args: tuple[str, str], what: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["matrix", "--scenarios", "chain-4", "--conditions", "ideal", *args]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and what in err, err
