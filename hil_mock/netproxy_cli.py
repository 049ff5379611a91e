"""``hil-mock netproxy``: one robot's impaired link to the router, a TCP proxy (hil_mock/netproxy.py).

    hil-mock netproxy --listen 127.0.0.1:17447 --upstream 127.0.0.1:7447 [--delay S] [--jitter S]
                      [--loss P] [--outage AT:DUR ...] [--rto S] [--cut-after S] [--seed N] [--id N]
                      [--start-at UNIX_S] [--control SOCKET] [--stats-json FILE] [--duration S]

The robot's Zenoh session connects to ``--listen`` instead of the router. The first line on stdout is the
address listened on (``tcp/HOST:PORT``, the port chosen when ``--listen`` gives 0). Outages are ``AT:DUR``
seconds after the start: ``--start-at`` (unix seconds), or later a ``{"start_at": UNIX_S}`` on the
``--control`` socket (``hil-mock stm32-ctl SOCKET start_at=...`` speaks it; also ``outage_s=S``, an outage
from now, and ``status``). Runs until SIGTERM or SIGINT (or ``--duration``), then writes the counters to
``--stats-json`` and exits 0. Command-line errors: one line naming the flag, exit 2; an address that cannot
be listened on: one line, exit 1.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import signal
import socket
import sys
from dataclasses import asdict
from typing import TYPE_CHECKING, Any

from onboard.cli import DocHelpFormatter, config_error

if TYPE_CHECKING:
    from hil_mock.netproxy import Impairment

PROG = "hil-mock netproxy"


def _address(text: str, *, any_port: bool) -> tuple[str, int]:
    """``HOST:PORT``, ``[V6]:PORT`` or a Zenoh endpoint ``tcp/HOST:PORT``."""
    rest = text.removeprefix("tcp/")
    host, sep, port_text = rest.rpartition(":")
    host = host.removeprefix("[").removesuffix("]")
    low = 0 if any_port else 1
    try:
        port = int(port_text)
    except ValueError:
        port = -1
    if not sep or not host or not low <= port <= 65535:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT with a port in {low}..65535, got {text!r}")
    return host, port


def _seconds(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        x = math.nan
    if not (math.isfinite(x) and x >= 0.0):
        raise argparse.ArgumentTypeError(f"expected seconds >= 0, got {text!r}")
    return x


def _positive_seconds(text: str) -> float:
    x = _seconds(text)
    if x <= 0.0:
        raise argparse.ArgumentTypeError(f"expected seconds > 0, got {text!r}")
    return x


def _loss(text: str) -> float:
    try:
        p = float(text)
    except ValueError:
        p = math.nan
    if not 0.0 <= p < 1.0:
        raise argparse.ArgumentTypeError(f"expected a probability with 0 <= P < 1, got {text!r}")
    return p


def _outage(text: str) -> tuple[float, float]:
    at, sep, dur = text.partition(":")
    try:
        if not sep:
            raise ValueError
        at_s, duration_s = _seconds(at), _positive_seconds(dur)
    except (ValueError, argparse.ArgumentTypeError):
        raise argparse.ArgumentTypeError(
            f"expected AT:DUR (seconds after the start >= 0 : duration > 0), e.g. 10:1.5, got {text!r}"
        ) from None
    return at_s, duration_s


def _unix_s(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        x = math.nan
    if not math.isfinite(x):
        raise argparse.ArgumentTypeError(f"expected unix seconds, got {text!r}")
    return x


def _natural(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        n = -1
    if not 0 <= n <= 2**63 - 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}")
    return n


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--listen",
        type=lambda t: _address(t, any_port=True),
        required=True,
        metavar="HOST:PORT",
        help="address the robot connects to (port 0: any free one)",
    )
    p.add_argument(
        "--upstream",
        type=lambda t: _address(t, any_port=False),
        required=True,
        metavar="HOST:PORT",
        help="the router's address",
    )
    p.add_argument("--delay", type=_seconds, default=0.0, metavar="S", help="latency per direction (s)")
    p.add_argument("--jitter", type=_seconds, default=0.0, metavar="S", help="extra latency, uniform [0, S)")
    p.add_argument(
        "--loss",
        type=_loss,
        default=0.0,
        metavar="P",
        help="probability that a TCP segment is lost (retransmitted after the RTO)",
    )
    p.add_argument(
        "--outage",
        type=_outage,
        action="append",
        default=[],
        metavar="AT:DUR",
        help="no traffic from AT s after the start for DUR s (repeatable)",
    )
    p.add_argument(
        "--rto", type=_positive_seconds, default=0.2, metavar="S", help="retransmission timeout (default 0.2)"
    )
    p.add_argument(
        "--cut-after",
        type=_positive_seconds,
        metavar="S",
        help="reset the connections this long into a longer outage (default: hold them, as TCP does)",
    )
    p.add_argument("--seed", type=_natural, default=0, metavar="N", help="seed of the random streams")
    p.add_argument("--id", type=_natural, default=0, metavar="N", help="robot id (part of the streams' key)")
    p.add_argument("--start-at", type=_unix_s, metavar="UNIX_S", help="the start the outages refer to")
    p.add_argument("--control", metavar="SOCKET", help="UNIX socket for start_at, outage_s and status")
    p.add_argument("--stats-json", metavar="FILE", help="write the counters (JSON) here at exit")
    p.add_argument(
        "--udp-upstream",
        type=lambda t: _address(t.removeprefix("udp/"), any_port=False),
        metavar="HOST:PORT",
        help="also relay the robot's best-effort UDP link to this address (the router's udp/ endpoint), "
        "each datagram lost, dropped in an outage or delayed as the impairment says; the second stdout "
        "line is the udp/ address to connect to",
    )
    p.add_argument("--duration", type=_positive_seconds, metavar="S", help="exit after S wall seconds")


def run(args: argparse.Namespace) -> int:
    from hil_mock.netproxy import Impairment, ImpairmentError

    try:
        imp = Impairment(
            delay_s=args.delay,
            jitter_s=args.jitter,
            loss=args.loss,
            outages=tuple(args.outage),
            rto_s=args.rto,
            cut_after_s=args.cut_after,
            seed=args.seed,
            robot_id=args.id,
        )
    except ImpairmentError as e:  # (the flags' types check the same ranges)
        return config_error(PROG, str(e))
    if args.stats_json and not os.path.isdir(os.path.dirname(args.stats_json) or "."):
        return config_error(PROG, f"--stats-json {args.stats_json}: no such directory")
    return _serve(args, imp)


def _fail(message: str) -> int:
    print(f"{PROG}: error: {message}", file=sys.stderr)
    return 1


def _serve(args: argparse.Namespace, imp: Impairment) -> int:
    from hil_mock.control_socket import ControlSocket
    from hil_mock.netproxy import NetProxy

    host, port = args.listen
    up_host, up_port = args.upstream
    try:
        socket.getaddrinfo(up_host, up_port, type=socket.SOCK_STREAM)
    except OSError as e:
        return _fail(f"--upstream {up_host}:{up_port}: {e.strerror or e}")
    proxy = NetProxy(port, up_host, up_port, imp.schedule, listen_host=host)
    try:
        proxy.start()
    except OSError as e:
        proxy.close()
        return _fail(f"--listen {host}:{port}: {e.strerror or e}")
    if args.start_at is not None:
        proxy.set_start(args.start_at)
    control = None
    if args.control:
        try:
            control = ControlSocket(args.control)
        except OSError as e:
            proxy.close()
            return _fail(f"--control {args.control}: {e.strerror or e}")
        assert control.sock is not None
        proxy.add_reader(control.sock, functools.partial(control.serve, proxy.control))
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda _signum, _frame: proxy.stop())
    if args.duration is not None:
        proxy.call_at(proxy.clock() + args.duration, proxy.stop)
    shown = f"[{host}]" if ":" in host else host
    udp_line = ""
    if args.udp_upstream is not None:
        from hil_mock.netproxy import DatagramLink

        try:
            link = DatagramLink(proxy, imp, args.udp_upstream, listen_host=host)
        except OSError as e:
            proxy.close()
            return _fail(f"--udp-upstream {args.udp_upstream[0]}:{args.udp_upstream[1]}: {e.strerror or e}")
        udp_line = f"\nudp/{shown}:{link.port}"
    print(f"tcp/{shown}:{proxy.port}{udp_line}", flush=True)
    try:
        proxy.run()
    finally:
        stats = proxy.stats()
        proxy.close()
        if control is not None:
            control.close()
    if args.stats_json:
        stats["impairment"] = asdict(imp)
        tmp = f"{args.stats_json}.tmp"
        try:
            with open(tmp, "w", encoding="utf-8") as f:
                json.dump(stats, f, indent=1)
                f.write("\n")
            os.replace(tmp, args.stats_json)
        except OSError as e:
            return _fail(f"--stats-json {args.stats_json}: {e.strerror or e}")
    return 0


def register(subparsers: Any) -> None:
    """Add ``netproxy`` to the ``hil-mock`` command (hil_mock/cli.py)."""
    p = subparsers.add_parser(
        "netproxy",
        help="run one robot's impaired TCP link to the router (delay, jitter, loss, outages)",
        description=__doc__,
        formatter_class=DocHelpFormatter,
    )
    add_arguments(p)
    p.set_defaults(func=run)
