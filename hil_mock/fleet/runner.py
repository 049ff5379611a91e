"""One HIL fleet run, from bring-up to report (the steps are in hil_mock/fleet/__init__.py)."""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import signal
import socket
import sys
import tempfile
import threading
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from hil_mock.control_socket import send_control
from hil_mock.fleet.bus import FleetBus
from hil_mock.fleet.metrics import read_journal, recording_stats, stopped_early
from hil_mock.fleet.notify import NotifyReceiver
from hil_mock.fleet.options import (
    READY_TIMEOUT_S,
    RESTART_SEC_S,
    ROUTER,
    STOP_TIMEOUT_S,
    TRUTH_HZ,
    WATCHDOG_USEC,
    FleetError,
    FleetOptions,
    FleetResult,
)
from hil_mock.fleet.processes import (
    DAEMON_RT_PRIORITY,
    EMULATOR_RT_PRIORITY,
    INLINE_ROUTER,
    MAX_PROBES,
    PROBE_RT_PRIORITY,
    STAND_IN_NICE,
    STAND_IN_RT_NICE,
    Child,
    console_script,
    describe_exit,
    faketime_env,
    free_port,
    host_busy_s,
    host_load,
    log_tail,
    realtime_permitted,
    stop_all,
)
from hil_mock.fleet.rundir import fleet_file_for_run, zenoh_client_config
from hil_mock.fleet.schedule import Action, actions, due
from hil_mock.fleet.truth import read_truth, truth_trace
from hil_mock.recordings import read_trace, write_truth_mcap
from hil_mock.report import Trace, build_report
from hil_mock.stallprobe import ProbeJournal, Stall, overlapping, read_probe_journal
from onboard.core.config import FleetConfig, RobotConfig

LONGEST_STALLS_KEPT = 10
"""How many of the stall probes' longest stalls the report lists (``host.stall_probe.longest``), with when
they ended: a timeout that stopped the fleet can be laid against them (tests/hil_verdict.py)."""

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
        self.live: Any = None  # the live view on the operator's session (--foxglove)
        self.start_at: float | None = None
        self.events: list[dict[str, Any]] = []
        self.stopped_by: str | None = None
        self._run_end_unix = math.inf  # the run's end: its duration after the start, or when it was stopped
        self._last_status: dict[int, dict[str, Any]] = {}
        self._overruns_at_end: dict[int, int] = {}
        self._run_mono = (0.0, 0.0)  # monotonic start and end of the run
        self._host_busy0: tuple[float, float] | None = None
        self._self_cpu0 = 0.0
        self._host: dict[str, Any] = {}
        self._stalls: list[Stall] = []
        self._probe_journals: list[ProbeJournal] = []
        # faults that run to their end (docs/hil.md, "Faults"): every life of every process is kept
        self.first_daemons: dict[int, Child] = {}
        self.retired: list[Child] = []  # dead processes replaced by a restart
        self.lives: dict[int, int] = {}  # daemon restarts per robot
        self.router_lives = 0
        self.induced: set[str] = set()  # processes the run killed on purpose (kill, watchdog, restart)
        self.frozen: set[int] = set()
        self.starts: list[float] = []  # every start command's t = 0 (wall time)
        self._dead: set[str] = set()  # deaths already reported
        self._respawn_at: dict[int, float] = {}  # robot -> monotonic time of its Restart=on-failure
        self._notify_now: dict[int, NotifyReceiver] = {}  # the current life's
        self.proxies: dict[int, Child] = {}  # the impaired network (hil_mock/netproxy.py), one per robot
        self._zenoh_paths: dict[
            int, Path
        ] = {}  # a daemon's Zenoh client configuration, when not the shared one
        self._clock_files: dict[int, Path] = {}  # libfaketime offsets of the daemons with a clock step
        self._clock_offsets: dict[int, float] = {}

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
        """The Zenoh router on the run's port (again after a restart: a new life, a new log)."""
        suffix = f".{self.router_lives}" if self.router_lives else ""
        cmd = console_script("onboard-router")
        if cmd is not None:
            argv = [*cmd, "--listen", self.endpoint, "--config", str(self.fleet_path), "--log-format", "json"]
            if self.impaired():  # the robots' best-effort links (docs/hil.md, "TCP or best effort")
                argv += ["--listen", f"udp/127.0.0.1:{self.port}"]
        else:
            argv = [sys.executable, "-c", INLINE_ROUTER, self.endpoint]
        self.router = Child(
            f"router{suffix}",
            argv,
            self.run_dir / f"router{suffix}.log",
            stand_in=True,
            realtime=self.realtime,
            emulator=self.opts.router_scheduling == "fifo",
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

    def impaired(self) -> bool:
        """Whether the fleet file's ``network`` section asks for anything but a perfect network."""
        n = self.cfg.network
        return bool(n.delay_s or n.jitter_s or n.loss or n.outages)

    def start_proxies(self) -> None:
        """One impaired link per robot between its daemon and the router (docs/hil.md, "The impaired
        network"): the daemon's Zenoh client connects to its proxy; the operator's session (the runner's)
        connects to the router directly."""
        if not self.impaired():
            return
        n = self.cfg.network
        cmd = console_script("hil-mock") or [sys.executable, "-m", "hil_mock.cli"]
        for rid in self.ids:
            argv = [
                *cmd,
                "netproxy",
                "--listen",
                "127.0.0.1:0",
                "--upstream",
                f"127.0.0.1:{self.port}",
                "--delay",
                repr(n.delay_s),
                "--jitter",
                repr(n.jitter_s),
                "--loss",
                repr(n.loss),
                "--seed",
                str(n.seed),
                "--id",
                str(rid),
                "--control",
                str(self.run_dir / f"net{rid}.sock"),
                "--stats-json",
                str(self.run_dir / f"net{rid}.json"),
                "--udp-upstream",
                f"127.0.0.1:{self.port}",
            ]
            for o in n.outages:
                if o.robot_id == rid:
                    argv += ["--outage", f"{o.at_s!r}:{o.duration_s!r}"]
            self.proxies[rid] = Child(
                f"netproxy-{rid}",
                argv,
                self.run_dir / f"net{rid}.log",
                stdout_pipe=True,
                stand_in=True,
                realtime=self.realtime,
            )
        for rid, child in self.proxies.items():
            line = _readline(child, 20.0).strip()
            udp = _readline(child, 5.0).strip()
            if not line.startswith("tcp/") or not udp.startswith("udp/"):
                raise FleetError(
                    f"network proxy {rid} printed no address (exit {child.popen.poll()}): "
                    f"see {child.log_path}"
                )
            path = self.run_dir / f"zenoh-client{rid}.json5"
            path.write_text(json.dumps(zenoh_client_config(self.cfg, line, best_effort=udp), indent=1))
            self._zenoh_paths[rid] = path

    def _proxies_start_at(self, at_unix_s: float) -> None:
        """The proxies' outages count from the fleet's start."""
        for rid in self.proxies:
            try:
                reply = send_control(str(self.run_dir / f"net{rid}.sock"), {"start_at": at_unix_s})
                ok = bool(reply.get("ok"))
            except (OSError, ValueError) as e:
                ok, reply = False, {"error": str(e)}
            if not ok:
                raise FleetError(f"network proxy {rid} refused the start time: {reply.get('error')}")

    def _clock_file(self, rid: int) -> Path | None:
        """The libfaketime offset file of a daemon whose wall clock steps (``clock_step``), created at +0."""
        if not any(r == rid for r, _, _ in self.opts.clock_step):
            return None
        path = self._clock_files.get(rid)
        if path is None:
            path = self.run_dir / f"clock{rid}.faketime"
            path.write_text("+0\n")
            self._clock_files[rid] = path
        return path

    def _recording(self, kind: str, rid: int, suffix: str = "") -> Path:
        """A daemon's recording (``robot<id>.mcap``) or a mock's true-state trace (``truth<id>.jsonl``; the
        report adds it as ``truth<id>.mcap`` in ``--record DIR``), in ``--record DIR`` if given."""
        base = self.opts.record_dir if self.opts.record_dir is not None else self.run_dir
        base.mkdir(parents=True, exist_ok=True)
        return base / f"{kind}{rid}{suffix}.{'mcap' if kind == 'robot' else 'jsonl'}"

    def start_mocks(self) -> None:
        cmd = console_script("hil-mock") or [sys.executable, "-m", "hil_mock.cli"]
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
                emulator=self._emulated(rid),
            )
        for rid, child in self.mocks.items():
            line = _readline(child, 20.0)
            if not line:
                raise FleetError(
                    f"mock {rid} printed no device (exit {child.popen.poll()}): see {child.log_path}"
                )
            self.devices[rid] = line

    def start_daemons(self) -> None:
        for r in self.cfg.robots:
            self.daemons[r.id] = self._spawn_daemon(r)
            self.first_daemons[r.id] = self.daemons[r.id]

    def _spawn_daemon(self, r: RobotConfig) -> Child:
        """Robot ``r``'s daemon, as systemd starts onboard@.service; a restart is a new life with its own log,
        notify socket and recording (``daemon2.1.log``, ``robot2.1.mcap``)."""
        life = self.lives.get(r.id, 0)
        suffix = f".{life}" if life else ""
        cmd = console_script("onboard") or [sys.executable, "-m", "onboard.cli"]
        base_env = {
            k: v
            for k, v in os.environ.items()
            if k in ("PATH", "LANG", "LC_ALL", "HOME", "TZ", "PYTHONPATH", "VIRTUAL_ENV", "ZENOH_RUNTIME")
        }
        sock = self.run_dir / f"notify{r.id}{suffix}.sock"
        receiver = NotifyReceiver(sock)
        self.notify.setdefault(r.id, receiver)  # the first life's: the run's sd_notify figures
        if self._notify_now.get(r.id) not in (None, self.notify[r.id]):
            self._notify_now[r.id].close()
        self._notify_now[r.id] = receiver
        env = {
            **base_env,
            "NOTIFY_SOCKET": str(sock),
            "WATCHDOG_USEC": str(WATCHDOG_USEC),
            "INVOCATION_ID": f"hil-{os.getpid()}-{r.id}{suffix}",
            "PYTHONFAULTHANDLER": "1",  # as systemd/onboard@.service: a crash dumps every thread's stack
        }
        clock = self._clock_file(r.id)
        if clock is not None:  # the wall clock of this daemon alone steps; its monotonic clock does not
            env.update(faketime_env(clock))
        argv = [
            *cmd,
            "--role",
            r.role,
            "--id",
            str(r.id),
            "--config",
            str(self.fleet_path),
            "--zenoh-config",
            str(self._zenoh_paths.get(r.id, self.zenoh_path)),
            "--serial",
            self.devices[r.id],
            "--log-format",
            "json",
            "--record",
            str(self._recording("robot", r.id, suffix)),
        ]
        return Child(
            f"daemon-{r.id}{suffix}",
            argv,
            self.run_dir / f"daemon{r.id}{suffix}.log",
            env=env,
            cwd="/",
            realtime=self.realtime,
        )

    def children(self) -> list[Child]:
        """Every process of the run, the dead lives replaced by a restart included."""
        out = [*self.daemons.values(), *self.mocks.values(), *self.proxies.values()]
        out += [self.router] if self.router is not None else []
        return out + self.retired + self.probes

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
        self._proxies_start_at(self.start_at)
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
        pending = actions(self.opts)
        self.starts = [self.start_at]
        self._run_mono = (time.monotonic(), time.monotonic())
        self._host_busy0 = host_busy_s()
        self._self_cpu0 = time.process_time()
        for c in self.children():
            c.mark()
        last_say = 0.0
        while True:
            now = time.time()
            t = now - self.start_at
            if now >= t_stop + 0.3 or self._stop_requested():
                if self._stop_requested():
                    self.stopped_by = self.stopped_by or "signal"
                self._run_end_unix = min(now, t_stop)  # where a robot's stop would have been early
                break
            for action in due(pending, t):
                self._act(action, t)
            self._supervise(t)
            if time.monotonic() - last_say >= 1.0:
                last_say = time.monotonic()
                self._say(self._progress_line(t))
            time.sleep(0.1)
        self._run_mono = (self._run_mono[0], time.monotonic())
        for c in self.children():
            if c.alive():
                c.sample()
        ours = sum(c.stats.cpu_s + c.stats.descendants_cpu_s for c in self.children())
        ours += time.process_time() - self._self_cpu0
        self._host = host_load(self._host_busy0, ours, self._run_mono[1] - self._run_mono[0])
        self._states()
        self._overruns_at_end = self._overrun_counters()

    def _event(self, event: str, robot: int | str | None, t: float, **more: Any) -> None:
        self.events.append(
            {"event": event, "robot": robot, "t_s": round(t, 3), "unix_s": time.time(), **more}
        )
        shown = {k: v for k, v in more.items() if k != "unix_s"}
        self._say(f"t={t:6.1f} s  {event} {'' if robot is None else robot} {shown or ''}".rstrip())

    def _act(self, a: Action, t: float) -> None:
        """One timed fault action (hil_mock/fleet/schedule.py)."""
        rid = a.robot
        if a.kind == "kill" and rid == ROUTER and self.router is not None:
            self.router.sample()
            self.induced.add(self.router.name)
            self.router.kill()
            self._event("kill", "router", t)
        elif a.kind == "kill" and rid in self.daemons:
            d = self.daemons[rid]
            d.sample()
            self.induced.add(d.name)
            d.kill()
            self._event("kill", rid, t)
        elif a.kind == "freeze" and rid in self.daemons and self.daemons[rid].alive():
            os.kill(self.daemons[rid].pid, signal.SIGSTOP)
            self.frozen.add(rid)
            self._event("freeze", rid, t)
        elif a.kind == "thaw" and rid in self.frozen:
            self.frozen.discard(rid)
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.daemons[rid].pid, signal.SIGCONT)
            self._event("thaw", rid, t)
        elif a.kind == "fault" and rid is not None:
            sent = time.time()
            try:
                reply = send_control(str(self.run_dir / f"mock{rid}.sock"), a.command)
                ok = bool(reply.get("ok"))
            except (OSError, ValueError) as e:
                ok, reply = False, {"error": str(e)}
            failed = {} if ok else {"error": reply.get("error")}
            self._event("fault", rid, t, command=a.command, unix_s=sent, **failed)
        elif a.kind == "router_restart" and self.router is not None:
            old = self.router
            self.induced.add(old.name)
            old.sample()
            old.terminate()  # as systemctl restart: SIGTERM, SIGKILL after TimeoutStopSec
            old.wait(STOP_TIMEOUT_S)
            self._dead.add(old.name)
            self.retired.append(old)
            self._event("router stopped", "router", t, exit_code=old.stats.exit_code)
            self.router_lives += 1
            try:
                self.start_router()
            except FleetError as e:  # reported; the daemons stay cut off and stop on their own
                self._event("router restart failed", "router", t, error=str(e))
                return
            self.router.mark()
            self._event("router restarted", "router", time.time() - (self.start_at or 0.0))
        elif a.kind == "clock_step" and rid is not None and rid in self._clock_files:
            step = float(a.command["step_s"])
            self._clock_offsets[rid] = self._clock_offsets.get(rid, 0.0) + step
            self._clock_files[rid].write_text(f"{self._clock_offsets[rid]:+.6f}\n")
            self._event("clock step", rid, t, step_s=step)
        elif a.kind == "start" and self.bus is not None:
            delay = self._start_delay()
            at = time.time() + delay
            self.starts.append(at)
            self.bus.command("start", {"at_unix_s": at})
            self._event("start", None, t, at_unix_s=at, in_s=delay)

    def _supervise(self, t: float) -> None:
        """What systemd does for the units (and reports for the stand-ins): deaths are events, not the end of
        the run; with ``restart``, WatchdogSec and Restart=on-failure as in systemd/onboard@.service."""
        now_mono = time.monotonic()
        for n in {*self.notify.values(), *self._notify_now.values()}:
            n.poll()
        for rid, d in list(self.daemons.items()):
            if d.name in self._dead:
                continue
            if not d.alive():
                self._dead.add(d.name)
                code = d.popen.returncode
                self._event("exit", rid, t, exit_code=code, how=describe_exit(code))
                if self.opts.restart and code != 0:
                    self._respawn_at[rid] = now_mono + RESTART_SEC_S
                continue
            nr = self._notify_now.get(rid)
            if not (self.opts.restart and nr is not None and nr.ready_mono is not None):
                continue
            silent = now_mono - max([nr.ready_mono, *nr.watchdog_pings[-1:]])
            if silent > WATCHDOG_USEC / 1e6:  # systemd: WatchdogSignal=SIGABRT (it knows nothing of a freeze)
                self.induced.add(d.name)
                os.kill(d.pid, signal.SIGABRT)
                if rid in self.frozen:  # a stopped process takes its SIGABRT once it runs again
                    self.frozen.discard(rid)
                    os.kill(d.pid, signal.SIGCONT)
                self._event("watchdog timeout", rid, t, silent_s=round(silent, 3))
                nr.ready_mono = None  # one SIGABRT per life
        for rid, at in list(self._respawn_at.items()):
            if now_mono >= at:
                del self._respawn_at[rid]
                old = self.daemons[rid]
                old.wait(0.0)
                self.retired.append(old)
                self.lives[rid] = self.lives.get(rid, 0) + 1
                self.daemons[rid] = self._spawn_daemon(self.cfg.robot(rid))
                self.daemons[rid].mark()
                self._event("restart", rid, t, life=self.lives[rid], log=str(self.daemons[rid].log_path))
        others = [*self.mocks.values(), *([self.router] if self.router is not None else [])]
        for c in others:
            if c.name not in self._dead and not c.alive():
                self._dead.add(c.name)
                code = c.popen.returncode
                self._event("exit", c.name, t, exit_code=code, how=describe_exit(code))

    def _start_delay(self) -> float:
        if self.opts.start_delay_s is not None:
            return self.opts.start_delay_s
        return self.cfg.failsafe.start_delay_s

    def _emulated(self, rid: int) -> bool:
        """Robot ``rid``'s board is the firmware under QEMU (``hil-mock stm32 --firmware``)."""
        return "--firmware" in self.opts.mock_args.get(rid, [])

    def _stand_in_scheduling(self) -> str:
        if not self.realtime:
            return f"nice {STAND_IN_NICE:+d}"
        fifo = f"fifo-{EMULATOR_RT_PRIORITY}"
        router = fifo if self.opts.router_scheduling == "fifo" else f"nice {STAND_IN_RT_NICE:+d}"
        if any(self._emulated(rid) for rid in self.ids):
            return f"{fifo} (emulated boards), {router} (router)"
        return f"nice {STAND_IN_RT_NICE:+d} (mock boards), {router} (router)"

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
        for rid in list(self.frozen):  # a stopped process cannot act on its SIGTERM
            self.frozen.discard(rid)
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.daemons[rid].pid, signal.SIGCONT)
        stop_all(self.daemons.values())
        stop_all(self.mocks.values())
        if self.live is not None:
            self.live.close()
        if self.bus is not None:
            self.bus.close()
            self.bus = None
        if self.router is not None:
            stop_all([self.router])
        stop_all(self.proxies.values())
        stop_all(self.probes)
        for n in {*self.notify.values(), *self._notify_now.values()}:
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
                recordings[rid] = read_trace(self._recording("robot", rid))
        trace = truth_trace(self.cfg, truths, self.start_at, t_end, recordings=recordings)
        if self.opts.record_dir is not None:  # the plants' true states next to the daemons' recordings
            for rid in self.ids:
                path = self.opts.record_dir / f"truth{rid}.mcap"
                write_truth_mcap(path, self.cfg, rid, truths[rid], self.start_at)
        self._probe_journals = [read_probe_journal(read_journal(p.log_path)) for p in self.probes]
        self._stalls = [s for j in self._probe_journals for s in j.stalls]
        rep = build_report(self.cfg, trace)
        rep["wall_s"] = t_end
        rep["sim_s"] = t_end
        rep["source"] = "hil-mock fleet"
        rep["start_at_unix_s"] = self.start_at
        rep["stopped_by"] = self.stopped_by or "end of run"
        rep["events"] = self.events
        rep["robots"] = {str(rid): self._robot_metrics(rid, truths[rid]) for rid in self.ids}
        rep["stopped_early"] = stopped_early(rep["robots"], self.start_at, self._run_end_unix - self.start_at)
        rep["processes"] = {c.name: c.stats.as_dict() for c in self.children()}
        total = sum(c.stats.cpu_percent for c in self.children() if c not in self.probes)
        rep["cpu_percent_total"] = round(total, 1)
        rep["cpu_cores"] = os.cpu_count()
        rep["host"] = {
            **self._host,
            "daemon_scheduling": f"fifo-{DAEMON_RT_PRIORITY}" if self.realtime else "other",
            "stand_in_scheduling": self._stand_in_scheduling(),
            "stall_probe": self._stall_probe_summary(t_end),
        }
        rep["mocks"] = {str(rid): self._mock_summary(rid) for rid in self.ids}
        rep["network"] = self._network_summary()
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
            # the longest ones, longest first: [when it ended (s after the start), how long (ms)]
            "longest": [
                [round(x.end_unix_s - lo, 3), round(x.gap_s * 1e3, 1)]
                for x in sorted(in_run, key=lambda x: x.gap_s, reverse=True)[:LONGEST_STALLS_KEPT]
            ],
            # during the run, the worst probe's (None: no probe's intervals cover the run)
            "held_off_percent": max((h for h in held if h is not None), default=None),
            # over each probe's whole life (bring-up included), the worst probe's
            "gap_p99_ms": max((float(x.get("gap_p99_ms") or 0.0) for x in sums), default=None),
            "gap_p999_ms": max((float(x.get("gap_p999_ms") or 0.0) for x in sums), default=None),
        }

    def _network_summary(self) -> dict[str, Any]:
        """The impairment asked for and each proxy's counters (written at its exit)."""
        n = self.cfg.network
        out: dict[str, Any] = {
            "impaired": bool(self.proxies),
            "delay_s": n.delay_s,
            "jitter_s": n.jitter_s,
            "loss": n.loss,
            "outages": [{"robot": o.robot_id, "at_s": o.at_s, "duration_s": o.duration_s} for o in n.outages],
            "proxies": {},
        }
        for rid in self.proxies:
            with contextlib.suppress(OSError, ValueError):
                out["proxies"][str(rid)] = json.loads((self.run_dir / f"net{rid}.json").read_text())
        return out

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
            # an emulated board's late loop passes, [wall clock s, ms] (hil_mock/qemu_stm32.py)
            "loop_gaps": data.get("board", {}).get("loop_gaps"),
            # the times the Python mock's loop was not run for more than 20 ms, [wall clock s, ms]
            "late_wakeups": data.get("board", {}).get("late_wakeups"),
            # the Python mock's gaps of more than 50 ms between torque commands, [wall clock s, ms, commands
            # that came at once, the longest time its loop was not run in it (ms)] (hil_mock/stm32.py)
            "command_gaps": data.get("board", {}).get("command_gaps"),
        }

    def _robot_metrics(self, rid: int, truth: list[list[Any]]) -> dict[str, Any]:
        d = self.first_daemons.get(rid, self.daemons[rid])  # the run's figures: the first life's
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
        journal = read_journal(d.log_path)
        stopped = [e for e in journal if e.get("event") == "stopped"]
        # the daemon's own counter covers its whole life (start-up and calibration included)
        out["overruns_lifetime"] = stopped[-1].get("overruns") if stopped else None
        if stopped and isinstance(stopped[-1].get("overruns"), int):  # the final count, from the journal
            out["overruns"] = stopped[-1]["overruns"]
        for k in (  # only the daemon knows
            "neighbour_arrival_age_p50_ms",
            "neighbour_arrival_age_p99_ms",
            "state_put_delay_p50_ms",
            "state_put_delay_p99_ms",
            "gate_waits",
            "gate_timeouts",
            "prepares",
            "prepares_late",
            "prepares_skipped",
        ):
            out[k] = stopped[-1].get(k) if stopped else None
        out["loop_ticks"] = stopped[-1].get("ticks") if stopped else None  # from RUNNING on, as the above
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
        # every life's transitions after the start, for the faults' timelines (hil_mock/faults.py)
        lives = [c for c in [*self.retired, self.daemons[rid]] if c.name.split(".")[0] == f"daemon-{rid}"]
        out["restarts"] = len(lives) - 1
        out["transitions"] = [
            {"life": n, "at_unix_s": e.get("at_unix_s"), "src": e.get("src"), "dst": e.get("dst"),
             "cause": e.get("cause")}
            for n, c in enumerate(sorted(lives, key=lambda c: c.name))
            for e in (trans if c is d else read_journal(c.log_path))
            if e.get("event") == "transition" and (e.get("at_unix_s") or 0.0) >= (self.start_at or 0.0) - 5.0
        ]  # fmt: skip
        out["state_at_end"] = (self._last_status.get(rid) or {}).get("state")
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
    """The next stdout line of a child (a mock prints its device path, a proxy its addresses), or "" after
    the timeout."""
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
        run.start_proxies()
        run.start_mocks()
        run.bus = FleetBus(run.cfg, run.endpoint)
        if opts.foxglove_port is not None:
            from onboard.ground.foxglove import LiveView

            try:
                run.live = LiveView(run.bus.session, run.cfg, port=opts.foxglove_port)
            except Exception as e:  # foxglove's error: the port is taken (one line, not a traceback)
                raise FleetError(f"--foxglove {opts.foxglove_port}: {e}") from None
            run._say(f"foxglove: ws://127.0.0.1:{run.live.port}")
        run.start_daemons()
        run.wait_ready()
        run.send_start()
        run.run()
    except BaseException:
        run.shutdown()
        raise
    run.shutdown()
    report, trace = run.report()
    unclean = [c for c in run.children() if c.name not in run.induced and c.stats.exit_code != 0]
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
