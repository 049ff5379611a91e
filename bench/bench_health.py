"""What the live view's 10 Hz health message (onboard/health.py) adds to a robot's uplink.

A Zenoh router and a client session in this process, the client's TCP connection through a relay that counts
the bytes from the client to the router. Three phases of the same length, in this order: idle (the session's
keep-alives: the baseline), the robot's state stream as the daemon publishes it (104-byte states at the
control rate, every tenth also on the heartbeat key), and the health message at 10 Hz, built by
``health_payload`` for a follower with two in-neighbours (the largest in the paper's fleet). Prints the
payload sizes, the time to build each (per message and per second of the loop), each phase's bytes/s on
the link, and the health message's added bytes/s against the state stream's.

    .venv/bin/python bench/bench_health.py [--seconds 5]
"""

from __future__ import annotations

import argparse
import json
import socket
import threading
import time
from typing import Any

import zenoh

from onboard import wire
from onboard.bus.keys import HEARTBEAT_HZ, Keys
from onboard.core.model import RobotState
from onboard.core.neighbours import NeighbourState
from onboard.health import HEALTH_EVERY_S, health_payload

CONTROL_HZ = 100.0


class Relay:
    """client -> relay -> router, counting the client's bytes."""

    def __init__(self, target_port: int) -> None:
        self.sent = 0
        self._target = target_port
        self._srv = socket.socket()
        self._srv.bind(("127.0.0.1", 0))
        self._srv.listen(4)
        self.port = int(self._srv.getsockname()[1])
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            c, _ = self._srv.accept()
            r = socket.create_connection(("127.0.0.1", self._target))
            threading.Thread(target=self._pump, args=(c, r, True), daemon=True).start()
            threading.Thread(target=self._pump, args=(r, c, False), daemon=True).start()

    def _pump(self, a: socket.socket, b: socket.socket, count: bool) -> None:
        while data := a.recv(65536):
            if count:
                self.sent += len(data)
            b.sendall(data)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _health() -> bytes:
    return health_payload(
        robot_id=3, unix_s=time.time(), state="RUNNING", t_s=12.345678, eta_m=(0.0123456, -0.0345678),
        rho_m=0.3456789, margin=0.9123456, late_max_s=0.00123456, overruns=0,
        ages_s={1: 0.00212345, 2: 0.00234567},
    )  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0)
    args = ap.parse_args()
    port = _free_port()
    rc = zenoh.Config()
    rc.insert_json5("mode", '"router"')
    rc.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    rc.insert_json5("scouting/multicast/enabled", "false")
    router: Any = zenoh.open(rc)
    relay = Relay(port)
    cc = zenoh.Config()
    cc.insert_json5("mode", '"client"')
    cc.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{relay.port}"]))
    cc.insert_json5("scouting/multicast/enabled", "false")
    client: Any = zenoh.open(cc)
    keys = Keys.for_fleet("formation", "bench")
    got = {"n": 0}
    subs = [router.declare_subscriber(k, lambda _s: got.__setitem__("n", got["n"] + 1))
            for k in (keys.state(3), keys.heartbeat(3), keys.health(3))]  # fmt: skip
    state_pub = client.declare_publisher(keys.state(3), congestion_control=zenoh.CongestionControl.DROP,
                                         express=True)  # fmt: skip
    beat_pub = client.declare_publisher(keys.heartbeat(3), express=True)
    health_pub = client.declare_publisher(keys.health(3))
    time.sleep(1.0)  # declarations done
    st = RobotState(1.0, 2.0, 0.1, 0.1, 0.01, 0.1, 0.0, 0.0, 0.0, 0.0)

    def phase(name: str, hz: float, put: object) -> float:
        n0, t0 = relay.sent, time.monotonic()
        k = 0
        while (now := time.monotonic()) < t0 + args.seconds:
            if hz > 0 and now >= t0 + k / hz:
                put(k)  # type: ignore[operator]
                k += 1
            time.sleep(0.001)
        rate = (relay.sent - n0) / (time.monotonic() - t0)
        print(f"{name:<34} {k / args.seconds:6.1f} msg/s  {rate:9.1f} B/s on the link")
        return rate

    def put_state(k: int) -> None:
        msg = NeighbourState(3, k + 1, time.time_ns(), st, 4, 1234)
        payload = wire.encode(msg)
        state_pub.put(payload)
        if (k + 1) % round(CONTROL_HZ / HEARTBEAT_HZ) == 0:
            beat_pub.put(payload)

    def put_health(_k: int) -> None:
        health_pub.put(_health(), encoding=zenoh.Encoding.APPLICATION_JSON)

    print(f"health payload: {len(_health())} B (follower, 2 in-neighbours); state payload: {wire.SIZE} B")
    n = 20000
    t0 = time.perf_counter()
    for _ in range(n):
        _health()
    t_health = (time.perf_counter() - t0) / n
    msg = NeighbourState(3, 1, time.time_ns(), st, 4, 1234)
    t0 = time.perf_counter()
    for _ in range(n):
        wire.encode(msg)
    t_state = (time.perf_counter() - t0) / n
    per_s_h, per_s_s = t_health / HEALTH_EVERY_S * 1e6, t_state * CONTROL_HZ * 1e6
    print(f"building: health {t_health * 1e6:.1f} µs, a state {t_state * 1e6:.2f} µs")
    print(f"per second of the loop: health {per_s_h:.0f} µs, states {per_s_s:.0f} µs")
    idle = phase("idle (baseline)", 0.0, None)
    states = phase(f"state stream ({CONTROL_HZ:g} Hz + heartbeat)", CONTROL_HZ, put_state)
    health = phase(f"health ({1 / HEALTH_EVERY_S:g} Hz)", 1 / HEALTH_EVERY_S, put_health)
    added_h, added_s = health - idle, states - idle
    print(f"health adds {added_h:.0f} B/s per robot on its uplink; the state stream {added_s:.0f} B/s "
          f"(ratio health/states {added_h / added_s:.3f}); received at the router: {got['n']}")  # fmt: skip
    for s in subs:
        s.undeclare()
    client.close()
    router.close()


if __name__ == "__main__":
    main()
