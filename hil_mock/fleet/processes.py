"""Process supervision for the HIL fleet: children started as systemd starts the units (scheduling, session,
death with the runner), their CPU and memory, the host's load, and the way down (SIGTERM, then SIGKILL)."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from hil_mock.fleet.options import STOP_TIMEOUT_S, FleetError

CLK_TCK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


@dataclass
class ProcessStats:
    name: str
    pid: int
    exit_code: int | None = None
    cpu_s: float = 0.0  # user + system over the measured window
    descendants_cpu_s: float = 0.0  # the same for the processes it started (a mock's QEMU), over the window
    window_s: float = 0.0
    rss_mb: float = 0.0
    peak_rss_mb: float = 0.0
    killed: bool = False  # needed SIGKILL after the stop timeout

    @property
    def cpu_percent(self) -> float:
        return 100.0 * self.cpu_s / self.window_s if self.window_s > 0 else 0.0

    def as_dict(self) -> dict[str, Any]:
        return {
            "pid": self.pid,
            "exit_code": self.exit_code,
            "cpu_percent": round(self.cpu_percent, 2),
            "rss_mb": round(self.rss_mb, 1),
            "peak_rss_mb": round(self.peak_rss_mb, 1),
            "killed_after_timeout": self.killed,
        }


def describe_exit(code: int | None) -> str:
    """``exited with 1``, ``was killed by SIGABRT (-6)``, as a person reads an exit status."""
    if code is None:
        return "did not exit"
    if code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = f"signal {-code}"
        return f"was killed by {name} ({code})"
    return f"exited with {code}"


def log_tail(path: Path, lines: int = 8, max_chars: int = 2000) -> str:
    """The last lines of a child's log (its stdout and stderr), for a failure report."""
    try:
        data = path.read_bytes()[-64 * 1024 :]
    except OSError as e:
        return f"(cannot read {path}: {e.strerror})"
    text = "\n".join(data.decode("utf-8", "replace").splitlines()[-lines:])
    return text[-max_chars:]


# ------------------------------------------------------------------------------------------------ processes


def _proc_stat(pid: int | str) -> tuple[int, float, float] | None:
    """(ppid, utime + stime, cutime + cstime: what its reaped children used) of a live process, from
    /proc/PID/stat (seconds), or None."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as f:
            fields_ = f.read().rsplit(")", 1)[1].split()
        own = (int(fields_[11]) + int(fields_[12])) / CLK_TCK
        return int(fields_[1]), own, (int(fields_[13]) + int(fields_[14])) / CLK_TCK
    except (OSError, IndexError, ValueError):
        return None


def _proc_cpu_s(pid: int) -> float | None:
    """utime + stime of a live process (children not included), from /proc."""
    st = _proc_stat(pid)
    return None if st is None else st[1]


def _descendants_cpu_s(pid: int) -> float:
    """CPU seconds of every process below ``pid`` (a mock STM32's QEMU): the live ones' utime + stime and
    what their reaped children used (cutime + cstime), plus what ``pid``'s own reaped children used."""
    stats: dict[int, tuple[int, float, float]] = {}  # pid -> (ppid, own, reaped children)
    for entry in os.scandir("/proc"):
        if entry.name.isdigit() and (st := _proc_stat(entry.name)) is not None:
            stats[int(entry.name)] = st
    children: dict[int, list[int]] = {}
    for p, (ppid, _, _) in stats.items():
        children.setdefault(ppid, []).append(p)
    total = stats[pid][2] if pid in stats else 0.0
    todo = list(children.get(pid, ()))
    while todo:
        p = todo.pop()
        _, own, reaped = stats[p]
        total += own + reaped
        todo.extend(children.get(p, ()))
    return total


def host_busy_s() -> tuple[float, float] | None:
    """CPU seconds the whole machine has been busy (all cores; /proc/stat: all but idle, iowait and steal),
    and those the hypervisor gave to other machines (steal)."""
    try:
        with open("/proc/stat", encoding="ascii") as f:
            vals = [int(v) for v in f.readline().split()[1:]]
        return (sum(vals[:7]) - vals[3] - vals[4]) / CLK_TCK, vals[7] / CLK_TCK
    except (OSError, ValueError, IndexError):
        return None


def host_load(busy0: tuple[float, float] | None, ours_s: float, window_s: float) -> dict[str, Any]:
    """The machine's load during the run: its busy CPU %, the part of it not ours, and the CPU time the
    hypervisor took for other machines (steal) (100 = one core)."""
    busy1 = host_busy_s()
    out: dict[str, Any] = {
        "loadavg": None,
        "busy_cpu_percent": None,
        "other_cpu_percent": None,
        "steal_cpu_percent": None,
    }
    with contextlib.suppress(OSError):
        out["loadavg"] = [float(x) for x in Path("/proc/loadavg").read_text().split()[:3]]
    if busy0 is not None and busy1 is not None and window_s > 0:
        busy = 100.0 * (busy1[0] - busy0[0]) / window_s
        out["busy_cpu_percent"] = round(busy, 1)
        out["other_cpu_percent"] = round(max(0.0, busy - 100.0 * ours_s / window_s), 1)
        out["steal_cpu_percent"] = round(100.0 * (busy1[1] - busy0[1]) / window_s, 1)
    return out


def _proc_rss_mb(pid: int) -> tuple[float, float] | None:
    """(VmRSS, VmHWM) in MiB."""
    try:
        vals: dict[str, float] = {}
        with open(f"/proc/{pid}/status", encoding="ascii") as f:
            for line in f:
                if line.startswith(("VmRSS:", "VmHWM:")):
                    k, v = line.split(":", 1)
                    vals[k] = int(v.split()[0]) / 1024.0
        return vals.get("VmRSS", 0.0), vals.get("VmHWM", 0.0)
    except (OSError, ValueError):
        return None


def _die_with_parent() -> None:
    """In the child before exec: SIGTERM it when the runner dies, however it dies (Linux prctl)."""
    with contextlib.suppress(Exception):
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


STAND_IN_NICE = 10
"""Niceness of the processes that stand in for other machines (the mock STM32s, the router) on a host that
does not permit SCHED_FIFO.

On the robots the STM32 is its own processor and the router runs on the edge server: neither competes with a
daemon for the Jetson's CPU. Sharing one host, they must not either, or a burst of mock physics delays a
daemon's tick and the run measures the test rig rather than the daemon."""


def _stand_in_child() -> None:
    """preexec for a stand-in process without real-time scheduling: die with the runner, and yield the CPU to
    the daemons."""
    _die_with_parent()
    with contextlib.suppress(OSError):
        os.nice(STAND_IN_NICE)


DAEMON_RT_PRIORITY = 50
"""SCHED_FIFO priority of the daemons when run in real time: that of systemd/onboard-realtime.conf."""


PROBE_RT_PRIORITY = DAEMON_RT_PRIORITY + 1
"""The stall probes' SCHED_FIFO priority: above the daemons, so that none of ours can delay them."""
MAX_PROBES = 4  # one per CPU, up to this many (each costs about 3 % of a core)


def _realtime_child(priority: int = DAEMON_RT_PRIORITY) -> None:
    """preexec for a daemon under the real-time drop-in: die with the runner, SCHED_FIFO 50 for the daemon and
    every thread it starts (CPUSchedulingPolicy=fifo, CPUSchedulingPriority=50, CPUSchedulingResetOnFork=no
    of systemd/onboard-realtime.conf)."""
    _die_with_parent()
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))


def _probe_child() -> None:
    _realtime_child(PROBE_RT_PRIORITY)


STAND_IN_RT_NICE = -10
"""Niceness of the stand-ins (mock boards, QEMU, the router) when the daemons run real-time.

Hardware does not wait for a CPU: an MCU that is not run for 100 ms trips its watchdog, a mock that is not run
for 200 ms starves the daemon of telemetry, and the run then measures the host rather than the daemon. At nice
10 they were starved by any ordinary process: with one busy loop at nice 0 beside the paper's experiment, a
mock was not run for 210 ms, its daemon lost the link and the fleet stopped (the probes held off 12 %).

Not SCHED_FIFO: a pseudo-terminal's bytes reach the other end through the kernel's unbound workqueue (a
kworker at normal priority), as a USB serial adapter's do. Measured: 30 bytes written to a pty by a FIFO 50
process reached its FIFO 50 reader in 0.15 ms (p50), 1.4 ms (p99); with two FIFO 40 busy loops taking both
cores, p99 510 ms, max 651 ms. With the stand-ins at FIFO 49 (the fleet ~136-141 % of one core), a daemon
ticked every 10 ms while its mock decoded no command for 119 ms and tripped the watchdog.
At nice -10 the stand-ins take the CPU from any ordinary process and still leave it to the kernel's workers
and to the daemons."""


EMULATOR_RT_PRIORITY = DAEMON_RT_PRIORITY - 2
"""SCHED_FIFO priority of an emulated MCU (``hil-mock stm32 --firmware``: the mock, its QEMU and the plant
bridge) and of the router (``--router-scheduling fifo``) when the daemons run real-time: 48, below the daemons
(50) and below their recorder's writer (49, ``onboard.recording.below_creator``), which holds the interpreter
lock the daemon's loop needs: at 49 with the writer, the four-board test's daemons had 7-13 overruns each of
their own, ticks of 6.5-22.7 ms' work (the writer holding the lock waited for a QEMU to give up a CPU). The
emulation is the heaviest stand-in (QEMU ~31 % of a core per board) and the most sensitive: the firmware's
command watchdog (100 ms) sees every delay of the chain pty, mock, socket, QEMU. Measured with one busy loop
at nice 0 beside the two-board PIL fleet: at nice -10 the leader's firmware watchdog tripped 1.8 s after the
start; at FIFO 49 both PIL tests passed (daemons 14-18 %, QEMUs 31-38 % of a core each). Two boards leave the
kernel's workers room; the Python mocks stay at ``STAND_IN_RT_NICE``."""


def _emulator_realtime_child() -> None:
    """preexec for an emulated MCU when the daemons run real-time: die with the runner, SCHED_FIFO
    ``EMULATOR_RT_PRIORITY``, inherited by QEMU."""
    _die_with_parent()
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(EMULATOR_RT_PRIORITY))


def _stand_in_realtime_child() -> None:
    """preexec for a stand-in when the daemons run real-time: die with the runner, nice -10."""
    _die_with_parent()
    with contextlib.suppress(OSError):
        os.setpriority(os.PRIO_PROCESS, 0, STAND_IN_RT_NICE)


def realtime_permitted() -> bool:
    """Whether this host lets a child take SCHED_FIFO (root, CAP_SYS_NICE or an RLIMIT_RTPRIO)."""
    if not hasattr(os, "SCHED_FIFO"):
        return False
    probe = f"import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param({DAEMON_RT_PRIORITY}))"
    try:
        return subprocess.run([sys.executable, "-c", probe], capture_output=True, timeout=10).returncode == 0
    except (OSError, subprocess.SubprocessError):
        return False


def _preexec(
    stand_in: bool, realtime: bool = False, probe: bool = False, emulator: bool = False
) -> Callable[[], None] | None:
    if not sys.platform.startswith("linux"):
        return None
    if stand_in:
        if realtime and emulator:
            return _emulator_realtime_child
        return _stand_in_realtime_child if realtime else _stand_in_child
    if realtime:
        return _probe_child if probe else _realtime_child
    return _die_with_parent


class Child:
    """One child process with its log file and CPU accounting."""

    def __init__(
        self,
        name: str,
        argv: Sequence[str],
        log_path: Path,
        env: dict[str, str] | None = None,
        cwd: str | None = None,
        stdout_pipe: bool = False,
        stand_in: bool = False,
        realtime: bool = False,
        probe: bool = False,
        emulator: bool = False,
    ) -> None:
        """``stand_in``: the process plays another machine (mock STM32, router): nice -10 with
        ``realtime``, else nice 10. ``realtime``: a daemon started as under systemd/onboard-realtime.conf
        (SCHED_FIFO 50); with ``probe``, the stall probe (SCHED_FIFO 51); with ``stand_in`` and ``emulator``,
        an emulated MCU or the router under ``--router-scheduling fifo`` (SCHED_FIFO 48)."""
        self.name = name
        self.argv = list(argv)
        self.log_path = log_path
        self._log: IO[bytes] = open(log_path, "wb")  # noqa: SIM115 (closed in close())
        self.popen = subprocess.Popen(
            self.argv,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE if stdout_pipe else self._log,
            stderr=self._log,
            env=env,
            cwd=cwd,
            start_new_session=True,
            preexec_fn=_preexec(stand_in, realtime, probe, emulator),
        )
        self.stats = ProcessStats(name, self.popen.pid)
        self._cpu0: float | None = None
        self._descendants_cpu0 = 0.0
        self._t0 = 0.0

    @property
    def pid(self) -> int:
        return self.popen.pid

    def alive(self) -> bool:
        return self.popen.poll() is None

    def mark(self) -> None:
        """Start of the measured window (the run's start)."""
        self._cpu0 = _proc_cpu_s(self.pid)
        self._descendants_cpu0 = _descendants_cpu_s(self.pid)
        self._t0 = time.monotonic()

    def sample(self) -> None:
        """End of the window so far: CPU seconds since :meth:`mark` and the memory now."""
        cpu = _proc_cpu_s(self.pid)
        if cpu is not None and self._cpu0 is not None:
            self.stats.cpu_s = cpu - self._cpu0
            self.stats.descendants_cpu_s = max(0.0, _descendants_cpu_s(self.pid) - self._descendants_cpu0)
            self.stats.window_s = time.monotonic() - self._t0
        mem = _proc_rss_mb(self.pid)
        if mem is not None:
            self.stats.rss_mb, self.stats.peak_rss_mb = mem[0], max(self.stats.peak_rss_mb, mem[1])

    def cpu_percent_now(self) -> float | None:
        """CPU % since :meth:`mark` (None before it or once the process is gone)."""
        cpu = _proc_cpu_s(self.pid)
        if cpu is None or self._cpu0 is None:
            return None
        return 100.0 * (cpu - self._cpu0) / max(1e-6, time.monotonic() - self._t0)

    def terminate(self) -> None:
        if self.alive():
            with contextlib.suppress(ProcessLookupError):
                self.popen.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        if self.alive():
            with contextlib.suppress(ProcessLookupError):
                self.popen.kill()

    def wait(self, timeout_s: float) -> int:
        try:
            code = self.popen.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.stats.killed = True
            self.kill()
            code = self.popen.wait()
        self.stats.exit_code = code
        return code

    def close(self) -> None:
        if self.popen.stdout is not None:
            self.popen.stdout.close()
        self._log.close()


def stop_all(children: Iterable[Child], timeout_s: float = STOP_TIMEOUT_S) -> None:
    """SIGTERM every child, then wait for each (SIGKILL after ``timeout_s``, as systemd does)."""
    kids = list(children)
    for c in kids:
        c.terminate()
    deadline = time.monotonic() + timeout_s
    for c in kids:
        c.wait(max(0.0, deadline - time.monotonic()))


LIBFAKETIME_PATHS = (
    "/usr/lib/x86_64-linux-gnu/faketime/libfaketime.so.1",
    "/usr/lib/aarch64-linux-gnu/faketime/libfaketime.so.1",
    "/usr/lib/faketime/libfaketime.so.1",
)


def libfaketime() -> str | None:
    """Debian's libfaketime (package ``libfaketime``), or None."""
    return next((p for p in LIBFAKETIME_PATHS if Path(p).exists()), None)


def faketime_env(offset_file: Path) -> dict[str, str]:
    """The environment that makes one process's wall clock (CLOCK_REALTIME) follow the offset in
    ``offset_file`` (``+5.000000``: seconds), re-read at every call, while its monotonic clock stays the
    kernel's: a clock step as chrony's ``makestep`` does it on one robot. libfaketime 0.9.10's
    ``clock_nanosleep`` fails with EINVAL when the monotonic clock is not faked; the daemon does not use it
    (asyncio waits in epoll)."""
    lib = libfaketime()
    if lib is None:
        raise FleetError("a clock step needs libfaketime (Debian package libfaketime)")
    return {
        "LD_PRELOAD": lib,
        "FAKETIME_TIMESTAMP_FILE": str(offset_file),
        "FAKETIME_NO_CACHE": "1",
        "FAKETIME_DONT_FAKE_MONOTONIC": "1",
    }


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def console_script(name: str) -> list[str] | None:
    """The console script installed next to this interpreter (a venv's bin/), else on PATH."""
    here = Path(sys.executable).parent / name
    if here.exists():
        return [str(here)]
    found = shutil.which(name)
    return [found] if found else None


INLINE_ROUTER = """
import json, signal, sys, threading, zenoh

c = zenoh.Config()
c.insert_json5("mode", '"router"')
c.insert_json5("listen/endpoints", json.dumps([sys.argv[1]]))
c.insert_json5("scouting/multicast/enabled", "false")
c.insert_json5("scouting/delay", "0")
stop = threading.Event()
signal.signal(signal.SIGTERM, lambda *a: stop.set())
signal.signal(signal.SIGINT, lambda *a: stop.set())
s = zenoh.open(c)
try:
    while not stop.wait(0.5):
        pass
finally:
    s.close()
"""
