"""hil_mock.stallprobe: the host-stall probe that tells the host's stalls from the daemons' own overruns."""

from __future__ import annotations

import itertools
import json
import signal
import subprocess
import sys
import time

import pytest

from hil_mock.stallprobe import Stall, StallDetector, overlapping, run, stalls_from_journal


def test_detector_reports_only_gaps_above_the_threshold() -> None:
    d = StallDetector(threshold_s=0.004)
    wakes = [0.000, 0.001, 0.002, 0.0035, 0.0135, 0.0145]  # one 10 ms gap, one 1.5 ms (jitter)
    out = [d.wake(t, 1000.0 + t) for t in wakes]
    stalls = [s for s in out if s is not None]
    assert len(stalls) == 1
    assert stalls[0].start_unix_s == pytest.approx(1000.0035)
    assert stalls[0].end_unix_s == pytest.approx(1000.0135)
    assert stalls[0].gap_s == pytest.approx(0.010)
    summ = d.summary()
    assert (summ["wakeups"], summ["stalls"]) == (6, 1)
    assert summ["max_gap_ms"] == pytest.approx(10.0) and summ["stalled_ms"] == pytest.approx(10.0)
    # lost beyond one period of lateness: only the 10 ms gap, by 8 ms, over a 14.5 ms life
    assert summ["held_off_ms"] == pytest.approx(8.0) and summ["held_off_percent"] == pytest.approx(
        55.17, abs=0.01
    )
    assert summ["gap_p50_ms"] == pytest.approx(1.0, rel=0.02) and summ["gap_p999_ms"] == pytest.approx(
        10.0, rel=0.02
    )
    with pytest.raises(ValueError, match="threshold_s"):
        StallDetector(0.0)


def test_overlapping_picks_the_longest_stall_within_an_interval() -> None:
    a, b, c = Stall(10.0, 10.006), Stall(10.008, 10.020), Stall(11.0, 11.1)
    assert overlapping(10.005, 10.015, [a, b, c]) == b  # both overlap; b is longer
    assert overlapping(10.0065, 10.0075, [a, b, c]) is None  # between the two
    assert overlapping(10.9, 11.0, [a, b, c]) is None  # touching is not overlapping
    assert overlapping(10.9, 11.05, [a, b, c]) == c


def test_journal_round_trip_skips_foreign_and_broken_lines() -> None:
    s = Stall(5.0, 5.012)
    lines = [
        s.as_dict(),
        {"event": "stall", "start_unix_s": "x"},
        {"event": "other"},
        {"event": "summary", "n": 1},
    ]
    stalls, summary = stalls_from_journal(json.loads(json.dumps(x)) for x in lines)
    assert stalls == [s] and summary == {"event": "summary", "n": 1}


def test_run_on_a_fake_clock_sees_an_injected_stall_and_resumes_on_the_grid() -> None:
    t = [0.0]
    wakes: list[float] = []

    def sleep(dt: float) -> None:
        t[0] += dt
        if len(wakes) == 10:
            t[0] += 0.0123  # the host held the process off for 12.3 ms
        wakes.append(t[0])

    emitted: list[dict[str, object]] = []
    d = StallDetector(0.004)
    run(
        0.001,
        d,
        emitted.append,
        lambda: len(wakes) >= 30,
        mono=lambda: t[0],
        wall=lambda: 100.0 + t[0],
        sleep=sleep,
    )
    assert [e["event"] for e in emitted] == ["stall"]
    assert emitted[0]["gap_ms"] == pytest.approx(13.3, abs=0.01)
    gaps = [b - a for a, b in itertools.pairwise(wakes[11:])]
    assert max(gaps) == pytest.approx(0.001, abs=1e-9)  # no burst of catch-up wake-ups after the stall


def test_the_probe_process_runs_until_sigterm_and_prints_its_summary() -> None:
    p = subprocess.Popen(
        [sys.executable, "-m", "hil_mock.stallprobe", "--cpu", "0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    time.sleep(1.0)
    p.send_signal(signal.SIGTERM)
    out, err = p.communicate(timeout=10)
    assert p.returncode == 0, err
    lines = [json.loads(x) for x in out.splitlines()]
    summary = lines[-1]
    assert summary["event"] == "summary" and summary["threshold_ms"] == 4.0
    assert summary["wakeups"] > 100  # ~1000 a second, minus whatever a busy machine takes away
    assert all(x["event"] == "stall" for x in lines[:-1]) and summary["stalls"] == len(lines) - 1


def test_probe_usage_error_exit_2() -> None:
    r = subprocess.run(
        [sys.executable, "-m", "hil_mock.stallprobe", "--period-ms", "5", "--threshold-ms", "2"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert r.returncode == 2 and "--threshold-ms" in r.stderr and "Traceback" not in r.stderr
    r = subprocess.run(
        [sys.executable, "-m", "hil_mock.stallprobe", "--cpu", "4096"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert r.returncode == 2 and "--cpu 4096" in r.stderr and "Traceback" not in r.stderr
