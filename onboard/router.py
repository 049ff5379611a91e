"""``onboard-router``: the fleet's Zenoh router (eclipse-zenoh in router mode; no separate binary needed).

    onboard-router [--listen ENDPOINT ...] [--config FLEET.yaml] [--zenoh-config FILE]
                   [--log-format auto|json|console]

Endpoints: ``--listen`` (repeatable) wins; else the fleet file's ``zenoh.router_listen``; else the embedded
default fleet's (``tcp/127.0.0.1:7447``). Multicast scouting is off, ``scouting/delay`` is 0 (``open()``
does not wait 500 ms) and the lease is the fleet's ``zenoh.lease_ms``. ``--zenoh-config`` instead loads a full
Zenoh configuration file (TLS, access control, ...) used as it is except that router mode is forced;
``--listen`` still overrides its endpoints.

Runs until SIGTERM or SIGINT, then closes the session and exits 0. Configuration errors: one line, exit 2.
Failing to listen (e.g. the port is taken): one line, exit 1.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
from collections.abc import Sequence
from types import FrameType
from typing import Any, NoReturn

from onboard import __version__
from onboard.cli import OneLineParser, config_error
from onboard.entry import run as run_entry


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(
        prog="onboard-router",
        description="The fleet's Zenoh router (eclipse-zenoh in router mode).",
    )
    p.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 or tls/0.0.0.0:7447 (repeatable); "
        "default: the fleet file's zenoh.router_listen",
    )
    p.add_argument(
        "--fleet",
        "--config",
        dest="config",
        metavar="NAME|FILE",
        help="fleet file or shipped scenario (default: the embedded paper-experiment); --config is the same",
    )
    p.add_argument("--zenoh-config", metavar="FILE", help="a full Zenoh configuration file (JSON5)")
    p.add_argument(
        "--log-format",
        choices=("auto", "json", "console"),
        default="auto",
        help="auto (default): console on a terminal, JSON lines otherwise (journald)",
    )
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from onboard import logging as olog
    from onboard.cli import load_fleet_or_exit

    olog.configure(args.log_format)
    log = olog.get_logger(component="router")
    fleet = load_fleet_or_exit(args.config, prog="onboard-router")

    import zenoh

    from onboard.bus.config import describe_zenoh_error, router_config

    if args.zenoh_config is not None and not os.path.isfile(args.zenoh_config):
        return config_error("onboard-router", f"--zenoh-config {args.zenoh_config}: no such file")
    try:
        cfg = router_config(fleet.zenoh, listen=args.listen, file=args.zenoh_config)
    except Exception as e:  # zenoh rejects a key or a file
        return config_error("onboard-router", f"zenoh configuration: {describe_zenoh_error(e)}")
    stop = threading.Event()

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        session: Any = zenoh.open(cfg)
    except Exception as e:
        print(f"onboard-router: error: cannot start the router: {describe_zenoh_error(e)}", file=sys.stderr)
        return 1
    try:
        endpoints = args.listen or (None if args.zenoh_config else list(fleet.zenoh.router_listen))
        log.info("router up", zid=str(session.zid()), listen=endpoints, fleet=fleet.name)
        while not stop.wait(0.5):
            pass
        log.info("router stopping", cause="signal")
    finally:
        session.close()
    return 0


def entry() -> NoReturn:
    """The console script: ``main()``, then exit without interpreter finalization (onboard/entry.py)."""
    run_entry(main)


if __name__ == "__main__":
    entry()
