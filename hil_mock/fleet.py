"""The HIL fleet runner: the real daemons against mock motor boards, over a real Zenoh router, in real time.

``run_fleet(cfg_source, options) -> FleetResult`` does, in order (docs/hil.md):

1. a run directory with a copy of the fleet file whose ``zenoh`` section points at a free 127.0.0.1 port (and
   whose ``duration_s`` is the run's), and a Zenoh client configuration for the daemons (``--zenoh-config``,
   as provisioning renders one per robot);
2. the router: ``onboard-router --listen tcp/127.0.0.1:PORT`` (an inline eclipse-zenoh router if that command
   is missing);
3. one mock STM32 per robot (``hil-mock stm32 --id N --link RUN/robotN.tty ...``), each writing its plant's
   true state to ``RUN/truthN.jsonl``;
4. one daemon per robot, started as ``systemd/onboard@.service`` starts it: the same command line
   (``onboard --role R --id N --config FLEET --zenoh-config FILE --serial DEV --log-format json``), stdin from
   /dev/null, stdout and stderr to a journal file, its own session, a ``NOTIFY_SOCKET`` (Type=notify: READY=1,
   STATUS=, WATCHDOG=1 are received and timed) and ``WATCHDOG_USEC`` (WatchdogSec=2s);
5. once every daemon reports READY (sd_notify, or its status on Zenoh), the start command
   ``<prefix>/cmd/start {"at_unix_s": now + failsafe.start_delay_s}``; a progress line while it runs;
6. at the end of the duration (the daemons stop by themselves at the fleet file's ``duration_s``), the stop
   command, then SIGTERM to the daemons (SIGKILL after systemd's TimeoutStopSec of 5 s), the mocks, the
   router;
7. the report: :func:`hil_mock.report.build_report` on the plants' true states (the mocks' traces,
   resampled on one time grid), plus ``robots`` (per robot: loop rate, lateness, overruns, neighbour ages,
   serial errors, CPU and memory), ``processes`` and ``mocks``.

The runner reads the daemons' status (``<prefix>/robot/*/status``, JSON at ~2 Hz) and publishes the fleet
commands with its own Zenoh session: it plays the operator's ground station. It imports nothing of the
daemon's shell.
"""

from __future__ import annotations

import bisect
import contextlib
import itertools
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Literal

import yaml

from hil_mock.report import Trace, build_report
from hil_mock.stallprobe import ProbeJournal, Stall, overlapping, read_probe_journal
from hil_mock.stm32 import send_control
from onboard.bus.config import client_config_data
from onboard.core.config import FleetConfig, fleet_to_data
from onboard.core.formation import Formation, formation_error
from onboard.core.leader import leader_reference
from onboard.core.model import Pose, RobotState
from onboard.core.statemachine import State
from onboard.core.stats import percentile
from onboard.fleetfile import load_fleet

__all__ = ["FleetOptions", "FleetResult", "ProcessStats", "run_fleet", "truth_trace"]

CLK_TCK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
STOP_TIMEOUT_S = 5.0  # systemd's TimeoutStopSec of onboard@.service
WATCHDOG_USEC = 2_000_000  # WatchdogSec=2s
READY_TIMEOUT_S = 90.0  # TimeoutStartSec
TRUTH_HZ = 100.0
CONTROLLER_COLUMNS = ("S_x", "S_y", "xi_x", "xi_y", "delta_hat_x", "delta_hat_y", "u_x", "u_y")
"""The followers' controller quantities the fleet trace takes from the daemons' recordings."""


class FleetError(RuntimeError):
    """The fleet could not be brought up (a process died, nothing became ready, ...)."""


ROUTER = -1
"""The id in ``FleetOptions.kill`` that stands for the Zenoh router (``hil-mock fleet --kill router@S``)."""


@dataclass
class FleetOptions:
    """duration_s: seconds after the start (default the fleet file's). run_dir: where everything goes (default
    a temporary directory, removed afterwards unless ``keep``). record_dir: also record every tick of every
    daemon (``--record``) and keep the mocks' traces there. kill: (robot id, t after the start) pairs:
    SIGKILL that robot's daemon then (fault injection); the id :data:`ROUTER` kills the Zenoh router.
    faults: (robot id, t after the start, command) triples: send that control command (hil_mock.stm32 fault
    switches, docs/hil.md) to the robot's mock then. mock_args: extra ``hil-mock stm32`` arguments per robot
    id."""

    duration_s: float | None = None
    run_dir: Path | None = None
    record_dir: Path | None = None
    keep: bool = False
    ready_timeout_s: float = 60.0
    start_delay_s: float | None = None
    kill: tuple[tuple[int, float], ...] = ()
    faults: tuple[tuple[int, float, dict[str, Any]], ...] = ()  # (robot id, t after the start, mock command)
    mock_args: dict[int, list[str]] = field(default_factory=dict)
    realtime: Literal["auto", "on", "off"] = "auto"
    progress: Callable[[str], None] | None = None
    stop_event: threading.Event | None = None  # set it (e.g. from a signal handler) to end the run early


@dataclass
class ProcessStats:
    name: str
    pid: int
    exit_code: int | None = None
    cpu_s: float = 0.0  # user + system over the measured window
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


@dataclass
class FleetResult:
    report: dict[str, Any]
    trace: Trace
    run_dir: Path
    exit_code: int
    failures: tuple[str, ...] = ()  # one paragraph per process that did not exit cleanly (log tail included)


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


def _proc_cpu_s(pid: int) -> float | None:
    """utime + stime of a live process (children not included), from /proc."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as f:
            fields_ = f.read().rsplit(")", 1)[1].split()
        return (int(fields_[11]) + int(fields_[12])) / CLK_TCK
    except (OSError, IndexError, ValueError):
        return None


def _host_busy_s() -> tuple[float, float] | None:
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
    busy1 = _host_busy_s()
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
cores, p99 510 ms, max 651 ms. With the stand-ins at FIFO 49, the real-time processes used ~150 % of the two
cores, and a daemon ticked every 10 ms while its mock decoded no command for 119 ms and tripped the watchdog.
At nice -10 the stand-ins take the CPU from any ordinary process and still leave it to the kernel's workers
and to the daemons."""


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


def _preexec(stand_in: bool, realtime: bool = False, probe: bool = False) -> Callable[[], None] | None:
    if not sys.platform.startswith("linux"):
        return None
    if stand_in:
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
    ) -> None:
        """``stand_in``: the process plays another machine (mock STM32, router): nice -10 with
        ``realtime``, else nice 10. ``realtime``: a daemon started as under systemd/onboard-realtime.conf
        (SCHED_FIFO 50); with ``probe``, the stall probe (SCHED_FIFO 51)."""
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
            preexec_fn=_preexec(stand_in, realtime, probe),
        )
        self.stats = ProcessStats(name, self.popen.pid)
        self._cpu0: float | None = None
        self._t0 = 0.0

    @property
    def pid(self) -> int:
        return self.popen.pid

    def alive(self) -> bool:
        return self.popen.poll() is None

    def mark(self) -> None:
        """Start of the measured window (the run's start)."""
        self._cpu0 = _proc_cpu_s(self.pid)
        self._t0 = time.monotonic()

    def sample(self) -> None:
        """End of the window so far: CPU seconds since :meth:`mark` and the memory now."""
        cpu = _proc_cpu_s(self.pid)
        if cpu is not None and self._cpu0 is not None:
            self.stats.cpu_s = cpu - self._cpu0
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


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _console_script(name: str) -> list[str] | None:
    """The console script installed next to this interpreter (a venv's bin/), else on PATH."""
    here = Path(sys.executable).parent / name
    if here.exists():
        return [str(here)]
    found = shutil.which(name)
    return [found] if found else None


_INLINE_ROUTER = """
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


# ------------------------------------------------------------------------------------------------ sd_notify


class NotifyReceiver:
    """The systemd side of sd_notify for one unit: a datagram socket; READY=1, STATUS=, WATCHDOG=1 timed."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.setblocking(False)
        self.ready_mono: float | None = None
        self.stopping = False
        self.status = ""
        self.watchdog_pings: list[float] = []

    def poll(self) -> None:
        while True:
            try:
                data = self.sock.recv(4096)
            except (BlockingIOError, OSError):
                return
            now = time.monotonic()
            for line in data.decode("utf-8", "replace").splitlines():
                if line == "READY=1" and self.ready_mono is None:
                    self.ready_mono = now
                elif line == "WATCHDOG=1":
                    self.watchdog_pings.append(now)
                elif line == "STOPPING=1":
                    self.stopping = True
                elif line.startswith("STATUS="):
                    self.status = line[7:]

    def watchdog_misses(self, since: float, until: float, usec: int = WATCHDOG_USEC) -> int:
        """Intervals longer than WatchdogSec without a ping (systemd would have killed the unit)."""
        if self.ready_mono is None or not self.watchdog_pings:
            return 0
        limit = usec / 1e6
        pts = [since, *[p for p in self.watchdog_pings if since <= p <= until], until]
        return sum(1 for a, b in itertools.pairwise(pts) if b - a > limit)

    def close(self) -> None:
        self.sock.close()
        with contextlib.suppress(OSError):
            self.path.unlink()


# ------------------------------------------------------------------------------------------------ Zenoh


class FleetBus:
    """The runner's Zenoh client session: latest status per robot, fleet commands."""

    def __init__(self, cfg: FleetConfig, endpoint: str) -> None:
        import zenoh

        self.prefix = f"{cfg.zenoh.key_prefix}/{cfg.name}"
        zc = zenoh.Config()
        zc.insert_json5("mode", '"client"')
        zc.insert_json5("connect/endpoints", json.dumps([endpoint]))
        zc.insert_json5("scouting/multicast/enabled", "false")
        zc.insert_json5("connect/timeout_ms", "10000")
        self._raw: dict[int, bytes] = {}
        self._lock = threading.Lock()
        self.session: Any = zenoh.open(zc)
        head = f"{self.prefix}/robot/"

        def on_status(sample: Any) -> None:  # zenoh's thread: keep it trivial
            key = str(sample.key_expr)
            rid = key[len(head) :].split("/", 1)[0]
            if rid.isdigit():
                with self._lock:
                    self._raw[int(rid)] = bytes(sample.payload.to_bytes())

        self._sub: Any = self.session.declare_subscriber(f"{self.prefix}/robot/*/status", on_status)

    def statuses(self) -> dict[int, dict[str, Any]]:
        with self._lock:
            raw = dict(self._raw)
        out: dict[int, dict[str, Any]] = {}
        for rid, payload in raw.items():
            with contextlib.suppress(ValueError):
                obj = json.loads(payload)
                if isinstance(obj, dict):
                    out[rid] = obj
        return out

    def command(self, name: str, body: dict[str, Any]) -> None:
        self.session.put(f"{self.prefix}/cmd/{name}", json.dumps(body).encode())

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._sub.undeclare()
        with contextlib.suppress(Exception):
            self.session.close()


# ------------------------------------------------------------------------------------------------ files


def fleet_file_for_run(cfg: FleetConfig, endpoint: str, duration_s: float, path: Path) -> FleetConfig:
    """Write the run's copy of the fleet file (zenoh endpoints, duration) and return it as loaded back."""
    data = fleet_to_data(cfg)
    z = dict(data.get("zenoh") or {})
    z.update({"mode": "client", "connect": [endpoint], "router_listen": [endpoint], "listen": []})
    data["zenoh"] = z
    data["duration_s"] = duration_s
    path.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    return load_fleet(path)


def zenoh_client_config(cfg: FleetConfig, endpoint: str) -> dict[str, Any]:
    """The daemons' ``--zenoh-config``, for this run's router: the configuration deploy renders for a
    robot (onboard.bus.config.client_config_data), without TLS."""
    return client_config_data(cfg.zenoh, mode="client", connect=[endpoint], listen=())


def read_truth(path: Path) -> tuple[dict[str, Any], list[list[Any]]]:
    """A mock's true-state trace: (header, rows ``[wall_s, x, y, yaw, v, ω, [τ×4], armed]``)."""
    header: dict[str, Any] = {}
    rows: list[list[Any]] = []
    with open(path, encoding="utf-8") as f:
        for n, line in enumerate(f):
            line = line.strip()
            if not line:
                continue
            try:
                obj = json.loads(line)
            except ValueError:
                continue  # a line cut short by a kill
            if n == 0 and isinstance(obj, dict):
                header = obj
            elif isinstance(obj, list) and len(obj) == 8:
                rows.append(obj)
    return header, rows


def truth_trace(
    cfg: FleetConfig,
    truths: dict[int, list[list[Any]]],
    t0_unix_s: float,
    t_end_s: float,
    rate_hz: float = TRUTH_HZ,
    recordings: dict[int, Trace] | None = None,
) -> Trace:
    """The fleet's true states on one time grid (t = 0 at ``t0_unix_s``) in the simulator's trace format:
    head points, headings, speeds, applied torques (zero-order hold), the leader's reference and every
    follower's true η (formation frame: the leader's true heading; docs/design.md §4.1, as the simulator).

    ``recordings``: the daemons' per-tick recordings; the followers' own controller quantities (S, ξ, δ̂, u:
    computed from their estimates) are added from them, held from one recorded tick to the next."""
    formation = Formation.from_config(cfg)
    h = formation.vehicle.head_offset_m
    ids = [r.id for r in cfg.robots]
    followers = [i for i in ids if i != cfg.leader_id]
    cols = ["t_s", "ref.v_mps", "ref.omega_radps"]
    for k in ids:
        cols += [f"{k}.{n}" for n in ("x_m", "y_m", "yaw_rad", "v_mps", "omega_radps")]
        cols += [f"{k}.tau_{w}_nm" for w in ("fl", "rl", "fr", "rr")]
    for i in followers:
        cols += [f"{i}.eta_x_m", f"{i}.eta_y_m"]
    held: list[tuple[list[float], list[list[float]]]] = []  # per recorded follower: tick times, columns
    for i, rec in sorted((recordings or {}).items()):
        names = [f"{i}.{c}" for c in CONTROLLER_COLUMNS if f"{i}.{c}" in rec]
        if i not in followers or not names or "t_s" not in rec:
            continue
        rt = rec["t_s"]
        ok = [q for q in range(len(rt)) if math.isfinite(rt[q])]
        held.append(([rt[q] for q in ok], [[rec[c][q] for q in ok] for c in names]))
        cols += names
    trace = Trace(
        cols,
        {
            "scenario": cfg.name,
            "source": "hil-mock fleet (true states)",
            "control_hz": cfg.rates.control_hz,
            "physics_hz": cfg.rates.physics_hz,
        },
    )
    walls = {k: [r[0] for r in truths[k]] for k in ids}
    n = math.floor(t_end_s * rate_hz + 1e-9) + 1
    frame = cfg.controller.frame
    for s in range(n):
        t = s / rate_hz
        wall = t0_unix_s + t
        states: dict[int, RobotState] = {}
        row: list[float] = [t]
        ref = leader_reference(cfg.leader, t)
        row += [ref.v_mps, ref.omega_radps]
        for k in ids:
            rows, w = truths[k], walls[k]
            j = bisect.bisect_right(w, wall)
            if j == 0 or j >= len(rows):
                return trace if len(trace) else _raise_short(k)
            a, b = rows[j - 1], rows[j]
            f = (wall - a[0]) / (b[0] - a[0]) if b[0] > a[0] else 0.0
            x, y, yaw, v, om = (a[q] + f * (b[q] - a[q]) for q in range(1, 6))
            pose = Pose(x, y, yaw)
            states[k] = RobotState.from_centroid(pose, v, om, h)
            st = states[k]
            row += [st.x_m, st.y_m, yaw, v, om, *a[6]]
        lead = states[cfg.leader_id]
        for i in followers:
            nbs = {
                j: RobotState(
                    s_.x_m, s_.y_m, s_.yaw_rad, s_.v_mps, s_.omega_radps, lead.yaw_rad, lead.omega_radps
                )
                for j, s_ in states.items()
            }
            err = formation_error(formation, i, states[i], nbs, frame)
            row += [err.eta_x, err.eta_y]
        for times, values in held:
            q = bisect.bisect_right(times, t + 1e-9) - 1
            row += [v[q] if q >= 0 else math.nan for v in values]
        trace.append_values(row)
    return trace


def _raise_short(robot_id: int) -> Trace:
    raise FleetError(f"robot {robot_id}: its true-state trace does not cover the start of the run")


def _journal(path: Path) -> list[dict[str, Any]]:
    """The JSON lines a daemon wrote to its journal (stdout/stderr), others skipped."""
    out: list[dict[str, Any]] = []
    with contextlib.suppress(OSError), open(path, encoding="utf-8", errors="replace") as f:
        for line in f:
            line = line.strip()
            if line.startswith("{"):
                with contextlib.suppress(ValueError):
                    obj = json.loads(line)
                    if isinstance(obj, dict):
                        out.append(obj)
    return out


def _percentile(values: Sequence[float], q: float) -> float | None:
    """onboard.core.stats.percentile of unsorted values; None for none."""
    return percentile(sorted(values), q) if values else None


def recording_stats(
    path: Path, robot_id: int, period_s: float | None = None, stalls: Sequence[Stall] = ()
) -> dict[str, Any]:
    """Loop rate, lateness and neighbour ages of one daemon's recording, over its RUNNING ticks (t_s ≥ 0).

    With ``period_s``: ``late_wakeups``, the ticks that started half a period or more after their deadline,
    and ``late_wakeups_host_stall``, those of them during which the stall probe was held off too (``stalls``):
    the host's doing, not ours. A tick's own work takes a fraction of a millisecond, so an overrun (work
    ending past the next deadline) follows such a wake-up."""
    trace = Trace.read_jsonl(path)
    if not len(trace) or "t_s" not in trace:
        return {}
    t = trace["t_s"]
    k = robot_id
    state = trace.columns.get(f"{k}.state")
    lat_col = trace.columns.get(f"{k}.lateness_us")
    ages = [trace[c] for c in trace.names if c.startswith(f"{k}.age_") and c.endswith("_s")]
    idx = [q for q in range(len(trace)) if math.isfinite(t[q]) and t[q] >= 0.0]
    if state is not None:
        idx = [q for q in idx if state[q] == float(State.RUNNING)]
    if len(idx) < 2:
        return {}
    span = t[idx[-1]] - t[idx[0]]
    lat = [lat_col[q] for q in idx if math.isfinite(lat_col[q])] if lat_col is not None else []
    unix = trace.columns.get("unix_s")
    age_ms = [col[q] * 1e3 for col in ages for q in idx if math.isfinite(col[q])]
    out: dict[str, Any] = {}
    if period_s is not None:
        late = [q for q in idx if lat_col[q] >= 0.5 * period_s * 1e6] if lat_col is not None else []
        out["late_wakeups"] = len(late)
        if unix is not None and lat_col is not None:  # a wake-up's lateness ends at its tick's wall time
            shared = [
                q for q in late if overlapping(unix[q] - lat_col[q] * 1e-6, unix[q], stalls) is not None
            ]
            out["late_wakeups_host_stall"] = len(shared)
    return {
        **out,
        "ticks": len(idx),
        "loop_hz": (len(idx) - 1) / span if span > 0 else None,
        "lateness_p50_us": _percentile(lat, 0.5),
        "lateness_p99_us": _percentile(lat, 0.99),
        "lateness_max_us": max(lat) if lat else None,
        "neighbour_age_p50_ms": _percentile(age_ms, 0.5),
        "neighbour_age_p99_ms": _percentile(age_ms, 0.99),
    }


# ------------------------------------------------------------------------------------------------ the run


class FleetRun:
    """One run; :func:`run_fleet` is the entry point."""

    def __init__(self, cfg: FleetConfig, opts: FleetOptions) -> None:
        self.opts = opts
        if opts.realtime == "off":
            self.realtime = False
        else:
            self.realtime = realtime_permitted()
            if opts.realtime == "on" and not self.realtime:
                raise FleetError(
                    "--realtime on: this host does not permit SCHED_FIFO (needs root or CAP_SYS_NICE)"
                )
        self.duration_s = opts.duration_s if opts.duration_s is not None else cfg.duration_s
        self.temporary = opts.run_dir is None  # removed after a successful run; kept after a failure
        if opts.run_dir is not None:
            self.run_dir = Path(opts.run_dir)
            self.run_dir.mkdir(parents=True, exist_ok=True)
        else:
            self.run_dir = Path(tempfile.mkdtemp(prefix="hil-fleet-"))
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.fleet_path = self.run_dir / "fleet.yaml"
        self.cfg = fleet_file_for_run(cfg, self.endpoint, self.duration_s, self.fleet_path)
        self.zenoh_path = self.run_dir / "zenoh-client.json5"
        self.zenoh_path.write_text(json.dumps(zenoh_client_config(self.cfg, self.endpoint), indent=1))
        self.ids = [r.id for r in self.cfg.robots]
        self.router: Child | None = None
        self.probes: list[Child] = []
        self.mocks: dict[int, Child] = {}
        self.daemons: dict[int, Child] = {}
        self.notify: dict[int, NotifyReceiver] = {}
        self.devices: dict[int, str] = {}
        self.bus: FleetBus | None = None
        self.start_at: float | None = None
        self.events: list[dict[str, Any]] = []
        self.stopped_by: str | None = None
        self._last_status: dict[int, dict[str, Any]] = {}
        self._overruns_at_end: dict[int, int] = {}
        self._run_mono = (0.0, 0.0)  # monotonic start and end of the run
        self._host_busy0: tuple[float, float] | None = None
        self._self_cpu0 = 0.0
        self._host: dict[str, Any] = {}
        self._stalls: list[Stall] = []
        self._probe_journals: list[ProbeJournal] = []

    def _say(self, text: str) -> None:
        if self.opts.progress is not None:
            self.opts.progress(text)

    def _stop_requested(self) -> bool:
        return self.opts.stop_event is not None and self.opts.stop_event.is_set()

    # -- bring-up -------------------------------------------------------------------------------------
    def start_probes(self) -> None:
        """The host-stall probes (hil_mock/stallprobe.py), one pinned to each CPU this process may use, above
        the daemons when they run real-time."""
        cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else [None]
        for cpu in cpus[:MAX_PROBES]:
            argv = [
                sys.executable,
                "-m",
                "hil_mock.stallprobe",
                *([] if cpu is None else ["--cpu", str(cpu)]),
            ]
            name = "stall-probe" if cpu is None else f"stall-probe-{cpu}"
            self.probes.append(
                Child(name, argv, self.run_dir / f"{name}.log", realtime=self.realtime, probe=True)
            )

    def start_router(self) -> None:
        cmd = _console_script("onboard-router")
        if cmd is not None:
            argv = [*cmd, "--listen", self.endpoint, "--config", str(self.fleet_path), "--log-format", "json"]
        else:
            argv = [sys.executable, "-c", _INLINE_ROUTER, self.endpoint]
        self.router = Child(
            "router", argv, self.run_dir / "router.log", stand_in=True, realtime=self.realtime
        )
        deadline = time.monotonic() + 15.0
        while time.monotonic() < deadline:
            if not self.router.alive():
                raise FleetError(
                    f"the router exited with {self.router.popen.returncode}: see {self.router.log_path}"
                )
            with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", self.port), 0.2):
                return
            time.sleep(0.05)
        raise FleetError(f"the router does not listen on {self.endpoint} after 15 s")

    def _recording(self, kind: str, rid: int) -> Path:
        base = self.opts.record_dir if self.opts.record_dir is not None else self.run_dir
        base.mkdir(parents=True, exist_ok=True)
        return base / f"{kind}{rid}.jsonl"

    def start_mocks(self) -> None:
        cmd = _console_script("hil-mock") or [sys.executable, "-m", "hil_mock.cli"]
        for rid in self.ids:
            link = self.run_dir / f"robot{rid}.tty"
            argv = [
                *cmd,
                "stm32",
                "--config",
                str(self.fleet_path),
                "--id",
                str(rid),
                "--link",
                str(link),
                "--trace",
                str(self._recording("truth", rid)),
                "--trace-hz",
                str(TRUTH_HZ),
                "--summary",
                str(self.run_dir / f"mock{rid}.json"),
                "--control",
                str(self.run_dir / f"mock{rid}.sock"),
                *self.opts.mock_args.get(rid, []),
            ]
            self.mocks[rid] = Child(
                f"mock-{rid}",
                argv,
                self.run_dir / f"mock{rid}.log",
                stdout_pipe=True,
                stand_in=True,
                realtime=self.realtime,
            )
        for rid, child in self.mocks.items():
            line = _readline(child, 20.0)
            if not line:
                raise FleetError(
                    f"mock {rid} printed no device (exit {child.popen.poll()}): see {child.log_path}"
                )
            self.devices[rid] = line

    def start_daemons(self) -> None:
        cmd = _console_script("onboard") or [sys.executable, "-m", "onboard.cli"]
        base_env = {
            k: v
            for k, v in os.environ.items()
            if k in ("PATH", "LANG", "LC_ALL", "HOME", "TZ", "PYTHONPATH", "VIRTUAL_ENV")
        }
        for r in self.cfg.robots:
            sock = self.run_dir / f"notify{r.id}.sock"
            self.notify[r.id] = NotifyReceiver(sock)
            env = {
                **base_env,
                "NOTIFY_SOCKET": str(sock),
                "WATCHDOG_USEC": str(WATCHDOG_USEC),
                "INVOCATION_ID": f"hil-{os.getpid()}-{r.id}",
                "PYTHONFAULTHANDLER": "1",  # as systemd/onboard@.service: a crash dumps every thread's stack
            }
            argv = [
                *cmd,
                "--role",
                r.role,
                "--id",
                str(r.id),
                "--config",
                str(self.fleet_path),
                "--zenoh-config",
                str(self.zenoh_path),
                "--serial",
                self.devices[r.id],
                "--log-format",
                "json",
                "--record",
                str(self._recording("robot", r.id)),
            ]
            self.daemons[r.id] = Child(
                f"daemon-{r.id}",
                argv,
                self.run_dir / f"daemon{r.id}.log",
                env=env,
                cwd="/",
                realtime=self.realtime,
            )

    def children(self) -> list[Child]:
        out = [*self.daemons.values(), *self.mocks.values()]
        out += [self.router] if self.router is not None else []
        return out + self.probes

    def _states(self) -> dict[int, str]:
        assert self.bus is not None
        st = self.bus.statuses()
        self._last_status.update(st)
        return {rid: str(s.get("state", "?")) for rid, s in st.items()}

    def _check_alive(self, allow_dead: Iterable[int] = ()) -> None:
        allow_dead = set(allow_dead)
        router = [self.router] if self.router and ROUTER not in allow_dead else []
        for c in [*self.mocks.values(), *router]:
            if not c.alive():
                raise FleetError(f"{c.name} exited with {c.popen.returncode}: see {c.log_path}")
        for rid, c in self.daemons.items():
            if rid not in allow_dead and not c.alive():
                raise FleetError(f"{c.name} exited with {c.popen.returncode}: see {c.log_path}")

    def wait_ready(self) -> None:
        deadline = time.monotonic() + min(self.opts.ready_timeout_s, READY_TIMEOUT_S)
        last_say = 0.0
        while True:
            for n in self.notify.values():
                n.poll()
            self._check_alive()
            states = self._states()
            # READY in the status: calibrated, versions matched, in-neighbours fresh (sd_notify's READY=1
            # comes after the calibration, before the neighbours are known: it is recorded, not waited for)
            if all(states.get(rid) == "READY" for rid in self.ids):
                return
            if self._stop_requested():
                raise FleetError("stopped before the start")
            now = time.monotonic()
            if now > deadline:
                raise FleetError(
                    f"not every daemon became READY within {self.opts.ready_timeout_s:.0f} s: "
                    f"{ {rid: states.get(rid, 'no status') for rid in self.ids} }"
                )
            if now - last_say > 1.0:
                last_say = now
                self._say(
                    "waiting for READY: " + " ".join(f"{rid}:{states.get(rid, '-')}" for rid in self.ids)
                )
            time.sleep(0.1)

    def send_start(self) -> None:
        assert self.bus is not None
        delay = (
            self.opts.start_delay_s
            if self.opts.start_delay_s is not None
            else self.cfg.failsafe.start_delay_s
        )
        self.start_at = time.time() + delay
        body = {"at_unix_s": self.start_at}
        self.bus.command("start", body)
        self.events.append({"event": "start", "at_unix_s": self.start_at, "sent_unix_s": time.time()})
        # the command may be lost (congestion control DROP): repeat until every robot has it scheduled
        t_end = time.monotonic() + delay * 0.8
        while time.monotonic() < t_end:
            time.sleep(0.2)
            st = self.bus.statuses()
            if all(st.get(rid, {}).get("start_at_unix_s") for rid in self.ids):
                return
            self.bus.command("start", body)

    # -- the run --------------------------------------------------------------------------------------
    def run(self) -> None:
        assert self.start_at is not None
        t_stop = self.start_at + self.duration_s
        kills = sorted(self.opts.kill, key=lambda k: k[1])
        faults = sorted(self.opts.faults, key=lambda f: f[1])
        self._run_mono = (time.monotonic(), time.monotonic())
        self._host_busy0 = _host_busy_s()
        self._self_cpu0 = time.process_time()
        killed: set[int] = set()
        for c in self.children():
            c.mark()
        last_say = 0.0
        while True:
            now = time.time()
            t = now - self.start_at
            if now >= t_stop + 0.3 or self._stop_requested():
                if self._stop_requested():
                    self.stopped_by = self.stopped_by or "signal"
                break
            while kills and t >= kills[0][1]:
                rid, _ = kills.pop(0)
                if rid == ROUTER and self.router is not None:
                    self.router.sample()
                    self.events.append({"event": "kill", "robot": "router", "t_s": t, "unix_s": time.time()})
                    self.router.kill()
                    killed.add(rid)
                elif rid in self.daemons:
                    self.daemons[rid].sample()
                    self.events.append({"event": "kill", "robot": rid, "t_s": t, "unix_s": time.time()})
                    self.daemons[rid].kill()
                    killed.add(rid)
            while faults and t >= faults[0][1]:
                rid, _, cmd = faults.pop(0)
                sent = time.time()
                try:
                    reply = send_control(str(self.run_dir / f"mock{rid}.sock"), cmd)
                    ok = bool(reply.get("ok"))
                except (OSError, ValueError) as e:
                    ok, reply = False, {"error": str(e)}
                event = {"event": "fault", "robot": rid, "command": cmd, "t_s": t, "unix_s": sent}
                self.events.append(event if ok else {**event, "error": reply.get("error")})
            for n in self.notify.values():
                n.poll()
            self._check_alive(allow_dead=killed)
            if time.monotonic() - last_say >= 1.0:
                last_say = time.monotonic()
                self._say(self._progress_line(t))
            time.sleep(0.1)
        self._run_mono = (self._run_mono[0], time.monotonic())
        for c in self.children():
            if c.alive():
                c.sample()
        ours = sum(c.stats.cpu_s for c in self.children()) + time.process_time() - self._self_cpu0
        self._host = host_load(self._host_busy0, ours, self._run_mono[1] - self._run_mono[0])
        self._states()
        self._overruns_at_end = self._overrun_counters()

    def _overrun_counters(self) -> dict[int, int]:
        """The daemons' cumulative overrun counters in their latest status (≤ 0.5 s old)."""
        out: dict[int, int] = {}
        for rid, st in self._last_status.items():
            n = (st.get("loop") or {}).get("overruns")
            if isinstance(n, int):
                out[rid] = n
        return out

    def _progress_line(self, t: float) -> str:
        states = self._states()
        parts = []
        worst = 0.0
        for rid in self.ids:
            s = self._last_status.get(rid, {})
            parts.append(f"{rid}:{states.get(rid, '-')}")
            f = s.get("formation") or {}
            for k in ("eta_x_m", "eta_y_m"):
                v = f.get(k)
                if isinstance(v, (int, float)) and math.isfinite(v):
                    worst = max(worst, abs(v))
        cpu = []
        for c in [*self.daemons.values(), *self.mocks.values()]:
            p = c.cpu_percent_now()
            cpu.append("-" if p is None else f"{p:.0f}")
        return (
            f"t={t:6.1f}/{self.duration_s:.0f} s  {' '.join(parts)}  max|η|={worst:.3f} m  "
            f"cpu% daemons {'/'.join(cpu[: len(self.daemons)])} mocks {'/'.join(cpu[len(self.daemons) :])}"
        )

    def shutdown(self) -> None:
        """The clean way down: stop command, SIGTERM the daemons, then the mocks, then the router."""
        if self.bus is not None and self.start_at is not None and self.stopped_by is None:
            with contextlib.suppress(Exception):
                self.bus.command("stop", {"reason": "hil-mock fleet: end of run"})
            deadline = time.monotonic() + 1.5
            while time.monotonic() < deadline:
                states = self._states()
                if all(states.get(r) == "STOPPED" or not self.daemons[r].alive() for r in self.ids):
                    break
                time.sleep(0.1)
        for c in self.children():  # a run cut short by an error was not sampled at its end
            if c.alive() and c.stats.window_s == 0.0:
                c.sample()
        with contextlib.suppress(Exception):
            if self.bus is not None:
                self._states()
        stop_all(self.daemons.values())
        stop_all(self.mocks.values())
        if self.bus is not None:
            self.bus.close()
            self.bus = None
        if self.router is not None:
            stop_all([self.router])
        stop_all(self.probes)
        for n in self.notify.values():
            n.poll()
            n.close()
        for c in self.children():
            c.close()

    # -- the report -----------------------------------------------------------------------------------
    def report(self) -> tuple[dict[str, Any], Trace]:
        assert self.start_at is not None
        truths: dict[int, list[list[Any]]] = {}
        for rid in self.ids:
            _, rows = read_truth(self._recording("truth", rid))
            truths[rid] = rows
        t_end = min(rows[-1][0] for rows in truths.values() if rows) - self.start_at
        t_end = min(t_end, self.duration_s)
        if t_end <= 0:
            raise FleetError("the run ended before its start")
        recordings: dict[int, Trace] = {}
        for rid in self.ids:
            with contextlib.suppress(OSError, ValueError):
                recordings[rid] = Trace.read_jsonl(self._recording("robot", rid))
        trace = truth_trace(self.cfg, truths, self.start_at, t_end, recordings=recordings)
        self._probe_journals = [read_probe_journal(_journal(p.log_path)) for p in self.probes]
        self._stalls = [s for j in self._probe_journals for s in j.stalls]
        rep = build_report(self.cfg, trace)
        rep["wall_s"] = t_end
        rep["sim_s"] = t_end
        rep["source"] = "hil-mock fleet"
        rep["start_at_unix_s"] = self.start_at
        rep["stopped_by"] = self.stopped_by or "end of run"
        rep["events"] = self.events
        rep["robots"] = {str(rid): self._robot_metrics(rid, truths[rid]) for rid in self.ids}
        rep["processes"] = {c.name: c.stats.as_dict() for c in self.children()}
        total = sum(c.stats.cpu_percent for c in self.children() if c not in self.probes)
        rep["cpu_percent_total"] = round(total, 1)
        rep["cpu_cores"] = os.cpu_count()
        rep["host"] = {
            **self._host,
            "daemon_scheduling": f"fifo-{DAEMON_RT_PRIORITY}" if self.realtime else "other",
            "stand_in_scheduling": (
                f"nice {STAND_IN_RT_NICE:+d}" if self.realtime else f"nice {STAND_IN_NICE:+d}"
            ),
            "stall_probe": self._stall_probe_summary(t_end),
        }
        rep["mocks"] = {str(rid): self._mock_summary(rid) for rid in self.ids}
        for rid, m in rep["mocks"].items():  # --mcu qemu: QEMU is the mock's child, not ours
            if m and m.get("qemu_cpu_percent") is not None:
                rep["robots"][rid]["qemu_cpu_percent"] = round(m["qemu_cpu_percent"], 1)
                rep["cpu_percent_total"] = round(rep["cpu_percent_total"] + m["qemu_cpu_percent"], 1)
        rep["overruns_total"] = sum(int(r.get("overruns") or 0) for r in rep["robots"].values())
        rep["overruns_unexplained_total"] = sum(
            int(r.get("overruns_unexplained") or 0) for r in rep["robots"].values()
        )
        return rep, trace

    def _overrun_attribution(
        self, journal: list[dict[str, Any]], overruns: int | None, running_at: float | None
    ) -> dict[str, Any]:
        """Each overrun the daemon logged during the run, laid against the stall probe's stalls: those the
        probe shared were the host's (``overruns_host_stall``), the others ours (``overruns_unexplained``,
        which also counts overruns the daemon counted but did not log)."""
        assert self.start_at is not None
        since = self.start_at if running_at is None else running_at
        events = []
        for e in journal:
            d, done = e.get("deadline_unix_s"), e.get("done_unix_s")
            if e.get("event") != "overrun" or not isinstance(d, (int, float)):
                continue
            if not isinstance(done, (int, float)) or d < since:
                continue
            stall = overlapping(d, done, self._stalls)
            events.append(
                {
                    "t_s": round(d - self.start_at, 3),
                    "late_ms": e.get("late_ms"),
                    "work_ms": e.get("work_ms"),
                    "host_stall_ms": None if stall is None else round(stall.gap_s * 1e3, 1),
                }
            )
        host = sum(1 for e in events if e["host_stall_ms"] is not None)
        return {
            "overrun_events": events,
            "overruns_host_stall": host,
            "overruns_unexplained": None if overruns is None else max(0, overruns - host),
        }

    def _stall_probe_summary(self, t_end: float) -> dict[str, Any]:
        """What the stall probe saw during the run (stalls overlapping [start, start + t_end])."""
        assert self.start_at is not None
        lo, hi = self.start_at, self.start_at + t_end
        in_run = [x for x in self._stalls if x.end_unix_s >= lo and x.start_unix_s <= hi]
        sums = [j.summary for j in self._probe_journals if j.summary is not None]
        held = [j.held_off_percent(lo, hi) for j in self._probe_journals]
        return {
            "scheduling": f"fifo-{PROBE_RT_PRIORITY}" if self.realtime else "other",
            "probes": len(self.probes),
            "ran": bool(self.probes) and len(sums) == len(self.probes),
            "wakeups": min((int(x.get("wakeups") or 0) for x in sums), default=None),  # of the least awake
            "threshold_ms": sums[0].get("threshold_ms") if sums else None,
            "stalls": len(in_run),
            "max_gap_ms": round(max((x.gap_s for x in in_run), default=0.0) * 1e3, 1),
            "stalled_ms": round(sum(x.gap_s for x in in_run) * 1e3, 1),
            # during the run, the worst probe's (None: no probe's intervals cover the run)
            "held_off_percent": max((h for h in held if h is not None), default=None),
            # over each probe's whole life (bring-up included), the worst probe's
            "gap_p99_ms": max((float(x.get("gap_p99_ms") or 0.0) for x in sums), default=None),
            "gap_p999_ms": max((float(x.get("gap_p999_ms") or 0.0) for x in sums), default=None),
        }

    def _mock_summary(self, rid: int) -> dict[str, Any] | None:
        path = self.run_dir / f"mock{rid}.json"
        try:
            data: dict[str, Any] = json.loads(path.read_text())
        except (OSError, ValueError):
            return None
        return {
            "last_command": data.get("last_command"),
            "first_torque_unix_s": data.get("board", {}).get("first_torque_wall_s"),
            "watchdog_trips": data.get("watchdog_trips"),
            "faults": data.get("faults"),
            "rx": data.get("decoder"),
            "telemetry_frames": data.get("board", {}).get("telemetry"),
            "mcu": data.get("mcu", "python"),
            "qemu_cpu_percent": data.get("qemu_cpu_percent"),
        }

    def _robot_metrics(self, rid: int, truth: list[list[Any]]) -> dict[str, Any]:
        d = self.daemons[rid]
        out: dict[str, Any] = {
            "loop_hz": None,
            "lateness_p50_us": None,
            "lateness_p99_us": None,
            "lateness_max_us": None,
            "overruns": None,
            "neighbour_age_p50_ms": None,
            "neighbour_age_p99_ms": None,
            "crc_errors": None,
            "resyncs": None,
            "cpu_percent": round(d.stats.cpu_percent, 2),
            "rss_mb": round(d.stats.rss_mb, 1),
            "exit_code": d.stats.exit_code,
        }
        # The daemon resets its loop statistics when it enters RUNNING: its counter covers the run only.
        end = self._overruns_at_end.get(rid)
        if end is not None:
            out["overruns"] = end
        rec = self._recording("robot", rid)
        if rec.exists():
            with contextlib.suppress(OSError, ValueError):
                stats = recording_stats(rec, rid, 1.0 / self.cfg.rates.control_hz, self._stalls)
                out.update({k: v for k, v in stats.items() if k != "ticks"})
        journal = _journal(d.log_path)
        stopped = [e for e in journal if e.get("event") == "stopped"]
        # the daemon's own counter covers its whole life (start-up and calibration included)
        out["overruns_lifetime"] = stopped[-1].get("overruns") if stopped else None
        if stopped and isinstance(stopped[-1].get("overruns"), int):  # the final count, from the journal
            out["overruns"] = stopped[-1]["overruns"]
        for k in ("neighbour_arrival_age_p50_ms", "neighbour_arrival_age_p99_ms"):  # only the daemon knows
            out[k] = stopped[-1].get(k) if stopped else None
        st = self._last_status.get(rid)
        if st is not None:
            loop = st.get("loop") or {}
            if out["overruns_lifetime"] is None:
                out["overruns_lifetime"] = loop.get("overruns")
            link = st.get("link") or {}
            for k in ("crc_errors", "resyncs"):
                if k in link:
                    out[k] = link[k]
            for k in ("loop_hz", "lateness_p50_us", "lateness_p99_us", "lateness_max_us"):
                if out[k] is None and k in loop:
                    out[k] = loop[k]
        trans = [e for e in journal if e.get("event") == "transition"]
        running = [e for e in trans if e.get("dst") == "RUNNING"]
        stopping = [e for e in trans if e.get("src") == "RUNNING"]
        out["running_at_unix_s"] = running[0].get("at_unix_s") if running else None
        out["stopped_at_unix_s"] = stopping[0].get("at_unix_s") if stopping else None
        out["stop_cause"] = stopping[0].get("cause") if stopping else None
        out.update(self._overrun_attribution(journal, out["overruns"], out["running_at_unix_s"]))
        n = self.notify.get(rid)
        if n is not None:
            out["sd_ready"] = n.ready_mono is not None
            out["sd_watchdog_pings"] = len(n.watchdog_pings)
            # gaps longer than WatchdogSec during the run: systemd would have killed the daemon
            out["sd_watchdog_misses"] = n.watchdog_misses(*self._run_mono)
        assert self.start_at is not None
        out["torque_before_start"] = any(
            row[0] < self.start_at - 0.005 and any(abs(x) > 0 for x in row[6]) for row in truth
        )
        return out


def _readline(child: Child, timeout_s: float) -> str:
    """The first stdout line of a child (a mock prints its device path), or '' after the timeout."""
    assert child.popen.stdout is not None
    result: list[bytes] = []
    th = threading.Thread(target=lambda: result.append(child.popen.stdout.readline()), daemon=True)  # type: ignore[union-attr]
    th.start()
    th.join(timeout_s)
    return result[0].decode().strip() if result else ""


def run_fleet(cfg: FleetConfig, opts: FleetOptions | None = None) -> FleetResult:
    """Bring the fleet up, run it, bring it down, report (see the module docstring)."""
    opts = opts or FleetOptions()
    run = FleetRun(cfg, opts)
    try:
        run.start_probes()
        run.start_router()
        run.start_mocks()
        run.bus = FleetBus(run.cfg, run.endpoint)
        run.start_daemons()
        run.wait_ready()
        run.send_start()
        run.run()
    except BaseException:
        run.shutdown()
        raise
    run.shutdown()
    report, trace = run.report()
    killed = {"router" if rid == ROUTER else f"daemon-{rid}" for rid, _ in opts.kill}
    unclean = [c for c in run.children() if c.name not in killed and c.stats.exit_code != 0]
    report["clean_exit"] = not unclean
    kept = not run.temporary or opts.keep or bool(unclean)  # the logs of a failed run are evidence
    failures = tuple(
        f"{c.name} {describe_exit(c.stats.exit_code)}"
        + (" (SIGKILL after the stop timeout)" if c.stats.killed else "")
        + f"; its log{' (kept)' if kept else ''}: {c.log_path}\n{log_tail(c.log_path)}"
        for c in unclean
    )
    result = FleetResult(report, trace, run.run_dir, 1 if unclean else 0, failures)
    if not kept:
        shutil.rmtree(run.run_dir, ignore_errors=True)
    return result
