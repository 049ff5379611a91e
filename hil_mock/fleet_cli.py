"""``hil-mock fleet``: the whole fleet as real processes (router, one mock STM32 and one daemon per robot), in
real time, and the JSON report of ``hil-mock sim`` from the plants' true states plus per-robot runtime
figures.

    hil-mock fleet --scenario paper-experiment --json out/fleet.json --plot out/

SIGTERM or SIGINT ends the run early and cleanly (every daemon gets SIGTERM as from systemd, then the mocks
and the router); the report then covers the run so far. Exit codes: 0 the run completed and every process
exited cleanly; 1 a process did not exit cleanly, or with ``--check`` the funnel or the leader's place was
lost, a loop overran or a robot stopped before the end; 2 a usage or fleet-file error; 3 the fleet could not
be brought up; 128+N after signal N.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import signal
import sys
import threading
from collections.abc import Callable
from importlib.util import find_spec
from pathlib import Path
from typing import Any

from hil_mock.options import DURATION_S, READY_TIMEOUT_S
from onboard.cli import DocHelpFormatter
from onboard.core.config import FleetConfig, FleetConfigError, Outage, fleet_to_data, parse_fleet
from onboard.fleetfile import load_scenario


def _kill_spec(text: str) -> tuple[int, float]:
    from hil_mock.fleet import ROUTER

    rid, sep, at = text.partition("@")
    try:
        if not sep:
            raise ValueError
        return (ROUTER if rid == "router" else int(rid)), float(at)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected ID@SECONDS or router@SECONDS (e.g. 1@20), got {text!r}"
        ) from None


def _fault_spec(text: str) -> tuple[int, float, dict[str, Any]]:
    head, sep, body = text.partition(":")
    try:
        rid, at = _kill_spec(head)
        cmd = json.loads(body) if sep else None
    except (argparse.ArgumentTypeError, ValueError):
        cmd = None
    if not isinstance(cmd, dict):
        raise argparse.ArgumentTypeError(
            f"expected ID@SECONDS:JSON (e.g. '1@20:{{\"unplug\": 1}}'), got {text!r}"
        )
    return rid, at, cmd


def _robot_time_value(text: str, ok: Callable[[float], bool], expected: str) -> tuple[int, float, float]:
    """``ID@SECONDS:VALUE`` with a robot id, SECONDS >= 0 and a finite VALUE that ``ok`` accepts."""
    head, sep, value = text.partition(":")
    try:
        rid, at = _kill_spec(head)
        v = float(value)
        if not sep or rid < 0 or not at >= 0.0 or not math.isfinite(v) or not ok(v):
            raise ValueError
    except (argparse.ArgumentTypeError, ValueError):
        raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}") from None
    return rid, at, v


def _freeze_spec(text: str) -> tuple[int, float, float]:
    return _robot_time_value(
        text, lambda d: d > 0.0, "ID@SECONDS:DURATION with SECONDS >= 0 and DURATION > 0 (e.g. 2@15:3)"
    )


def _step_spec(text: str) -> tuple[int, float, float]:
    return _robot_time_value(
        text, lambda d: d != 0.0, "ID@SECONDS:STEP with a non-zero STEP in seconds (e.g. 2@10:+5)"
    )


def _probability(text: str) -> float:
    try:
        p = float(text)
        if not 0.0 <= p < 1.0:
            raise ValueError
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a probability in [0, 1), got {text!r}") from None
    return p


def _seconds(text: str) -> float:
    try:
        t = float(text)
        if not t >= 0.0 or t == float("inf"):
            raise ValueError
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds after the start (>= 0), got {text!r}") from None
    return t


def register(sub: Any) -> None:
    p = sub.add_parser(
        "fleet",
        help="run the fleet as real processes against mock STM32s, in real time",
        description=__doc__,
        formatter_class=DocHelpFormatter,
    )
    p.add_argument(
        "--fleet",
        "--scenario",
        dest="scenario",
        required=True,
        metavar="NAME|FILE",
        help="a shipped scenario or a fleet file (--scenario is the same)",
    )
    p.add_argument(
        "--duration", type=DURATION_S, metavar="S", help="seconds after the start (default: the file's)"
    )
    p.add_argument("--json", type=Path, metavar="OUT", help="write the JSON report here")
    p.add_argument("--plot", type=Path, metavar="DIR", help="write PNG plots into DIR (needs matplotlib)")
    p.add_argument(
        "--record",
        type=Path,
        metavar="DIR",
        help="keep every daemon's per-tick recording and every plant's true state in DIR (MCAP: "
        "hil-mock plot DIR, hil-mock export DIR --csv OUT)",
    )
    p.add_argument("--trace", type=Path, metavar="OUT", help="write the true-state fleet trace (JSON lines)")
    p.add_argument(
        "--run-dir",
        type=Path,
        metavar="DIR",
        help="put the run's files (fleet copy, logs, sockets) in DIR and keep them",
    )
    p.add_argument(
        "--kill",
        type=_kill_spec,
        action="append",
        default=[],
        metavar="ID@S",
        help="SIGKILL robot ID's daemon (or, with 'router', the Zenoh router) S seconds after the start "
        "(repeatable)",
    )
    p.add_argument(
        "--fault",
        type=_fault_spec,
        action="append",
        default=[],
        metavar="ID@S:JSON",
        help="send a fault-switch command to robot ID's mock S seconds after the start, e.g. "
        "'1@20:{\"unplug\": 1}' (repeatable; docs/hil.md lists the switches)",
    )
    p.add_argument(
        "--delay",
        type=_seconds,
        metavar="S",
        help="network latency between each daemon and the router, per direction (default: the file's "
        "network.delay_s); any impairment puts a proxy on each robot's link (docs/hil.md)",
    )
    p.add_argument(
        "--jitter", type=_seconds, metavar="S", help="extra latency, uniform in [0, S) (network.jitter_s)"
    )
    p.add_argument(
        "--loss",
        type=_probability,
        metavar="P",
        help="probability that a TCP segment is lost and retransmitted after the RTO (network.loss)",
    )
    p.add_argument(
        "--outage",
        type=_freeze_spec,
        action="append",
        default=[],
        metavar="ID@S:DUR",
        help="cut robot ID off the network S seconds after the start for DUR seconds (repeatable; added to "
        "network.outages)",
    )
    p.add_argument(
        "--clock-step",
        type=_step_spec,
        action="append",
        default=[],
        metavar="ID@S:STEP",
        help="step robot ID's wall clock by STEP seconds S seconds after the start (libfaketime; repeatable)",
    )
    p.add_argument(
        "--freeze",
        type=_freeze_spec,
        action="append",
        default=[],
        metavar="ID@S:DUR",
        help="SIGSTOP robot ID's daemon S seconds after the start, SIGCONT it DUR seconds later (repeatable)",
    )
    p.add_argument(
        "--router-restart",
        type=_seconds,
        action="append",
        default=[],
        metavar="S",
        help="restart the Zenoh router S seconds after the start, as systemctl restart does (repeatable)",
    )
    p.add_argument(
        "--start-again",
        type=_seconds,
        action="append",
        default=[],
        metavar="S",
        help="send the start command again S seconds after the start: robots in a clearable STOPPED run "
        "again (repeatable)",
    )
    p.add_argument(
        "--restart",
        action="store_true",
        help="supervise the daemons as systemd/onboard@.service does: SIGABRT after WatchdogSec=2s without "
        "a ping, and Restart=on-failure after RestartSec=2s",
    )
    p.add_argument(
        "--ready-timeout",
        type=READY_TIMEOUT_S,
        default=60.0,
        metavar="S",
        help="give up if the daemons are not READY after S seconds (default 60)",
    )
    p.add_argument(
        "--check",
        action="store_true",
        help="exit 1 unless the funnel held, the leader stayed in front, no loop overran and no robot "
        "stopped before the end",
    )
    p.add_argument(
        "--realtime",
        choices=("auto", "on", "off"),
        default="auto",
        help="run the daemons SCHED_FIFO 50 as systemd/onboard-realtime.conf does on the robots "
        "(auto: when the host permits it; default auto)",
    )
    p.add_argument(
        "--router-scheduling",
        choices=("nice", "fifo"),
        default="fifo",
        help="with the daemons in real time, the router at SCHED_FIFO 48, below the daemons (default: it "
        "stands in for the edge server, another machine), or at nice -10 as the mock boards",
    )
    p.add_argument(
        "--mcu",
        choices=("python", "qemu"),
        default="python",
        help="the motor boards: the Python mock (default) or the firmware under QEMU (builds it when missing "
        "or stale; needs gcc-arm-none-eabi, libnewlib-arm-none-eabi, qemu-system-arm)",
    )
    p.add_argument(
        "--foxglove", type=int, nargs="?", const=8765, metavar="PORT",
        help="serve the live view on ws://127.0.0.1:PORT (default 8765) during the run (docs/live-view.md)",
    )  # fmt: skip
    p.add_argument("--quiet", action="store_true", help="no progress line and no table")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hil_mock.fleet import ROUTER, FleetError, FleetOptions, run_fleet
    from hil_mock.report import format_table

    if args.plot is not None:
        from hil_mock.plot import matplotlib_missing

        if matplotlib_missing("hil-mock fleet"):
            return 2
    try:
        cfg = load_scenario(args.scenario)
        for rid, *_ in (*args.kill, *args.fault, *args.freeze, *args.outage, *args.clock_step):
            if rid != ROUTER:
                cfg.robot(rid)
        cfg = _with_network(cfg, args)
    except FleetConfigError as e:
        print(f"hil-mock fleet: {e}", file=sys.stderr)
        return 2
    if args.duration is not None and not args.duration > 0:
        print("hil-mock fleet: --duration must be > 0", file=sys.stderr)
        return 2
    if args.foxglove is not None and (not 0 <= args.foxglove <= 65535 or find_spec("foxglove") is None):
        print(
            "hil-mock fleet: --foxglove PORT (0-65535) needs the ground extra (foxglove-sdk)", file=sys.stderr
        )
        return 2

    mock_args: dict[int, list[str]] = {}
    if args.mcu == "qemu":
        from hil_mock.qemu_cli import fleet_mock_args

        try:
            mock_args = fleet_mock_args([r.id for r in cfg.robots])
        except RuntimeError as e:
            print(f"hil-mock fleet: {e}", file=sys.stderr)
            return 2

    stop = threading.Event()
    caught: list[int] = []

    def on_signal(signum: int, _frame: object) -> None:
        caught.append(signum)
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    tty = sys.stderr.isatty()

    def progress(line: str) -> None:
        if tty:
            sys.stderr.write("\r\x1b[K" + line)
        else:
            sys.stderr.write(line + "\n")
        sys.stderr.flush()

    opts = FleetOptions(
        duration_s=args.duration,
        run_dir=args.run_dir,
        record_dir=args.record,
        keep=args.run_dir is not None,
        ready_timeout_s=args.ready_timeout,
        kill=tuple(args.kill),
        faults=tuple(args.fault),
        freeze=tuple(args.freeze),
        router_restart=tuple(args.router_restart),
        start_again=tuple(args.start_again),
        restart=args.restart,
        clock_step=tuple(args.clock_step),
        progress=None if args.quiet else progress,
        stop_event=stop,
        realtime=args.realtime,
        router_scheduling=args.router_scheduling,
        mock_args=mock_args,
        foxglove_port=args.foxglove,
    )
    try:
        result = run_fleet(cfg, opts)
    except FleetError as e:
        if tty and not args.quiet:
            sys.stderr.write("\n")
        print(f"hil-mock fleet: {e}", file=sys.stderr)
        return 128 + caught[0] if caught else 3
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    if tty and not args.quiet:
        sys.stderr.write("\n")
    report = result.report
    if caught:
        report["stopped_by"] = signal.Signals(caught[0]).name
    if not args.quiet:
        print(format_table(report))
        print(_robots_table(report))
    early = report.get("stopped_early")
    if early is not None:  # the claims above then cover a fleet at zero torque: say so, even with --quiet
        at = "" if early["at_s"] is None else f" left RUNNING at t = {early['at_s']:.2f} s"
        print(f"hil-mock fleet: stopped early: robot {early['robot']}{at}: {early['cause']}", file=sys.stderr)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    if args.trace is not None:
        args.trace.parent.mkdir(parents=True, exist_ok=True)
        result.trace.write_jsonl(args.trace)
    if args.plot is not None:
        from hil_mock.plot import plot_trace

        written = plot_trace(cfg, result.trace, args.plot)
        if not args.quiet:
            print(f"plots: {', '.join(str(p) for p in written)}")
    for failure in result.failures:
        print(f"hil-mock fleet: {failure}", file=sys.stderr)
    if caught:
        return 128 + caught[0]
    if result.exit_code:
        return result.exit_code
    if args.check and not (
        report["funnel_held"]
        and report["leader_in_front"]
        and not report["overruns_total"]
        and report.get("stopped_early") is None
    ):
        return 1
    return 0


def _with_network(cfg: FleetConfig, args: argparse.Namespace) -> FleetConfig:
    """The fleet file's ``network`` section with the command line's impairment (validated like the file)."""
    n = cfg.network
    changes: dict[str, Any] = {
        k: v
        for k, v in (("delay_s", args.delay), ("jitter_s", args.jitter), ("loss", args.loss))
        if v is not None
    }
    if args.outage:
        changes["outages"] = (*n.outages, *(Outage(rid, at, dur) for rid, at, dur in args.outage))
    if not changes:
        return cfg
    data = fleet_to_data(dataclasses.replace(cfg, network=dataclasses.replace(n, **changes)))
    return parse_fleet(data)


def _robots_table(report: dict[str, Any]) -> str:
    cols = [
        ("loop_hz", "loop Hz", ".1f"),
        ("lateness_p50_us", "late p50 µs", ".0f"),
        ("lateness_p99_us", "p99 µs", ".0f"),
        ("lateness_max_us", "max µs", ".0f"),
        ("overruns", "overruns", "d"),
        ("overruns_host_stall", "in stalls", "d"),
        ("neighbour_arrival_age_p50_ms", "arrival ms", ".2f"),
        ("neighbour_age_p50_ms", "age p50 ms", ".2f"),
        ("neighbour_age_p99_ms", "p99 ms", ".2f"),
        ("crc_errors", "crc", "d"),
        ("resyncs", "resync", "d"),
        ("cpu_percent", "cpu %", ".1f"),
        ("qemu_cpu_percent", "qemu %", ".1f"),
        ("rss_mb", "rss MB", ".0f"),
    ]
    lines = ["robot " + " ".join(f"{h:>11}" for _, h, _ in cols)]
    for rid, r in report.get("robots", {}).items():
        cells = []
        for key, _, spec in cols:
            v = r.get(key)
            try:
                cells.append(f"{v:>11{spec}}" if v is not None else f"{'-':>11}")
            except (TypeError, ValueError):
                cells.append(f"{v!s:>11}")
        lines.append(f"{rid:>5} " + " ".join(cells))
    procs = report.get("processes", {})
    total = report.get("cpu_percent_total")
    lines.append(
        f"cpu (100% = one core of {report.get('cpu_cores')}): fleet total {total}%, "
        f"other processes {(report.get('host') or {}).get('other_cpu_percent')}%; "
        + ", ".join(f"{n} {p['cpu_percent']:.1f}%" for n, p in procs.items() if not n.startswith("daemon"))
    )
    probe = (report.get("host") or {}).get("stall_probe")
    if probe:
        lines.append(
            f"host stalls (stall probes, {probe.get('scheduling')}): {probe.get('stalls')} over 4 ms during "
            f"the run, longest {probe.get('max_gap_ms')} ms; probes held off {probe.get('held_off_percent')} "
            "% of the time; 'in stalls': overruns during one (the host's, not the daemon's)"
        )
    return "\n".join(lines)
