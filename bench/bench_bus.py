"""What one robot sends and receives on the Zenoh bus, for fleets of N = 4, 16, 64 (prints numbers; not a
test). The figures are in docs/daemon.md, "Network budget".

    .venv/bin/python bench/bench_bus.py [--seconds S] [--sizes 4,16,64] [--per-process K]

Per fleet size N, in one run: a router (the project's router configuration) on 127.0.0.1 in this process, and

- N simulated robots 0..N-1 in ceil(N/K) publisher processes of K Zenoh client sessions each (one session per
  robot, as on the robots: each has its own transport to the router), each session opened by
  :class:`onboard.bus.session.Bus` as the daemon opens it (the same publishers, QoS, liveliness token and
  command subscriptions; no in-neighbours: the others' subscriptions do not change what the measured robot
  is sent) and publishing as the daemon does: the 104-byte state (onboard.wire.encode) at 100 Hz, the same
  state on the heartbeat key every 10th tick, the health message (onboard.health.health_payload, two
  in-neighbours' ages) at 10 Hz and the status (the real one shown in docs/daemon.md, re-serialised with
  the daemon's json.dumps) at 2 Hz;
- the measured robot (id N: one more robot of the fleet) in its own process: a Bus subscribing exactly as a
  daemon with two in-neighbours (0, 1) and two out-neighbours (2, 3) does: the in-neighbours' states and
  liveliness, the out-neighbours' heartbeats and liveliness, the three commands and the halts; its loop
  drains the states every 10 ms, as the daemon's tick;
- the baseline, in its own process: one session subscribed to ``P/robot/*/state``, every robot's state,
  which is what an O(N) design (each robot reads the whole fleet) would receive;
- the operator and ground station, in this process: one session that sends one ``start`` command during the
  measured window and (unless ``--no-ground``) subscribes as the live view does (onboard/ground/foxglove.py:
  every robot's heartbeat, health, status and liveliness). Zenoh sends a publisher's samples only when a
  subscriber matches them, so without it a robot's status, health and heartbeats (nobody watches robot 0)
  never leave the robot: the uplink figure with it is the full one.

The measured robot, the baseline and robot 0 connect through counting TCP proxies in this process
(hil_mock/netproxy.py without impairment), so what each receives (downlink: router -> robot) and robot 0
sends (uplink: robot -> router) is counted in bytes on the wire's TCP payload (Zenoh's framing, keys,
keep-alives included; TCP/IP headers not). Next to it: the payload bytes counted in the callbacks, and the
``rchar`` delta of /proc/<pid>/io of each subscriber process (read()s only: Zenoh reads its sockets with
recv(), which rchar does not count, so it stays near zero; shown to say so). Also: each publisher's achieved
state rate and the CPU of every process, so that whether the host kept up is in the output.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import re
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import zenoh

from onboard import wire
from onboard.bus.commands import command_payload, send_command
from onboard.bus.config import router_config, session_config
from onboard.bus.keys import HEARTBEAT_HZ, Keys
from onboard.bus.session import Bus
from onboard.core.config import ZenohConfig
from onboard.core.model import RobotState
from onboard.core.neighbours import NeighbourState
from onboard.core.statemachine import State
from onboard.health import HEALTH_EVERY_S, health_payload

ROOT = Path(__file__).resolve().parent.parent
FLEET = "bench"
CONTROL_HZ = 100.0
STATUS_PERIOD_S = 0.5  # onboard/daemon.py STATUS_PERIOD_S
IN_NEIGHBOURS = (0, 1)
OUT_NEIGHBOURS = (2, 3)


def keys() -> Keys:
    return Keys.for_fleet("formation", FLEET)


def client(port: int) -> Any:
    return session_config(ZenohConfig(connect=(f"tcp/127.0.0.1:{port}",), lease_ms=1000))


def status_body() -> dict[str, Any]:
    """The real status message shown in docs/daemon.md (robot 1 of a 4-robot mock fleet)."""
    text = (ROOT / "docs" / "daemon.md").read_text()
    m = re.search(r"```json\n(.*?)```", text[text.index("## Status JSON") :], re.S)
    if m is None:
        raise SystemExit("bench_bus: no status example found in docs/daemon.md, section 'Status JSON'")
    body: dict[str, Any] = json.loads(m.group(1))
    return body


def cpu_s(pid: int) -> float:
    f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def rchar(pid: int) -> int:
    for line in Path(f"/proc/{pid}/io").read_text().splitlines():
        if line.startswith("rchar:"):
            return int(line.split()[1])
    return 0


def noop(*_: object) -> None:
    return None


# -- child roles (this script, re-run with --role) -----------------------------------------------------------


def reply(data: dict[str, Any]) -> None:
    sys.stdout.write(json.dumps(data) + "\n")
    sys.stdout.flush()


async def serve_marks(loop: asyncio.AbstractEventLoop, counters: Any) -> None:
    """Answer each line on stdin with the counters (JSON); return at EOF."""
    done = loop.create_future()

    def on_line() -> None:
        line = sys.stdin.readline()
        if not line:
            loop.remove_reader(sys.stdin.fileno())
            if not done.done():
                done.set_result(None)
            return
        reply(counters())

    loop.add_reader(sys.stdin.fileno(), on_line)
    await done


async def run_publisher(ids: list[int], port: int, uplink_port: int) -> None:
    loop = asyncio.get_running_loop()
    k = keys()
    buses = [
        Bus(
            client(uplink_port if rid == 0 else port),
            k,
            rid,
            (),
            on_state=noop,
            on_alive=noop,
            on_command=noop,
        )
        for rid in ids
    ]
    await asyncio.gather(*(b.open() for b in buses))
    status = status_body()
    boot = {rid: (0x5EED0000 + rid) & 0xFFFFFFFF for rid in ids}
    beat_every = round(CONTROL_HZ / HEARTBEAT_HZ)
    health_every = round(HEALTH_EVERY_S * CONTROL_HZ)
    status_every = round(STATUS_PERIOD_S * CONTROL_HZ)
    period = 1.0 / CONTROL_HZ
    ticks = skipped = 0
    stop = asyncio.Event()

    async def tick_loop() -> None:
        nonlocal ticks, skipped
        t0, n = loop.time(), 0
        while not stop.is_set():
            n += 1
            deadline = t0 + n * period
            now_l = loop.time()
            if now_l > deadline + period:  # behind by more than a period: skip, as a fixed-rate loop does
                lost = int((now_l - deadline) / period)
                skipped += lost
                n += lost
                deadline = t0 + n * period
            await asyncio.sleep(max(0.0, deadline - loop.time()))
            ticks += 1
            now = time.time()
            ns = time.time_ns()
            for b in buses:
                rid = b.robot_id
                st = RobotState(0.5 * rid, 0.01 * ticks, 0.1, 0.2, 0.01, 0.0, 0.0)
                msg = NeighbourState(rid, ticks, ns, st, int(State.RUNNING), boot[rid])
                b.publish_state(wire.encode(msg), heartbeat=ticks % beat_every == 0)
                if ticks % health_every == 0:
                    ages = {(rid + 1) % 64: 0.0021, (rid + 2) % 64: 0.0034}
                    h = health_payload(
                        robot_id=rid,
                        unix_s=now,
                        state="RUNNING",
                        t_s=ticks * period,
                        eta_m=(0.0289, 0.0196),
                        rho_m=0.416,
                        margin=0.9304,
                        late_max_s=0.00091,
                        overruns=0,
                        ages_s=ages,
                    )
                    b.publish_status(h, health=True)
                if ticks % status_every == 0:
                    status["robot"], status["unix_s"], status["t_s"] = rid, now, ticks * period
                    b.publish_status(json.dumps(status, allow_nan=False, default=str).encode())

    def counters() -> dict[str, Any]:
        return {
            "t": time.monotonic(),
            "published": sum(b.published for b in buses),
            "errors": sum(b.publish_errors for b in buses),
            "ticks": ticks,
            "skipped": skipped,
        }

    reply({"ready": True})
    task = asyncio.create_task(tick_loop())
    try:
        await serve_marks(loop, counters)
    finally:
        stop.set()
        await task
        for b in buses:
            b.close()


@dataclass
class Counts:
    samples: int = 0
    payload_bytes: int = 0

    def add(self, payload: bytes) -> None:
        self.samples += 1
        self.payload_bytes += len(payload)


async def run_robot(rid: int, port: int) -> None:
    """The measured robot: subscribes as a daemon with in-neighbours 0, 1 and out-neighbours 2, 3."""
    loop = asyncio.get_running_loop()
    kinds = {"state": Counts(), "heartbeat": Counts(), "command": Counts(), "halt": Counts()}
    alive = {"put": 0, "delete": 0}

    def on_state(j: int, payload: bytes, _wall: float, _mono: float) -> None:
        kinds["state" if j in IN_NEIGHBOURS else "heartbeat"].add(payload)

    def on_alive(_j: int, up: bool) -> None:
        alive["put" if up else "delete"] += 1

    bus = Bus(
        client(port),
        keys(),
        rid,
        IN_NEIGHBOURS,
        on_state=on_state,
        on_alive=on_alive,
        on_command=lambda _n, p: kinds["command"].add(p),
        on_halt=lambda _j, p: kinds["halt"].add(p),
        watched=OUT_NEIGHBOURS,
    )
    await bus.open()
    stop = asyncio.Event()

    async def drain() -> None:  # the daemon's tick drains the queued states
        while not stop.is_set():
            await asyncio.sleep(0.01)
            bus.deliver_states()

    def counters() -> dict[str, Any]:
        bus.deliver_states()
        return {
            "t": time.monotonic(),
            "kinds": {n: [c.samples, c.payload_bytes] for n, c in kinds.items()},
            "alive": dict(alive),
            "dropped": bus.states_dropped,
        }

    reply({"ready": True})
    task = asyncio.create_task(drain())
    try:
        await serve_marks(loop, counters)
    finally:
        stop.set()
        await task
        bus.close()


def run_wildcard(port: int) -> None:
    """The O(N) baseline: every robot's state."""
    counts = Counts()
    session: Any = zenoh.open(client(port))
    sub = session.declare_subscriber(
        f"{keys().prefix}/robot/*/state", lambda s: counts.add(s.payload.to_bytes())
    )
    reply({"ready": True})
    for _ in sys.stdin:
        reply({"t": time.monotonic(), "kinds": {"state": [counts.samples, counts.payload_bytes]}})
    sub.undeclare()
    session.close()


# -- the orchestrator ----------------------------------------------------------------------------------------


class Child:
    def __init__(self, args: list[str]) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, __file__, *args], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
        )
        self.name = " ".join(args)

    def read(self) -> dict[str, Any]:
        out: IO[str] | None = self.proc.stdout
        assert out is not None
        line = out.readline()
        if not line:
            raise SystemExit(f"bench_bus: child '{self.name}' ended (exit {self.proc.wait()})")
        data: dict[str, Any] = json.loads(line)
        return data

    def ask(self) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write("m\n")
        self.proc.stdin.flush()

    def close(self) -> None:
        if self.proc.stdin is not None:
            self.proc.stdin.close()
        try:
            rc = self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            rc = self.proc.wait()
        if rc != 0:
            print(f"  (child '{self.name}' exited {rc})")


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def proxy(port: int) -> Any:
    from hil_mock.netproxy import Impairment, NetProxy

    p = NetProxy(0, "127.0.0.1", port, Impairment().schedule)
    p.start_thread()
    return p


def kbit(bps: float) -> str:
    return f"{bps:,.0f} B/s ({bps * 8 / 1000:,.1f} kbit/s)"


def measure(
    n: int, seconds: float, per_process: int, with_ground: bool, router_timestamps: bool
) -> dict[str, Any]:
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    rcfg = router_config(ZenohConfig(connect=(ep,), router_listen=(ep,), lease_ms=1000))
    if not router_timestamps:
        rcfg.insert_json5("timestamping/enabled", "false")
    router: Any = zenoh.open(rcfg)
    p_robot, p_base, p_up = proxy(port), proxy(port), proxy(port)
    children: list[Child] = []
    try:
        robot = Child(["--role", "robot", "--id", str(n), "--port", str(p_robot.port)])
        base = Child(["--role", "wildcard", "--port", str(p_base.port)])
        pubs = [
            Child(
                [
                    "--role",
                    "publisher",
                    "--ids",
                    ",".join(str(i) for i in range(a, min(n, a + per_process))),
                    "--port",
                    str(port),
                    "--uplink-port",
                    str(p_up.port),
                ]
            )
            for a in range(0, n, per_process)
        ]
        children = [robot, base, *pubs]
        for c in children:
            c.read()  # ready
        operator: Any = zenoh.open(client(port))
        ground = Counts()
        if with_ground:  # the live view's subscriptions (onboard/ground/foxglove.py)
            k = keys()
            for key in (k.heartbeat_all, k.health_all, k.status_all):
                operator.declare_subscriber(key, lambda s: ground.add(s.payload.to_bytes()))
            operator.liveliness().declare_subscriber(k.alive_all, noop, history=True)
        time.sleep(2.0)  # settle: declarations, liveliness histories

        def snap() -> dict[str, Any]:
            for c in children:
                c.ask()
            out = {c.name: c.read() for c in children}
            return {
                "t": time.monotonic(),
                "children": out,
                "robot_down": p_robot.stats()["down"]["bytes"],
                "robot_up": p_robot.stats()["up"]["bytes"],
                "base_down": p_base.stats()["down"]["bytes"],
                "up0_up": p_up.stats()["up"]["bytes"],
                "up0_down": p_up.stats()["down"]["bytes"],
                "cpu": {c.name: cpu_s(c.proc.pid) for c in children} | {"main": cpu_s(os.getpid())},
                "rchar": {"robot": rchar(robot.proc.pid), "base": rchar(base.proc.pid)},
                "ground": (ground.samples, ground.payload_bytes),
            }

        s0 = snap()
        time.sleep(seconds / 2)
        sent = send_command(operator, keys(), "start", command_payload("start", at_unix_s=time.time() + 10))
        time.sleep(seconds / 2)
        s1 = snap()
        operator.close()
    finally:
        for c in children:
            c.close()
        for p in (p_robot, p_base, p_up):
            p.close()
        router.close()
    dt = s1["t"] - s0["t"]

    def kind(child: Child, name: str) -> tuple[float, float]:
        a = s0["children"][child.name]["kinds"][name]
        b = s1["children"][child.name]["kinds"][name]
        return (b[0] - a[0]) / dt, (b[1] - a[1]) / dt

    pub_rate = sum(
        s1["children"][c.name]["published"] - s0["children"][c.name]["published"] for c in pubs
    ) / (dt * n)
    skipped = sum(s1["children"][c.name]["skipped"] - s0["children"][c.name]["skipped"] for c in pubs)
    cpu = {name: (s1["cpu"][name] - s0["cpu"][name]) / dt * 100 for name in s0["cpu"]}
    return {
        "n": n,
        "dt": dt,
        "processes": len(pubs),
        "command_matched": sent,
        "pub_rate": pub_rate,
        "skipped": skipped,
        "robot": {k: kind(robot, k) for k in ("state", "heartbeat", "command", "halt")},
        "robot_dropped": s1["children"][robot.name]["dropped"],
        "robot_tcp_down": (s1["robot_down"] - s0["robot_down"]) / dt,
        "robot_tcp_up": (s1["robot_up"] - s0["robot_up"]) / dt,
        "base": kind(base, "state"),
        "base_tcp_down": (s1["base_down"] - s0["base_down"]) / dt,
        "up0_tcp_up": (s1["up0_up"] - s0["up0_up"]) / dt,
        "up0_tcp_down": (s1["up0_down"] - s0["up0_down"]) / dt,
        "rchar": {k: (s1["rchar"][k] - s0["rchar"][k]) / dt for k in s0["rchar"]},
        "cpu_pub": sum(v for k, v in cpu.items() if k.startswith("--role publisher")),
        "cpu_robot": cpu[robot.name],
        "cpu_base": cpu[base.name],
        "cpu_main": cpu["main"],
        "ground": tuple((b - a) / dt for a, b in zip(s0["ground"], s1["ground"], strict=True)),
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--sizes", default="4,16,64")
    ap.add_argument("--per-process", type=int, default=16, help="robot sessions per publisher process")
    ap.add_argument(
        "--no-ground",
        action="store_true",
        help="without the live view's subscriptions (a robot's status, health, heartbeat are then not sent)",
    )
    ap.add_argument(
        "--no-router-timestamps",
        action="store_true",
        help="the router without timestamping (Zenoh's router stamps every sample it forwards by default)",
    )
    ap.add_argument("--role", choices=("publisher", "robot", "wildcard"), help=argparse.SUPPRESS)
    ap.add_argument("--ids", help=argparse.SUPPRESS)
    ap.add_argument("--id", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--port", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--uplink-port", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.role == "publisher":
        asyncio.run(run_publisher([int(i) for i in args.ids.split(",")], args.port, args.uplink_port))
        return
    if args.role == "robot":
        asyncio.run(run_robot(args.id, args.port))
        return
    if args.role == "wildcard":
        run_wildcard(args.port)
        return
    try:
        sizes = [int(s) for s in args.sizes.split(",")]
    except ValueError:
        raise SystemExit(
            f"bench_bus: --sizes: expected comma-separated integers, got {args.sizes!r}"
        ) from None
    if any(s < 4 for s in sizes) or args.per_process < 1:
        raise SystemExit("bench_bus: --sizes: each >= 4 (the measured robot reads 0, 1, watches 2, 3)")

    st = wire.encode(
        NeighbourState(0, 1, time.time_ns(), RobotState(0, 0, 0, 0, 0, 0, 0), int(State.RUNNING))
    )
    status = json.dumps(status_body(), allow_nan=False, default=str).encode()
    health = health_payload(
        robot_id=1, unix_s=time.time(), state="RUNNING", t_s=10.0, eta_m=(0.0289, 0.0196), rho_m=0.416,
        margin=0.9304, late_max_s=0.00091, overruns=0, ages_s={0: 0.0021, 2: 0.0034},
    )  # fmt: skip
    up_payload = len(st) * CONTROL_HZ + len(st) * HEARTBEAT_HZ + len(health) / HEALTH_EVERY_S
    up_payload += len(status) / STATUS_PERIOD_S
    down_payload = len(st) * CONTROL_HZ * len(IN_NEIGHBOURS) + len(st) * HEARTBEAT_HZ * len(OUT_NEIGHBOURS)
    print(
        f"messages: state {len(st)} B at {CONTROL_HZ:.0f} Hz, heartbeat {len(st)} B at "
        f"{HEARTBEAT_HZ:.0f} Hz, health {len(health)} B at {1 / HEALTH_EVERY_S:.0f} Hz, "
        f"status {len(status)} B at {1 / STATUS_PERIOD_S:.0f} Hz; expected payload: "
        f"uplink {kbit(up_payload)}, downlink of a robot with {len(IN_NEIGHBOURS)} in- and "
        f"{len(OUT_NEIGHBOURS)} out-neighbours {kbit(down_payload)}"
    )
    print(
        f"window {args.seconds:g} s per size; publisher processes of {args.per_process} sessions; "
        f"host: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}"
    )
    rows: list[tuple[int, float, float, float, float, float]] = []
    for n in sizes:
        r = measure(n, args.seconds, args.per_process, not args.no_ground, not args.no_router_timestamps)
        rs, rh, rc = r["robot"]["state"], r["robot"]["heartbeat"], r["robot"]["command"]
        bs = r["base"]
        cb = rs[1] + rh[1] + rc[1] + r["robot"]["halt"][1]
        got = rs[0] + rh[0] + rc[0] + r["robot"]["halt"][0]
        scale = CONTROL_HZ / r["pub_rate"] if r["pub_rate"] > 0 else math.nan
        print(f"\nN = {n} robots ({r['processes']} publisher processes), {r['dt']:.1f} s measured:")
        print(
            f"  publishers: {r['pub_rate']:.1f} states/s per robot (target {CONTROL_HZ:.0f}), "
            f"{r['skipped']} ticks skipped; CPU % of a core: publishers {r['cpu_pub']:.0f}, "
            f"router+proxies {r['cpu_main']:.0f}, measured robot {r['cpu_robot']:.1f}, "
            f"baseline {r['cpu_base']:.1f}"
        )
        print(
            f"  measured robot (downlink): states {rs[0]:.1f}/s, heartbeats {rh[0]:.1f}/s, "
            f"commands {rc[0] * r['dt']:.0f} in the window (matched: {r['command_matched']}), "
            f"dropped {r['robot_dropped']}; callbacks {kbit(cb)}; "
            f"TCP from the router {kbit(r['robot_tcp_down'])}, "
            f"{(r['robot_tcp_down'] - cb) / max(got, 1e-9):.0f} B per sample beyond its payload; "
            f"TCP to the router {kbit(r['robot_tcp_up'])} (it publishes nothing: keep-alives); "
            f"rchar {r['rchar']['robot']:,.0f} B/s"
        )
        print(
            f"  baseline P/robot/*/state (O(N)): states {bs[0]:.1f}/s, callbacks {kbit(bs[1])}, "
            f"TCP from the router {kbit(r['base_tcp_down'])}, "
            f"{(r['base_tcp_down'] - bs[1]) / max(bs[0], 1e-9):.0f} B per sample beyond its payload; "
            f"rchar {r['rchar']['base']:,.0f} B/s"
        )
        print(
            f"  robot 0 (uplink): TCP to the router {kbit(r['up0_tcp_up'])}, from the router "
            f"{kbit(r['up0_tcp_down'])}"
        )
        if not args.no_ground:
            g = r["ground"]
            print(
                f"  ground station (live view: every heartbeat, health, status): {g[0]:.0f} samples/s, "
                f"callbacks {kbit(g[1])}"
            )
        if not math.isfinite(r["pub_rate"]) or r["pub_rate"] < 0.9 * CONTROL_HZ:
            print("  WARNING: the publishers did not keep 90 % of the rate: this host is overloaded")
        down, base, up = r["robot_tcp_down"] * scale, r["base_tcp_down"] * scale, r["up0_tcp_up"] * scale
        rows.append((n, r["pub_rate"], down, base, up, cb * scale))
    ref = rows[0][2]
    print(
        f"\nsummary, TCP bytes scaled to {CONTROL_HZ:.0f} Hz by each size's achieved publishing rate "
        f"(downlink: router -> robot; the baseline: every state; uplink: robot 0 -> router):"
    )
    print(f"{'N':>4} {'pub Hz':>7} {'downlink':>26} {'vs N=' + str(rows[0][0]):>8} {'baseline':>28} "
          f"{'base/down':>9} {'uplink':>26}")  # fmt: skip
    for n, hz, down, base, up, _cb in rows:
        print(
            f"{n:>4} {hz:>7.1f} {kbit(down):>26} {down / ref:>7.2f}x {kbit(base):>28} {base / down:>8.1f}x "
            f"{kbit(up):>26}"
        )
    print(
        f"payload alone (the callbacks' bytes, scaled): downlink {kbit(rows[-1][5])} at N = {rows[-1][0]}; "
        f"uplink payload expected {kbit(up_payload)}"
    )


if __name__ == "__main__":
    main()
