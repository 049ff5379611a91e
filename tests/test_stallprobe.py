"""hil_mock.stallprobe: the host-stall probe that tells the host's stalls from the daemons' own overruns."""

from __future__ import annotations

import itertools
import json
import signal
import subprocess
import sys
import time

import pytest

from hil_mock.stallprobe import (
    Interval,
    ProbeJournal,
    Stall,
    StallDetector,
    overlapping,
    read_probe_journal,
    run,
)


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
    iv = {"event": "interval", "start_unix_s": 4.0, "end_unix_s": 5.0, "wakeups": 990, "held_off_ms": 8.0}
    lines = [
        s.as_dict(),
        {"event": "stall", "start_unix_s": "x"},
        iv,
        {"event": "interval", "start_unix_s": 5.0},
        {"event": "other"},
        {"event": "summary", "n": 1},
    ]
    j = read_probe_journal(json.loads(json.dumps(x)) for x in lines)
    assert j.stalls == (s,) and j.summary == {"event": "summary", "n": 1}
    assert j.intervals == (Interval(4.0, 5.0, 990, 8.0),)


def test_held_off_share_of_a_window_from_the_intervals_inside_it() -> None:
    ivs = tuple(
        Interval(float(t), t + 1.0, 1000, held) for t, held in [(0, 50.0), (1, 5.0), (2, 5.0), (3, 50.0)]
    )
    j = ProbeJournal((), ivs, None)
    assert j.held_off_percent(1.0, 3.0) == pytest.approx(0.5)  # 10 ms of 2 s: the bring-up and end left out
    assert j.held_off_percent(0.0, 4.0) == pytest.approx(2.75)
    assert j.held_off_percent(10.0, 20.0) is None


def test_detector_intervals_restart_their_counters() -> None:
    d = StallDetector(threshold_s=0.004)
    out = []
    for k in range(2501):  # 2.5 s of 1 ms wake-ups, one 9 ms gap in the second second
        t = k * 0.001 + (0.008 if k >= 1500 else 0.0)
        d.wake(t, 100.0 + t)
        iv = d.take_interval(100.0 + t)
        if iv is not None:
            out.append(iv)
    assert [iv["event"] for iv in out] == ["interval", "interval"]
    assert out[0]["held_off_ms"] == 0.0 and out[1]["held_off_ms"] == pytest.approx(7.0)  # 9 ms gap - 2 ms
    assert out[0]["wakeups"] == 1000 and out[1]["start_unix_s"] == out[0]["end_unix_s"]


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
    assert [e["event"] for e in emitted] == ["stall"]  # 30 ms of fake time: no interval yet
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
    time.sleep(1.5)  # at least one interval line
    p.send_signal(signal.SIGTERM)
    out, err = p.communicate(timeout=10)
    assert p.returncode == 0, err
    lines = [json.loads(x) for x in out.splitlines()]
    summary = lines[-1]
    assert summary["event"] == "summary" and summary["threshold_ms"] == 4.0
    assert summary["wakeups"] > 100  # ~1000 a second, minus whatever a busy machine takes away
    stalls = [x for x in lines[:-1] if x["event"] == "stall"]
    intervals = [x for x in lines[:-1] if x["event"] == "interval"]
    assert summary["stalls"] == len(stalls) and len(stalls) + len(intervals) == len(lines) - 1
    assert intervals and all(x["end_unix_s"] - x["start_unix_s"] >= 1.0 for x in intervals)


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
