"""Zenoh states through the impaired link (hil_mock/netproxy.py), measured in one run (prints numbers; not a
test). The figures and the decision they support are in docs/hil.md, "The impaired network".

    .venv/bin/python bench/bench_netproxy.py [--seconds S] [--no-udp] [--only TEXT]

A router (the project's router configuration, plus a UDP listener and ``transport/unicast/max_links`` 2),
and per scenario: a ``hil-mock netproxy`` process in front of it; a "robot" process whose Zenoh client
session connects through the proxy, publishes 150-byte states at 100 Hz (express, real-time priority, drop
on congestion, as the daemon) and a heartbeat every 10th, and subscribes to two 100 Hz neighbour streams;
this process publishes those two streams and subscribes to the robot's states, both directly at the router.
Per scenario: the states' one-way age (robot -> proxy -> router -> here) p50/p99/max and the ratios to the
unimpaired run through the proxy measured in the same run, the longest gap between two received states,
states lost, and the proxy's CPU (utime + stime from /proc over the measured seconds) and counters.

Scenarios: direct (no proxy); a bare Python forwarder (epoll, recv, send: the CPU floor of any proxy in
Python); no impairment; delay 20 ms + jitter 20 ms; loss 1 % and 5 % (the TCP model: a lost segment is
retransmitted after 200 ms); outages of 0.5 s and 2 s (the fleet's lease is 1 s). Then,
unless ``--no-udp``, the best-effort alternative: the robot's session with two links to the router (Zenoh
1.x ``connect/endpoints`` ``[{"strategy": "allOf", "locators": ["tcp/...?rel=1", "udp/...?rel=0"]}]``),
TCP through the proxy, UDP through a datagram relay here that drops the same share of datagrams, and the
states published with ``reliability=BEST_EFFORT``: a check that the best-effort states take the UDP link
(the TCP link 100 ms slower, a reliable stream alongside), then loss 5 % on both links. Then (with the
``cryptography`` package: the fleet's mutual TLS from deploy/certs.py), one QUIC link with mixed reliability
(``quic/...?mixed_rel=1``: best-effort over QUIC datagrams, reliable over its streams) through the relay,
without loss and with 5 % of the datagrams lost both ways, a reliable stream alongside. Last, whether an
``allOf`` client opens at all when its UDP locator cannot connect.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import select
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import textwrap
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import zenoh

from hil_mock.fleet import free_port
from onboard.bus.config import client_config_data
from onboard.core.config import ZenohConfig
from onboard.core.stats import percentile

PAYLOAD_BYTES = 150
RATE_HZ = 100.0
KEY = "bench/netproxy"

ROUTER = textwrap.dedent(
    """
    import json, signal, sys, threading, zenoh
    from onboard.bus.config import router_config
    from onboard.core.config import ZenohConfig
    tls = json.loads(sys.argv[2])  # the fleet's mutual TLS (used by the QUIC listener only)
    cfg = router_config(ZenohConfig(**tls), listen=json.loads(sys.argv[1]))
    cfg.insert_json5("transport/unicast/max_links", "2")
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    s = zenoh.open(cfg)
    print("up", flush=True)
    stop.wait()
    s.close()
    """
)

ROBOT = textwrap.dedent(
    """
    import json, struct, sys, time, zenoh
    conf, seconds = json.loads(sys.argv[1]), float(sys.argv[2])
    reliability, also_reliable = sys.argv[3], sys.argv[4] == "yes"
    KEY, N = "bench/netproxy", 150
    s = zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
    R = zenoh.Reliability
    qos = dict(congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.REAL_TIME,
               express=True, reliability=R.BEST_EFFORT if reliability == "best_effort" else R.RELIABLE)
    state = s.declare_publisher(KEY + "/robot/state", **qos)
    beat = s.declare_publisher(KEY + "/robot/heartbeat", **qos)
    rel = s.declare_publisher(KEY + "/robot/reliable", **{**qos, "reliability": R.RELIABLE})
    got = [0]
    def count(_sample):
        got[0] += 1
    subs = [s.declare_subscriber(KEY + f"/nb{j}/state", count) for j in (1, 2)]
    print("up", flush=True)
    sys.stdin.readline()  # go
    links = sorted(str(link).split("dst: ")[1].split(",")[0] for link in s.info.links())
    n = int(seconds * 100)
    t_next = time.monotonic()
    for i in range(n):
        body = struct.pack("<qd", i, time.time()).ljust(N, b".")
        state.put(body)
        if also_reliable:
            rel.put(body)
        if i % 10 == 0:
            beat.put(body)
        t_next += 0.01
        time.sleep(max(0.0, t_next - time.monotonic()))
    time.sleep(0.5)
    print(json.dumps({"sent": n, "neighbour_samples": got[0], "links": links}), flush=True)
    s.close()
    """
)


BARE_FORWARDER = textwrap.dedent(
    """
    # The least a Python TCP forwarder can do (epoll, recv, send; no schedule): the CPU floor of a proxy.
    import selectors, socket, sys
    sel = selectors.DefaultSelector()
    ls = socket.create_server(("127.0.0.1", 0))
    print(f"tcp/127.0.0.1:{ls.getsockname()[1]}", flush=True)
    sel.register(ls, selectors.EVENT_READ, None)
    while True:
        for key, _ in sel.select():
            if key.data is None:
                c, _ = ls.accept()
                u = socket.create_connection(("127.0.0.1", int(sys.argv[1])))
                for a, b in ((c, u), (u, c)):
                    a.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                    sel.register(a, selectors.EVENT_READ, b)
            else:
                data = key.fileobj.recv(65536)
                if not data:
                    sys.exit(0)
                key.data.sendall(data)
    """
)


@dataclass
class Scenario:
    name: str
    proxy_args: list[str] | None  # None: the robot's TCP link connects directly
    udp_loss: float | None = None  # not None: a second, UDP link through the datagram relay
    reliability: str = "reliable"
    also_reliable: bool = False
    quic_loss: float | None = None  # not None: one QUIC link (mixed reliability) through the relay instead
    bare: bool = False  # through BARE_FORWARDER instead of the proxy


@dataclass(frozen=True)
class Ports:
    tcp: int
    udp: int
    quic: int
    tls: dict[str, str]  # the robot's ZenohConfig TLS fields (empty: no QUIC scenarios)


@dataclass
class Result:
    name: str
    ages_s: list[float] = field(default_factory=list)
    reliable_ages_s: list[float] = field(default_factory=list)
    arrivals_s: list[float] = field(default_factory=list)
    sent: int = 0
    cpu_pct: float | None = None
    proxy: dict[str, Any] | None = None
    links: str = ""


class DatagramRelay:
    """A UDP relay for one client (the robot's Zenoh UDP link): drops each datagram with ``loss``."""

    def __init__(self, upstream_port: int, loss: float, seed: int = 0) -> None:
        self.listen = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.listen.bind(("127.0.0.1", 0))
        self.port = self.listen.getsockname()[1]
        self.up = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.up.connect(("127.0.0.1", upstream_port))
        self.loss = loss
        self.rng = random.Random(f"relay:{seed}")
        self.client: tuple[str, int] | None = None
        self.dropped = self.passed = 0
        self._stop = False
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self._stop:
            ready, _, _ = select.select([self.listen, self.up], [], [], 0.2)
            for s in ready:
                data, addr = s.recvfrom(65536)
                if s is self.listen:
                    self.client = addr
                if self.loss and self.rng.random() < self.loss:
                    self.dropped += 1
                    continue
                self.passed += 1
                if s is self.listen:
                    self.up.send(data)
                elif self.client is not None:
                    self.listen.sendto(data, self.client)

    def close(self) -> None:
        self._stop = True
        self.thread.join(1.0)
        self.listen.close()
        self.up.close()


def cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def run_scenario(sc: Scenario, ports: Ports, seconds: float, tmp: Path) -> Result:
    res = Result(sc.name)
    proxy = None
    relay = None
    stats_path = tmp / f"{sc.name.replace(' ', '_')}.json"
    try:
        tcp_port = ports.tcp
        if sc.bare:
            proxy = subprocess.Popen(
                [sys.executable, "-c", BARE_FORWARDER, str(tcp_port)], stdout=subprocess.PIPE, text=True
            )
            assert proxy.stdout is not None
            tcp = proxy.stdout.readline().strip()
        elif sc.proxy_args is None:
            tcp = f"tcp/127.0.0.1:{tcp_port}"
        else:
            argv = [sys.executable, "-m", "hil_mock.cli", "netproxy", "--listen", "127.0.0.1:0"]
            argv += ["--upstream", f"127.0.0.1:{tcp_port}", "--stats-json", str(stats_path), *sc.proxy_args]
            argv += ["--start-at", str(time.time() + 1.5)]  # outages: after the warm-up, in the measured span
            proxy = subprocess.Popen(argv, stdout=subprocess.PIPE, text=True)
            assert proxy.stdout is not None
            tcp = proxy.stdout.readline().strip()
        locators = [tcp]
        if sc.udp_loss is not None:
            relay = DatagramRelay(ports.udp, sc.udp_loss)
            locators = [f"{tcp}?rel=1", f"udp/127.0.0.1:{relay.port}?rel=0"]
        z = ZenohConfig()
        if sc.quic_loss is not None:
            relay = DatagramRelay(ports.quic, sc.quic_loss)
            locators = [f"quic/127.0.0.1:{relay.port}?mixed_rel=1"]
            z = ZenohConfig(**ports.tls)  # type: ignore[arg-type]
        conf = client_config_data(z, connect=locators)
        if sc.udp_loss is not None:
            conf["connect"]["endpoints"] = [{"strategy": "allOf", "locators": locators}]
        conf["transport"]["unicast"] = {"max_links": 2}
        direct = client_config_data(ZenohConfig(), connect=[f"tcp/127.0.0.1:{tcp_port}"])
        here = zenoh.open(zenoh.Config.from_json5(json.dumps(direct)))
        lock = threading.Lock()

        def on(rel: bool) -> Any:
            def cb(sample: zenoh.Sample) -> None:
                now = time.time()
                _, sent = struct.unpack_from("<qd", sample.payload.to_bytes())
                with lock:
                    (res.reliable_ages_s if rel else res.ages_s).append(now - sent)
                    if not rel:
                        res.arrivals_s.append(now)

            return cb

        subs = [here.declare_subscriber(f"{KEY}/robot/state", on(False))]
        if sc.also_reliable:
            subs.append(here.declare_subscriber(f"{KEY}/robot/reliable", on(True)))
        nbs = [here.declare_publisher(f"{KEY}/nb{j}/state", express=True) for j in (1, 2)]
        flags = [json.dumps(conf), str(seconds), sc.reliability, "yes" if sc.also_reliable else "no"]
        robot = subprocess.Popen(
            [sys.executable, "-c", ROBOT, *flags],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])},
        )
        assert robot.stdin is not None and robot.stdout is not None
        assert robot.stdout.readline().strip() == "up"
        time.sleep(1.0)  # the declarations reach the router
        cpu0 = cpu_s(proxy.pid) if proxy else 0.0
        wall0 = time.monotonic()
        robot.stdin.write("go\n")
        robot.stdin.flush()
        t_next = time.monotonic()
        n = int(seconds * RATE_HZ)
        for i in range(n):
            body = struct.pack("<qd", i, time.time()).ljust(PAYLOAD_BYTES, b".")
            for p in nbs:
                p.put(body)
            t_next += 1.0 / RATE_HZ
            time.sleep(max(0.0, t_next - time.monotonic()))
        out = json.loads(robot.stdout.readline())
        if proxy:
            res.cpu_pct = 100.0 * (cpu_s(proxy.pid) - cpu0) / (time.monotonic() - wall0)
        res.sent = out["sent"]
        res.links = " ".join(out["links"])
        robot.wait(10)
        for s in subs:
            s.undeclare()
        here.close()
    finally:
        if proxy is not None:
            proxy.send_signal(signal.SIGTERM)
            proxy.wait(10)
            if stats_path.exists():
                res.proxy = json.loads(stats_path.read_text())
        if relay is not None:
            relay.close()
    return res


def pct_ms(xs: list[float], q: float) -> float:
    return 1e3 * percentile(sorted(xs), q) if xs else float("nan")


def report(results: list[Result]) -> None:
    base = next(r for r in results if r.name == "no impairment")
    b50, b99 = pct_ms(base.ages_s, 0.5), pct_ms(base.ages_s, 0.99)
    print(
        f"{'scenario':<28} {'recv/sent':>10} {'p50 ms':>8} {'p99 ms':>8} {'max ms':>8} "
        f"{'p50/base':>8} {'p99/base':>8} {'max gap ms':>10} {'proxy CPU':>9}  "
        "proxy up: chunks held by loss/outage/order"
    )
    for r in results:
        p50, p99, mx = pct_ms(r.ages_s, 0.5), pct_ms(r.ages_s, 0.99), pct_ms(r.ages_s, 1.0)
        gaps = [b - a for a, b in zip(r.arrivals_s, r.arrivals_s[1:], strict=False)]
        gap = 1e3 * max(gaps) if gaps else float("nan")
        cpu = f"{r.cpu_pct:.1f} %" if r.cpu_pct is not None else "-"
        held = ""
        if r.proxy:
            up = r.proxy["up"]
            held = f"up {up['held_by_loss']}/{up['held_by_outage']}/{up['held_by_order']} of {up['chunks']}"
            c = r.proxy["connections"]
            held += f", connections {c['accepted']}"
        print(
            f"{r.name:<28} {len(r.ages_s):>4}/{r.sent:<5} {p50:>8.2f} {p99:>8.2f} {mx:>8.1f} "
            f"{p50 / b50:>8.2f} {p99 / b99:>8.2f} {gap:>10.1f} {cpu:>9}  {held}"
        )
        if r.reliable_ages_s:
            print(
                f"{'   the reliable stream':<28} {len(r.reliable_ages_s):>4}/{r.sent:<5} "
                f"{pct_ms(r.reliable_ages_s, 0.5):>8.2f} {pct_ms(r.reliable_ages_s, 0.99):>8.2f} "
                f"{pct_ms(r.reliable_ages_s, 1.0):>8.1f}"
            )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=8.0, help="measured seconds per scenario (<= 15)")
    ap.add_argument("--no-udp", action="store_true", help="skip the best-effort UDP and QUIC scenarios")
    ap.add_argument("--only", metavar="TEXT", help="only the scenarios named with TEXT (and the base)")
    args = ap.parse_args()
    seconds = min(args.seconds, 15.0)
    print(f"eclipse-zenoh {_zenoh_version()}, {seconds:g} s per scenario, {os.cpu_count()} CPUs")
    tmp_dir = tempfile.TemporaryDirectory(prefix="bench-netproxy-")
    tmp = Path(tmp_dir.name)
    robot_tls, router_tls = _pki(tmp)
    ports = Ports(free_port(), free_port(), free_port(), robot_tls)
    listen = [f"tcp/127.0.0.1:{ports.tcp}", f"udp/127.0.0.1:{ports.udp}"]
    if robot_tls:
        listen.append(f"quic/127.0.0.1:{ports.quic}?mixed_rel=1")
    router = subprocess.Popen(
        [sys.executable, "-c", ROUTER, json.dumps(listen), json.dumps(router_tls)],
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])},
    )
    assert router.stdout is not None and router.stdout.readline().strip() == "up"
    scenarios = [
        Scenario("direct (no proxy)", None),
        Scenario("bare forwarder (CPU floor)", None, bare=True),
        Scenario("no impairment", []),
        Scenario("delay 20 ms + jitter 20 ms", ["--delay", "0.02", "--jitter", "0.02"]),
        Scenario("loss 1 % (TCP)", ["--loss", "0.01", "--seed", "1"]),
        Scenario("loss 5 % (TCP)", ["--loss", "0.05", "--seed", "1"]),
        Scenario("outage 0.5 s at 3 s", ["--outage", "3:0.5"]),
        Scenario("outage 2 s at 3 s", ["--outage", "3:2"]),
    ]
    if not args.no_udp:
        scenarios += [
            Scenario("UDP link, TCP +100 ms", ["--delay", "0.1"], 0.0, "best_effort", also_reliable=True),
            Scenario("UDP link, loss 5 % both", ["--loss", "0.05", "--seed", "1"], 0.05, "best_effort"),
        ]
        if robot_tls:
            scenarios += [
                Scenario("QUIC mixed, no loss", None, None, "best_effort", True, quic_loss=0.0),
                Scenario("QUIC mixed, loss 5 %", None, None, "best_effort", True, quic_loss=0.05),
            ]
    if args.only:
        scenarios = [sc for sc in scenarios if args.only in sc.name or sc.name == "no impairment"]
    results = []
    try:
        for sc in scenarios:
            r = run_scenario(sc, ports, seconds, tmp)
            results.append(r)
            print(f"  ran {sc.name}: {len(r.ages_s)} states, links {r.links}", flush=True)
        if not args.no_udp and not args.only:
            print(f"  {all_of_without_udp(ports.tcp)}", flush=True)
    finally:
        router.send_signal(signal.SIGTERM)
        router.wait(10)
        tmp_dir.cleanup()
    report(results)


def all_of_without_udp(tcp_port: int) -> str:
    """Whether a client whose ``allOf`` UDP locator cannot connect (nothing listens there) still opens."""
    conf = client_config_data(ZenohConfig(), connect=[f"tcp/127.0.0.1:{tcp_port}"])
    locators = [f"tcp/127.0.0.1:{tcp_port}?rel=1", f"udp/127.0.0.1:{free_port()}?rel=0"]
    conf["connect"] = {"endpoints": [{"strategy": "allOf", "locators": locators}], "timeout_ms": 3000}
    conf["transport"]["unicast"] = {"max_links": 2}
    what = "allOf [tcp, udp] with the UDP port closed:"
    t0 = time.monotonic()
    try:
        s = zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
    except Exception:  # zenoh.ZError: "Unable to connect to any of [Locators(...)]"
        return f"{what} open failed after {time.monotonic() - t0:.1f} s (connect timeout 3 s)"
    s.close()
    return f"{what} opened after {time.monotonic() - t0:.1f} s"


def _pki(directory: Path) -> tuple[dict[str, str], dict[str, str]]:
    """The fleet's mutual-TLS files for robot 1 and the router (deploy/certs.py), as ZenohConfig fields; none
    without the ``cryptography`` package (then no QUIC scenarios)."""
    try:
        from deploy.certs import Pki, ensure_pki, robot_cn
    except ImportError:
        return {}, {}
    ensure_pki(directory / "pki", [1])
    pki = Pki(directory / "pki")

    def fields(stem: str) -> dict[str, str]:
        return {
            "tls_root_ca": str(pki.ca_cert),
            "tls_certificate": str(pki.cert(stem)),
            "tls_private_key": str(pki.key(stem)),
        }

    return fields(robot_cn(1)), fields("router")


def _zenoh_version() -> str:
    from importlib.metadata import version

    return version("eclipse-zenoh")


if __name__ == "__main__":
    main()
