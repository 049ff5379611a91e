"""The progress line of hil-mock sim and hil-mock matrix: on a terminal only, \\r-updated, throttled."""

from __future__ import annotations

import io
from pathlib import Path

import pytest

from hil_mock import matrix, sim_cli
from hil_mock.cli import main
from hil_mock.matrix import Case, run_matrix
from hil_mock.progress import Progress, format_duration
from hil_mock.sim import SimOptions, run_sim
from onboard.fleetfile import load_scenario


class FakeStream(io.StringIO):
    def __init__(self, tty: bool) -> None:
        super().__init__()
        self.tty = tty

    def isatty(self) -> bool:
        return self.tty


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_line_has_done_total_percent_elapsed_and_eta() -> None:
    clock = FakeClock()
    bar = Progress(FakeStream(True), "hil-mock sim", 70.0, "s simulated", decimals=1, clock=clock)
    clock.t += 2.0
    assert bar.line(14.0) == "hil-mock sim: 14.0/70.0 s simulated   20%  elapsed 0:02  ETA 0:08"
    assert bar.line(0.0).endswith("0%  elapsed 0:02  ETA -:--")


def test_on_a_terminal_it_rewrites_one_line_at_most_every_interval() -> None:
    out, clock = FakeStream(True), FakeClock()
    bar = Progress(out, "hil-mock matrix", 4, "cases", min_interval_s=0.5, clock=clock)
    bar.update(0)
    clock.t += 0.1
    bar.update(1)  # too soon: not written
    clock.t += 0.5
    bar.update(2)
    clock.t += 1.0
    bar.update(4)
    bar.finish()
    text = out.getvalue()
    assert text.count("\r") == 4 and text.endswith("\n") and text.count("\n") == 1
    lines = [part.rstrip() for part in text.split("\r")[1:]]
    assert [line.split(": ")[1].split()[0] for line in lines] == ["0/4", "2/4", "4/4", "4/4"]
    assert lines[-1].endswith("100%  elapsed 0:02  ETA 0:00")


def test_a_shorter_line_blanks_out_the_longer_one_before_it() -> None:
    out, clock = FakeStream(True), FakeClock()
    bar = Progress(out, "x", 100.0, "s", min_interval_s=0.0, clock=clock)
    clock.t += 1.0
    bar.update(0.001)  # an ETA of hours: a long line
    clock.t += 1.0
    bar.update(99.0)
    first, second = out.getvalue().split("\r")[1:]
    assert "ETA 27:46:" in first and second.rstrip().endswith("ETA 0:00")
    assert len(second) == len(first) and second.endswith("   ")


def test_nothing_at_all_when_not_a_terminal() -> None:
    out = FakeStream(False)
    bar = Progress(out, "hil-mock sim", 10.0, "s simulated", min_interval_s=0.0)
    for k in range(11):
        bar.update(float(k))
    bar.finish()
    assert out.getvalue() == ""


def test_finish_before_any_update_writes_nothing() -> None:
    out = FakeStream(True)
    Progress(out, "hil-mock sim", 10.0, "s").finish()
    assert out.getvalue() == ""


def test_format_duration() -> None:
    assert format_duration(0.4) == "0:00"
    assert format_duration(75.0) == "1:15"
    assert format_duration(3725.0) == "1:02:05"
    assert format_duration(float("nan")) == "-:--"


def test_the_simulator_reports_its_simulated_time_to_the_end() -> None:
    seen: list[tuple[float, float]] = []
    run_sim(
        load_scenario("paper-experiment"),
        SimOptions(duration_s=0.5),
        lambda t, total: seen.append((t, total)),
    )
    assert seen[0][0] == pytest.approx(0.01) and seen[-1] == (pytest.approx(0.5), pytest.approx(0.5))
    assert all(total == pytest.approx(0.5) for _, total in seen)
    assert [t for t, _ in seen] == sorted(t for t, _ in seen)


def test_the_matrix_reports_every_case_done() -> None:
    seen: list[tuple[int, int]] = []
    todo = [
        Case("chain-4", "robust", "ideal", duration_s=0.2),
        Case("chain-4", "paper", "ideal", duration_s=0.2),
    ]
    run_matrix(todo, workers=1, progress=lambda done, total: seen.append((done, total)))
    assert seen == [(0, 2), (1, 2), (2, 2)]


@pytest.mark.parametrize("tty", [True, False])
def test_hil_mock_sim_progress_on_stderr_only_on_a_terminal(
    tty: bool, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    err = FakeStream(tty)
    monkeypatch.setattr(sim_cli.sys, "stderr", err)
    assert main(["sim", "--fleet", "chain-4", "--duration", "0.5", "--quiet"]) == 0
    text = err.getvalue()
    if tty:
        assert text.startswith("\rhil-mock sim: ") and text.endswith("\n")
        assert "0.5/0.5 s simulated  100%" in text
    else:
        assert text == ""
    assert capsys.readouterr().out == ""


@pytest.mark.parametrize("tty", [True, False])
def test_hil_mock_matrix_progress_on_stderr_only_on_a_terminal(
    tty: bool, monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    err = FakeStream(tty)
    monkeypatch.setattr(matrix.sys, "stderr", err)
    args = [
        "matrix",
        "--scenarios",
        "chain-4",
        "--modes",
        "robust",
        "--conditions",
        "ideal",
        "--duration",
        "0.2",
    ]
    assert main([*args, "--workers", "1"]) == 0
    text = err.getvalue()
    if tty:
        assert text.startswith("\rhil-mock matrix: 0/1 cases") and "1/1 cases  100%" in text
        assert text.endswith("\n")
    else:
        assert text == ""
