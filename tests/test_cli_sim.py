"""`hil-mock sim` and `hil-mock plot` on the command line."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from hil_mock.cli import build_parser, main

REQUIRED = {"funnel_held", "axes", "edges", "leader_in_front", "max_wheel_torque_nm", "sim_s", "wall_s"}


def test_sim_writes_the_json_report_and_prints_a_table(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "r.json"
    trace = tmp_path / "t.jsonl"
    rc = main(
        [
            "sim",
            "--scenario",
            "paper-experiment",
            "--duration",
            "5",
            "--json",
            str(out),
            "--trace",
            str(trace),
        ]
    )
    assert rc == 0
    report = json.loads(out.read_text())
    assert set(report) >= REQUIRED
    assert report["sim_s"] == pytest.approx(5.0)
    assert set(report["axes"]["1x"]) >= {"max_abs_eta_last10s_m", "min_funnel_margin", "settling_time_s"}
    assert set(report["edges"]["0-3"]) >= {"final_error_m", "max_error_rotation_m"}
    printed = capsys.readouterr().out
    assert "funnel held: True" in printed and "0-3" in printed
    assert trace.read_text().startswith('{"meta": ')


def test_sim_options_reach_the_simulator(tmp_path: Path) -> None:
    out = tmp_path / "r.json"
    argv = [
        "sim",
        "--scenario",
        "paper-experiment",
        "--duration",
        "2",
        "--rate",
        "50",
        "--controller",
        "ft",
        "--delay",
        "0.02",
        "--loss",
        "0.1",
        "--seed",
        "7",
        "--json",
        str(out),
        "--quiet",
    ]
    assert main(argv) == 0
    r = json.loads(out.read_text())
    assert r["controller"] == "ft" and r["control_hz"] == 50.0
    assert r["network"] == {"delay_s": 0.02, "jitter_s": 0.0, "loss": 0.1, "seed": 7}
    assert r["ticks"] == 101


def test_check_fails_when_a_claim_is_false(tmp_path: Path) -> None:
    # 3 s are too short for the shape to converge: "shape_converged" is false
    argv = ["sim", "--scenario", "paper-experiment", "--duration", "3", "--quiet", "--check"]
    assert main(argv) == 1


def test_sim_rejects_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", "--scenario", "no-such-scenario"]) == 2
    assert "neither a shipped scenario" in capsys.readouterr().err
    with pytest.raises(SystemExit) as info:  # a usage error of the parser (hil_mock/options.py)
        main(["sim", "--scenario", "paper-experiment", "--loss", "1.5", "--duration", "1"])
    assert info.value.code == 2
    assert "--loss: expected a number with 0 <= value < 1" in capsys.readouterr().err
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\nrobots: 3\n")
    assert main(["sim", "--scenario", str(bad)]) == 2
    assert "robots" in capsys.readouterr().err


def test_subcommands_register_themselves() -> None:
    parser = build_parser()
    args = parser.parse_args(["sim", "--scenario", "paper-experiment"])
    assert callable(args.func)
    with pytest.raises(SystemExit):
        parser.parse_args([])


def test_console_script_entry_point(tmp_path: Path) -> None:
    out = tmp_path / "r.json"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "hil_mock.cli",
            "sim",
            "--scenario",
            "paper-experiment",
            "--duration",
            "1",
            "--json",
            str(out),
            "--quiet",
        ],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    assert json.loads(out.read_text())["funnel_held"] is True


def test_plot_from_sim_and_from_a_trace(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    trace = tmp_path / "t.jsonl"
    assert (
        main(
            [
                "sim",
                "--scenario",
                "paper-experiment",
                "--duration",
                "4",
                "--trace",
                str(trace),
                "--plot",
                str(tmp_path / "a"),
                "--quiet",
            ]
        )
        == 0
    )
    # (no funnels_zoom.png: the run is shorter than the zoom window 3 / k_ρ = 50 s)
    names = {"trajectories.png", "distances_angles.png", "funnels.png", "torques.png"}
    assert {p.name for p in (tmp_path / "a").iterdir()} == names
    report = tmp_path / "r.json"
    assert main(["plot", "--trace", str(trace), "--out", str(tmp_path / "b"), "--json", str(report)]) == 0
    assert {p.name for p in (tmp_path / "b").iterdir()} == names
    assert json.loads(report.read_text())["funnel_held"] is True
    for p in (tmp_path / "b").iterdir():
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plot_without_matplotlib_says_how_to_get_it(monkeypatch: pytest.MonkeyPatch) -> None:
    import builtins

    from hil_mock import plot

    real_import = builtins.__import__

    def no_matplotlib(name: str, *args: object, **kwargs: object) -> object:
        if name == "matplotlib" or name.startswith("matplotlib."):
            raise ImportError("no matplotlib")
        return real_import(name, *args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(builtins, "__import__", no_matplotlib)
    with pytest.raises(RuntimeError, match=r"formation-onboard\[plot\]"):
        plot.require_matplotlib()
    assert main(["sim", "--scenario", "paper-experiment", "--plot", "/nonexistent"]) == 2


def test_the_core_does_not_import_matplotlib() -> None:
    code = (
        "import sys; import hil_mock.sim, hil_mock.report, hil_mock.cli, hil_mock.plot; "
        "print('matplotlib' in sys.modules)"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True
    )
    assert proc.stdout.strip() == "False"


# --- every numeric option is finite and in a stated range (one line, never a traceback) -------------------

BAD_SIM_OPTIONS: list[tuple[str, str, str]] = [
    ("--duration", "inf", "0 < value <= 100000"),  # raised OverflowError
    ("--duration", "-1", "0 < value <= 100000"),  # exited 0 with "funnel held: True" after no tick
    ("--duration", "0", "0 < value <= 100000"),
    ("--duration", "nan", "0 < value <= 100000"),
    ("--duration", "1e6", "0 < value <= 100000"),
    ("--rate", "1e9", "1 <= value <= 1000"),  # ran for ever
    ("--rate", "0", "1 <= value <= 1000"),
    ("--rate", "-inf", "1 <= value <= 1000"),
    ("--physics-hz", "10", "1000 <= value <= 100000"),
    ("--physics-hz", "1e12", "1000 <= value <= 100000"),
    ("--delay", "-1", "0 <= value <= 10"),
    ("--delay", "inf", "0 <= value <= 10"),
    ("--jitter", "nan", "0 <= value <= 10"),
    ("--loss", "1", "0 <= value < 1"),
    ("--loss", "-0.1", "0 <= value < 1"),
    ("--seed", "-1", "0 <= value <= 9223372036854775807"),
    ("--seed", "1" + "0" * 5000, "0 <= value <= 9223372036854775807"),
    ("--seed", "1.5", "an integer"),
    ("--disturbance", "inf", "0 <= value <= 1000"),
    ("--disturbance", "-1", "0 <= value <= 1000"),
]


@pytest.mark.timeout(120)
@pytest.mark.parametrize(
    ("option", "value", "expected"), BAD_SIM_OPTIONS, ids=[f"{o}={v[:8]}" for o, v, _ in BAD_SIM_OPTIONS]
)
def test_sim_numeric_options_are_bounded(
    option: str, value: str, expected: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as info:
        main(["sim", "--scenario", "paper-experiment", "--duration", "1", "--quiet", f"{option}={value}"])
    assert info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert err.startswith(f"hil-mock sim: error: argument {option}: expected "), err
    assert expected in err and len(err) < 300


@pytest.mark.timeout(120)
def test_sim_bad_option_from_the_shell_is_one_line() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "hil_mock.cli", "sim", "--scenario", "paper-experiment", "--rate", "1e9"],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip() == (
        "hil-mock sim: error: argument --rate: expected a number with 1 <= value <= 1000 "
        "(Hz: the control loop's rates), got '1e9' (see --help)"
    )
    assert proc.stdout == ""


def test_sim_options_at_their_limits_run(tmp_path: Path) -> None:
    out = tmp_path / "r.json"
    argv = ["sim", "--scenario", "paper-experiment", "--duration", "0.05", "--rate", "1000"]
    assert (
        main([*argv, "--physics-hz", "1000", "--loss", "0", "--seed", "0", "--json", str(out), "--quiet"])
        == 0
    )
    assert json.loads(out.read_text())["control_hz"] == 1000.0
