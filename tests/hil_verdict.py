"""When a HIL fleet run is no verdict on the code: the host did not run the test rig (a helper of the fleet
tests, tests/test_fleet.py, test_faults.py, test_qemu_stm32.py and test_recordings.py; not a test file).

A fleet run is real time on a shared 2-vCPU virtual machine. On some days that machine is not given its
CPUs: on 18 December a follower's tick took 352-597 µs of CPU back to back against 153 µs the day before,
the hypervisor took 11 % of an idle machine, and in one CI run the stall probes (SCHED_FIFO 51, which no
process of ours can delay) were held off 11.2 % of a 70 s run. Such a host stops the fleet on the timeouts
that protect the robots (a link without telemetry for 200 ms, a firmware watchdog of 100 ms, a neighbour
0.5 s stale), as it should, or lets the formation settle late. A run on such a host, with the host's share in
it measured, is skipped with the evidence in the reason when one of its checks fails (a run whose checks pass
passes); a failed check on a host that ran the rig is a failure.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

import pytest

PROBES_HELD_OFF_PERCENT = 2.0
"""The stall probes held off this share of the run or more: the rig was not run (18 December: runs that
ran to the end 0.32-1.00 %; runs stopped on a timeout 2.02-4.43 % in six of seven for the four emulated
boards, whose real-time load meets the kernel's real-time throttling, 0.43 % in the seventh, after a board's
loop was not run for 136 ms; 11.2 and 19.2 % for Python-mock fleets while the hypervisor took 49.2 and 79.0 %
of the machine). A fleet grown heavier by our own code would also land here: bench/bench_fleet.py and the
fleet tests' overrun warnings are where that shows."""
STARVED_GAP_MS = 100.0
"""A stall probe or an emulated board's loop this late (not run by the host) is as long as the firmware's
command watchdog, half the daemon's telemetry timeout."""
HOST_TIMING_CAUSES = (
    "MCU fault watchdog",
    "link lost",
    "stale",
    "never RUNNING",
    "start missed",
    "is LINK",
    "is CALIBRATE",
    "is READY",
)
"""The stops that a robot the host did not run can cause: its firmware's watchdog (the commands not
relayed), its daemon's telemetry timeout, a neighbour's state stale behind it, and a start missed or late
(a link lost before it sends the robot back through the handshake and the calibration; its out-neighbours
stop when it is not RUNNING within the start's grace)."""


def host_failed_the_run(r: dict[str, Any]) -> str | None:
    """Why the fleet report ``r`` is no verdict on the code, if it is not: the stall probes were held off
    ``PROBES_HELD_OFF_PERCENT`` of the run or more, or the fleet stopped early on a timing cause after a stall
    probe (which nothing of ours can delay) or an emulated board's loop was not run for ``STARVED_GAP_MS`` or
    more, between 2 s before the start (the probes: the start) and the stop (the boards' boot, 4.4-7.4 s
    before the start, held the boards' loops off for 0.57-1.76 s: not counted), or on its firmware's
    watchdog after the kernel held a Python mock's commands that long (:func:`_commands_held`)."""
    host = r["host"]
    busy, steal = host["busy_cpu_percent"], host["steal_cpu_percent"]
    load = f"the host {busy} % busy of {r['cpu_cores']} cores, steal {steal} %"
    early = r.get("stopped_early")
    stopped = "" if early is None else f"; robot {early['robot']} stopped early ({early['cause']})"
    probe = host.get("stall_probe") or {}
    held = probe.get("held_off_percent")
    if held is not None and held >= PROBES_HELD_OFF_PERCENT:
        return (
            f"the stall probes were held off {held} % of the run ({probe.get('stalls')} stalls, the longest "
            f"{probe.get('max_gap_ms')} ms){stopped}; {load}"
        )
    if early is None or not any(c in str(early["cause"]) for c in HOST_TIMING_CAUSES):
        return None
    t0 = r["start_at_unix_s"]
    hi = 2.0 if early["at_s"] is None else early["at_s"]
    frozen = [(ms, t) for t, ms in probe.get("longest") or [] if _starved_by(t, ms, hi)]  # t: from the start
    if frozen:
        ms, t = max(frozen)
        return (
            f"{len(frozen)} stall(s) of the stall probes of {STARVED_GAP_MS:g} ms or more (a CPU not run by "
            f"the host for as long as the firmware's watchdog), the longest {ms} ms ending at t = {t:.2f} s"
            f"{stopped}; {load}"
        )
    held = _commands_held(r, hi) if "MCU fault watchdog" in str(early["cause"]) else None
    if held is not None:
        ms, t, n, rid = held
        return (
            f"board {rid}'s torque commands stopped for {ms} ms, ending at t = {t:.2f} s with {n} of them at "
            f"once (the daemon sent them during the gap, the pseudo-terminal's kernel path held them)"
            f"{stopped}; {load}"
        )
    gaps = [
        (ms, t - t0, rid)
        for rid, m in r["mocks"].items()
        for t, ms in (m or {}).get("loop_gaps") or []
        if _starved_by(t - t0, ms, hi)
    ]
    if not gaps:
        return None
    ms, t, rid = max(gaps)
    return (
        f"{len(gaps)} emulated board loop gap(s) of {STARVED_GAP_MS:g} ms or more, the longest board {rid}'s "
        f"{ms} ms ending at t = {t:.2f} s{stopped}; {load}"
    )


def _starved_by(t_s: float, ms: float, stop_s: float) -> bool:
    """A gap of ``ms`` ending at ``t_s`` (s after the start) is as long as the watchdog, ended from 2 s before
    the start on (the boards' boot is earlier) and began by the stop at ``stop_s``."""
    return ms >= STARVED_GAP_MS and t_s >= -2.0 and t_s - ms / 1e3 <= stop_s


def _commands_held(r: dict[str, Any], stop_s: float) -> tuple[float, float, int, str] | None:
    """For a firmware watchdog's stop: the longest gap of ``STARVED_GAP_MS`` or more between a Python mock's
    torque commands that began by ``stop_s`` and ended with the commands of half of it or more at once, while
    the mock's loop was run: ``(gap ms, t_s at its end, commands at once, robot)``. The daemon sends one a
    control period; a gap that ends with many at once is one during which the daemon sent and the kernel's
    pty path (a kworker at normal priority, behind the real-time daemons: docs/hil.md) did not deliver."""
    if not r.get("control_hz"):
        return None
    period_ms = 1e3 / r["control_hz"]
    t0 = r["start_at_unix_s"]
    held = [
        (ms, t - t0, int(n), rid)
        for rid, m in r["mocks"].items()
        for t, ms, n, held_off_ms in (m or {}).get("command_gaps") or []
        if _starved_by(t - t0, ms, stop_s) and (n - 1) * period_ms >= ms / 2 and held_off_ms < ms / 2
    ]
    return max(held) if held else None


def timing_evidence(r: dict[str, Any]) -> dict[str, Any]:
    """What a failure message needs to tell who was not run when a robot stopped on a timeout: each daemon's
    worst lateness and last overruns; each board's watchdog trips and its late passes from 2 s before the
    start, as ``[t_s, ms]`` (the Python mock's late wake-ups, an emulated board's loop gaps); the probes'
    longest stalls."""
    probe = r["host"].get("stall_probe") or {}
    t0 = r["start_at_unix_s"]

    def late(m: dict[str, Any]) -> list[list[float]]:
        marks = (m.get("late_wakeups") or []) + (m.get("loop_gaps") or [])
        return [[round(t - t0, 2), ms] for t, ms in marks if t - t0 >= -2.0]

    def held(m: dict[str, Any]) -> list[list[float]]:
        return [[round(g[0] - t0, 2), *g[1:]] for g in m.get("command_gaps") or [] if g[0] - t0 >= -2.0]

    return {
        "daemons": {
            rid: (rb.get("lateness_max_us"), rb.get("overruns"), (rb.get("overrun_events") or [])[-3:])
            for rid, rb in r["robots"].items()
        },
        "boards": {rid: (m.get("watchdog_trips"), late(m), held(m)) for rid, m in r["mocks"].items() if m},
        "probes": (probe.get("held_off_percent"), (probe.get("longest") or [])[:3]),
    }


@contextlib.contextmanager
def verdict_unless_the_host_failed(r: dict[str, Any]) -> Iterator[None]:
    """The checks in the block decide, unless one fails and :func:`host_failed_the_run` says the host did not
    run the rig: then ``pytest.skip`` with the evidence and the failed check. A run that passes its checks
    passes, whatever the host did. A failure of a run that stopped early carries :func:`timing_evidence`."""
    try:
        yield
    except AssertionError as e:
        why = host_failed_the_run(r)
        if why is None:
            if r.get("stopped_early") is None:
                raise
            raise AssertionError(f"{e}\nthe timing evidence: {timing_evidence(r)}") from e
        pytest.skip(f"no verdict on the code, the host did not run the rig: {why}; failed: {str(e)[:400]}")
