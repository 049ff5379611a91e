"""tests/hil_verdict.py: a fleet run's failed check is skipped only with the host's failure measured."""

from __future__ import annotations

from typing import Any

import pytest
from hil_verdict import host_failed_the_run, timing_evidence, verdict_unless_the_host_failed

T0 = 1_797_585_600.0


def _report(
    held_off: float,
    early: dict[str, Any] | None = None,
    gaps: list[list[float]] | None = None,
    longest: list[list[float]] | None = None,
) -> dict:
    probe = {
        "held_off_percent": held_off,
        "stalls": 37,
        "max_gap_ms": 12.1,
        "longest": longest or [[3.2, 12.1]],
    }
    host = {"busy_cpu_percent": 189.8, "steal_cpu_percent": 2.9, "stall_probe": probe}
    mocks = {"0": {"loop_gaps": gaps}, "1": None}
    return {
        "host": host,
        "cpu_cores": 2,
        "stopped_early": early,
        "start_at_unix_s": T0,
        "mocks": mocks,
        "control_hz": 100.0,
    }


LINK = {"robot": 3, "at_s": 37.044, "cause": "link lost: no telemetry for 0.209 s > 0.2 s"}


def test_a_host_that_ran_the_rig_is_no_excuse() -> None:
    assert host_failed_the_run(_report(1.004)) is None
    assert host_failed_the_run(_report(0.434, LINK, [[T0 + 40.0, 136.0]])) is None  # a gap after the stop
    assert (
        host_failed_the_run(_report(0.434, {**LINK, "cause": "funnel breach: ..."}, [[T0 + 37.0, 300.0]]))
        is None
    )
    with pytest.raises(AssertionError), verdict_unless_the_host_failed(_report(1.004)):
        raise AssertionError("funnel not held")


def test_probes_held_off_or_a_starved_board_before_a_timing_stop_are_the_evidence() -> None:
    why = host_failed_the_run(_report(11.244, LINK))
    assert why is not None and "held off 11.244 %" in why and "robot 3 stopped early (link lost" in why
    why = host_failed_the_run(_report(0.434, LINK, [[T0 + 37.2, 300.0]]))  # began at 36.9 s, before the stop
    assert why is not None and "board 0's 300.0 ms ending at t = 37.20 s" in why
    never = {"robot": 1, "at_s": None, "cause": "never RUNNING: READY -> READY: start missed: ..."}
    assert host_failed_the_run(_report(0.5, never, [[T0 - 1.24, 285.4]])) is not None
    assert host_failed_the_run(_report(0.5, never, [[T0 - 5.1, 1402.1]])) is None  # the boards' boot


def test_a_stall_probe_frozen_for_the_watchdog_before_a_timing_stop_is_the_evidence() -> None:
    watchdog = {"robot": 2, "at_s": 64.157, "cause": "MCU fault watchdog (latched: watchdog)"}
    longest = [[64.1, 131.5], [20.4, 11.0]]
    why = host_failed_the_run(_report(0.3, watchdog, longest=longest))
    assert why is not None and "the longest 131.5 ms ending at t = 64.10 s" in why and "robot 2" in why
    shorter, after = [[64.1, 99.0]], [[66.0, 131.5]]  # shorter than the watchdog; begun after the stop
    assert host_failed_the_run(_report(0.3, watchdog, longest=shorter)) is None
    assert host_failed_the_run(_report(0.3, watchdog, longest=after)) is None
    breach = {**watchdog, "cause": "funnel breach: axis 1x"}
    assert host_failed_the_run(_report(0.3, breach, longest=longest)) is None  # not a timeout


def test_the_block_skips_with_the_evidence_and_passes_when_its_checks_pass() -> None:
    with verdict_unless_the_host_failed(_report(11.244)):
        pass  # a run whose checks pass passes, whatever the host did
    skipped = pytest.raises(pytest.skip.Exception, match=r"held off 11\.244 %.*failed: funnel not held")
    with skipped, verdict_unless_the_host_failed(_report(11.244)):
        raise AssertionError("funnel not held")


def test_the_timing_evidence_names_who_was_late() -> None:
    r = _report(0.3, longest=[[64.1, 131.5]])
    event = {"t_s": 64.05, "late_ms": 96.0, "work_ms": 0.4, "host_stall_ms": None}
    r["robots"] = {"2": {"lateness_max_us": 96000.0, "overruns": 3, "overrun_events": [event]}}
    r["mocks"]["0"] = {"late_wakeups": [[T0 - 5.1, 475.8], [T0 + 64.0, 120.0]], "watchdog_trips": 1}
    e = timing_evidence(r)
    assert e["daemons"]["2"] == (96000.0, 3, [event])
    assert e["boards"] == {"0": (1, [[64.0, 120.0]], [])}  # not the boot's; board 1 wrote no summary
    assert e["probes"] == (0.3, [[64.1, 131.5]])


def test_a_failed_check_of_a_run_that_stopped_early_carries_the_timing_evidence() -> None:
    watchdog = {"robot": 3, "at_s": 67.733, "cause": "MCU fault watchdog (latched: watchdog)"}
    r = _report(0.3, watchdog)
    r["robots"] = {"3": {"lateness_max_us": 1200.0, "overruns": 2, "overrun_events": []}}
    carries = pytest.raises(AssertionError, match=r"stopped early\nthe timing evidence: .*'3': \(1200\.0, 2")
    with carries, verdict_unless_the_host_failed(r):
        raise AssertionError("stopped early")
    r["stopped_early"] = None  # a run that ran to its end: the check's own message
    with pytest.raises(AssertionError, match=r"^funnel not held$"), verdict_unless_the_host_failed(r):
        raise AssertionError("funnel not held")


def test_commands_the_kernel_held_for_the_watchdog_before_its_stop_are_the_evidence() -> None:
    watchdog = {"robot": 3, "at_s": 67.733, "cause": "MCU fault watchdog (latched: watchdog)"}
    r = {**_report(0.3, watchdog), "robots": {}}
    # sent one a period through the gap, they came at once 112 ms after the one before, the loop on time
    r["mocks"]["3"] = {"command_gaps": [[T0 + 67.8, 112.0, 11, 0.4]]}
    why = host_failed_the_run(r)
    assert why is not None and "board 3's torque commands stopped for 112.0 ms" in why and "11 of them" in why
    assert timing_evidence(r)["boards"]["3"] == (None, [], [[67.8, 112.0, 11, 0.4]])
    for gap in (
        [T0 + 67.8, 112.0, 1, 0.4],  # one command after the gap: the daemon did not send
        [T0 + 67.8, 112.0, 11, 105.0],  # the board's own loop was not run
        [T0 + 67.8, 98.0, 11, 0.4],  # shorter than the watchdog
        [T0 + 69.0, 112.0, 11, 0.4],  # began after the stop
    ):
        r["mocks"]["3"] = {"command_gaps": [gap]}
        assert host_failed_the_run(r) is None, gap
    r["mocks"]["3"] = {"command_gaps": [[T0 + 67.8, 112.0, 11, 0.4]]}
    assert host_failed_the_run({**r, "stopped_early": {**watchdog, "cause": "funnel breach: 3x"}}) is None
    link = {**LINK, "at_s": 67.9}  # after the gap began: only the watchdog is judged on the commands
    assert host_failed_the_run({**r, "stopped_early": link}) is None
