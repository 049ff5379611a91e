"""The impaired TCP link (hil_mock/netproxy.py): the pure schedule, the proxy over loopback, the CLI."""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from hil_mock import cli
from hil_mock.control_socket import send_control
from hil_mock.netproxy import (
    RTO_MAX_S,
    DatagramLink,
    DatagramSchedule,
    DirectionSchedule,
    Impairment,
    ImpairmentError,
    NetProxy,
)


def sched(connection: int = 0, **kw: Any) -> DirectionSchedule:
    return Impairment(**kw).schedule(connection, "up")


def feed(s: DirectionSchedule, times: list[float], nbytes: int = 150) -> list[float]:
    return [s.forward_at(t, nbytes) for t in times]


# --------------------------------------------------------------------------------------- the pure schedule


def test_an_ideal_link_forwards_at_once() -> None:
    s = sched()
    assert feed(s, [1.0, 1.0, 2.5]) == [1.0, 1.0, 2.5]
    assert (s.stats.chunks, s.stats.bytes, s.stats.latency_max_s, s.stats.hold_max_s) == (3, 450, 0.0, 0.0)


def test_latency_is_within_bounds_and_delivery_never_reorders() -> None:
    delay, jitter = 0.02, 0.03
    s = sched(delay_s=delay, jitter_s=jitter, seed=3)
    times = [k * 0.005 for k in range(4000)]  # faster than the jitter: a datagram link would reorder
    out = feed(s, times)
    assert all(b >= a for a, b in itertools.pairwise(out))
    lat = [f - t for f, t in zip(out, times, strict=True)]
    assert min(lat) >= delay and max(lat) < delay + jitter
    assert sum(lat) / len(lat) > delay + jitter / 2  # held behind slower chunks: later than the draws
    assert s.stats.held_by_order > 0 and s.stats.held_by_loss == s.stats.held_by_outage == 0
    slow = sched(delay_s=delay, jitter_s=jitter, seed=3)  # one chunk per 100 ms: the draws themselves
    times = [k * 0.1 for k in range(4000)]
    lat = [f - t for f, t in zip(feed(slow, times), times, strict=True)]
    assert sum(lat) / len(lat) == pytest.approx(delay + jitter / 2, abs=0.001)
    assert slow.stats.held_by_order == 0


def test_a_lost_segment_holds_its_chunk_by_the_rto_and_everything_behind_it() -> None:
    delay, rto = 0.01, 0.2
    s = sched(delay_s=delay, loss=0.05, seed=1)
    times = [k * 0.01 for k in range(20000)]
    out = feed(s, times)
    # every forward time is max(previous, own): own = t + delay + rto·(2^m - 1), m lost transmissions
    prev = -1.0
    own_lost = 0
    for t, f in zip(times, out, strict=True):
        if f > prev + 1e-9:  # not held behind the previous chunk: its own time
            m = round(math.log2((f - t - delay) / rto + 1))
            assert f - t - delay == pytest.approx(rto * (2**m - 1), abs=1e-9)
            own_lost += m > 0
        else:
            assert f == pytest.approx(prev, abs=1e-9)  # head-of-line: released with the chunk ahead
        prev = f
    st = s.stats
    assert st.held_by_loss == pytest.approx(0.05 * len(times), rel=0.1)
    assert st.retransmissions >= st.held_by_loss
    assert own_lost > 0.8 * st.held_by_loss  # (some are hidden behind an earlier, longer hold)
    assert st.held_by_order > 10 * st.held_by_loss  # 20 chunks of 10 ms behind each 200 ms hold
    assert st.hold_max_s >= rto


def test_loss_is_per_segment_and_an_end_of_stream_is_never_lost() -> None:
    n = 20000
    three = sched(loss=0.1, seed=2, mss_bytes=1000)
    feed(three, [k * 1.0 for k in range(n)], nbytes=3000)  # three segments: 1 - 0.9^3 = 27 % held
    assert three.stats.held_by_loss / n == pytest.approx(0.271, abs=0.015)
    # 45 segments at 5 %: 90 % of the chunks lose one, retransmitted together after one RTO; a second
    # RTO only when one of the retransmissions is lost too: 1 - (1 - 0.05^2)^45 = 10.7 %, not 90 %
    big = sched(loss=0.05, seed=2)
    holds = [
        f - t for t, f in zip(range(n), feed(big, [k * 1.0 for k in range(n)], nbytes=45 * 1448), strict=True)
    ]
    assert sum(h > 0 for h in holds) / n == pytest.approx(1 - 0.95**45, abs=0.01)
    assert sum(h > 0.5 for h in holds) / n == pytest.approx(1 - (1 - 0.05**2) ** 45, abs=0.01)
    assert max(holds) <= 3.0
    fin = sched(loss=0.5)
    assert feed(fin, [k * 1.0 for k in range(100)], nbytes=0) == [k * 1.0 for k in range(100)]


def test_an_outage_holds_data_until_tcp_retransmits_after_it() -> None:
    start = 100.0
    s = sched(delay_s=0.01, outages=((1.0, 1.0),))
    assert s.forward_at(100.5, 150) == pytest.approx(100.51)  # not before the start is known:
    s2 = sched(delay_s=0.01, outages=((1.0, 1.0),))
    assert s2.forward_at(start + 1.5, 150) == pytest.approx(101.51)  # no outages without it
    s.set_start(start)
    got = feed(s, [100.995, 101.0, 101.9, 102.0, 102.5])
    # 100.995: in flight when the window opens; retransmitted at +0.2, +0.6, +1.4 s: the last one gets through
    assert got[0] == pytest.approx(102.405)
    assert got[1] == pytest.approx(102.41)  # 101.0 + 1.4 + 0.01
    assert got[2] == got[3] == got[1]  # 101.9 (retransmitted at 102.1) and 102.0 wait behind it
    assert got[4] == pytest.approx(102.51)
    st = s.stats
    assert (st.held_by_outage, st.held_by_order, st.retransmissions) == (3, 2, 7)
    assert st.hold_max_s == pytest.approx(1.4)


def test_backoff_stops_doubling_at_the_maximum_rto() -> None:
    s = sched(rto_s=100.0, outages=((0.0, 250.0),))
    s.set_start(0.0)
    assert s.forward_at(0.0, 1) == pytest.approx(100.0 + RTO_MAX_S + RTO_MAX_S)  # 100, 220, 340


def test_outage_end_cut_times_and_runtime_outages() -> None:
    s = sched(outages=((1.0, 1.0), (2.0, 0.5), (10.0, 3.0)), cut_after_s=1.2)
    assert s.outage_end(1.5) is None and s.cut_times() == ()
    s.set_start(50.0)
    assert s.outage_end(51.5) == pytest.approx(52.5)  # back to back: the end of the second
    assert s.outage_end(52.5) is None and s.outage_end(50.9) is None
    assert s.cut_times() == pytest.approx((61.2,))  # only the 3 s outage lasts longer than 1.2 s
    s.add_window(70.0, 2.0)
    assert s.outage_end(71.0) == pytest.approx(72.0)
    assert s.cut_times() == pytest.approx((61.2, 71.2))


def test_seeded_and_independent_streams() -> None:
    def trace(connection: int = 0, **kw: Any) -> list[float]:
        s = sched(connection, **{"delay_s": 0.01, "jitter_s": 0.02, "loss": 0.05, **kw})
        return feed(s, [k * 0.01 for k in range(500)])

    assert trace(seed=1) == trace(seed=1)
    assert trace(seed=1) != trace(seed=2)
    assert trace(seed=1) != trace(seed=1, robot_id=1)
    assert trace(0, seed=1) != trace(1, seed=1)
    imp = Impairment(jitter_s=0.01)
    up, down = imp.schedule(0, "up"), imp.schedule(0, "down")
    assert feed(up, [0.0, 1.0]) != feed(down, [0.0, 1.0])


@pytest.mark.parametrize(
    ("kw", "field"),
    [
        ({"delay_s": -0.1}, "delay_s"),
        ({"jitter_s": float("nan")}, "jitter_s"),
        ({"loss": 1.0}, "loss"),
        ({"rto_s": 0.0}, "rto_s"),
        ({"mss_bytes": 0}, "mss_bytes"),
        ({"cut_after_s": -1.0}, "cut_after_s"),
        ({"outages": ((1.0, 0.0),)}, "outages[0]"),
        ({"outages": ((0.0, 1.0), (-1.0, 1.0))}, "outages[1]"),
    ],
)
def test_impairment_ranges(kw: dict[str, Any], field: str) -> None:
    with pytest.raises(ImpairmentError) as info:
        Impairment(**kw)
    assert info.value.field == field and str(info.value).startswith(f"{field}: expected")
    assert isinstance(info.value, ValueError)


# --------------------------------------------------------------------------------------- the proxy, loopback


class Upstream:
    """A loopback server on a thread: echoes what it reads (``echo``), notes when each connection came and
    what it read when, and answers the end of the stream with ``bye``."""

    def __init__(self, echo: bool = True) -> None:
        self.echo = echo
        self.accepted_s: list[float] = []
        self.reads: list[tuple[float, bytes]] = []
        self.eof_s: float | None = None
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.sock.settimeout(5.0)
        self.port = self.sock.getsockname()[1]
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        with contextlib.suppress(OSError):
            conn, _ = self.sock.accept()
            self.accepted_s.append(time.time())
            with conn:
                conn.settimeout(5.0)
                while data := conn.recv(65536):
                    self.reads.append((time.time(), data))
                    if self.echo:
                        conn.sendall(data)
                self.eof_s = time.time()
                conn.sendall(b"bye")

    def close(self) -> None:
        self.sock.close()
        self.thread.join(5.0)


@contextlib.contextmanager
def proxied(imp: Impairment, echo: bool = True) -> Iterator[tuple[NetProxy, Upstream]]:
    up = Upstream(echo)
    with NetProxy(0, "127.0.0.1", up.port, imp.schedule) as proxy:
        yield proxy, up
    up.close()


def client(proxy: NetProxy) -> socket.socket:
    c = socket.create_connection(("127.0.0.1", proxy.port), timeout=5.0)
    c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return c


def read_all(c: socket.socket) -> bytes:
    out = b""
    while chunk := c.recv(65536):
        out += chunk
    return out


def test_bytes_arrive_intact_and_in_order_both_ways() -> None:
    imp = Impairment(delay_s=0.002, jitter_s=0.004, loss=0.05, rto_s=0.01, seed=4)
    rng = random.Random(1)
    sent = b"".join(rng.randbytes(rng.randrange(1, 3000)) for _ in range(300))
    with proxied(imp) as (proxy, _up), client(proxy) as c:
        for k in range(0, len(sent), 4000):
            c.sendall(sent[k : k + 4000])
            time.sleep(0.001)
        c.shutdown(socket.SHUT_WR)
        back = read_all(c)  # the echo, then "bye" once the end of the stream went through
        time.sleep(0.05)
        stats = proxy.stats()
    assert back == sent + b"bye"
    assert stats["up"]["bytes"] == stats["down"]["bytes"] - 3 == len(sent)
    assert stats["up"]["held_by_loss"] > 0 and stats["down"]["held_by_loss"] > 0
    assert stats["connections"] == {**stats["connections"], "accepted": 1, "closed": 1, "open": 0}


def test_every_chunk_is_delayed_by_at_least_the_delay() -> None:
    delay = 0.06
    sent = []
    with proxied(Impairment(delay_s=delay), echo=False) as (_proxy, up), client(_proxy) as c:
        for k in range(5):
            sent.append(time.time())
            c.sendall(b"%d" % k)
            time.sleep(0.1)  # one chunk at a time
    assert [d for _, d in up.reads] == [b"0", b"1", b"2", b"3", b"4"]
    for sent_s, (got_s, _) in zip(sent, up.reads, strict=True):
        assert delay <= got_s - sent_s < delay + 0.03


def test_an_outage_holds_the_data_and_delivers_it_after() -> None:
    imp = Impairment(outages=((0.2, 0.3),), rto_s=0.05)
    with proxied(imp, echo=False) as (proxy, up), client(proxy) as c:
        time.sleep(0.05)
        t0 = time.time()
        proxy.set_start(t0)  # the connection is already open: it gets the outage too
        c.sendall(b"before")
        time.sleep(0.25)
        c.sendall(b"during")  # at 0.25 s: retransmitted at 0.30, 0.40, 0.60 s
        time.sleep(0.5)
        stats = proxy.stats()
    assert up.reads[0][1] == b"before" and up.reads[0][0] - t0 < 0.05
    assert up.reads[1][1] == b"during" and 0.55 <= up.reads[1][0] - t0 < 0.65
    assert stats["up"]["held_by_outage"] == 1 and stats["up"]["retransmissions"] == 3


def test_a_connection_in_an_outage_is_connected_after_it_and_a_long_one_is_cut() -> None:
    imp = Impairment(outages=((0.0, 0.15), (0.5, 2.0)), cut_after_s=0.2)
    with proxied(imp) as (proxy, up):
        t0 = time.time()
        proxy.control({"start_at": t0})
        with client(proxy) as c:  # in the first outage
            c.sendall(b"hello")
            echoed = c.recv(5)
            try:  # the second outage lasts longer than cut_after_s: reset 0.2 s into it
                echoed += read_all(c)
            except ConnectionResetError:
                echoed += b"<reset>"
            cut_s = time.time() - t0
        stats = proxy.stats()
    assert up.accepted_s[0] - t0 >= 0.15  # not before the first outage was over
    assert echoed == b"hello<reset>" and 0.7 <= cut_s < 0.8
    assert stats["connections"]["cut"] == 1 and stats["connections"]["deferred"] == 1
    assert stats["connections"]["open"] == 0 and stats["per_connection"][0]["cut"]


def test_the_end_of_the_stream_goes_through_the_schedule_too() -> None:
    with proxied(Impairment(delay_s=0.1), echo=False) as (proxy, up), client(proxy) as c:
        time.sleep(0.02)
        t0 = time.time()
        c.shutdown(socket.SHUT_WR)
        tail = read_all(c)  # the server's "bye" after it saw the end: 0.1 s each way
        done_s = time.time() - t0
    assert up.eof_s is not None and 0.1 <= up.eof_s - t0 < 0.15
    assert tail == b"bye" and 0.2 <= done_s < 0.3


def test_an_unreachable_upstream_closes_the_client() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        dead = s.getsockname()[1]  # bound, not listening: refused
        with NetProxy(0, "127.0.0.1", dead, Impairment().schedule) as proxy:
            try:  # (the reset may come before the client's connect returns)
                with client(proxy) as c:
                    got = read_all(c)
            except ConnectionResetError:
                got = b""
            time.sleep(0.05)
            stats = proxy.stats()
    assert got == b"" and stats["connections"]["upstream_failed"] == 1


def test_control_commands() -> None:
    proxy = NetProxy(0, "127.0.0.1", 1, Impairment(outages=((5.0, 1.0),)).schedule, clock=lambda: 1000.0)
    reply = proxy.control({"start_at": 990.0, "status": True})
    assert reply["start_unix_s"] == 990.0 and reply["connections"]["open"] == 0
    proxy.control({"outage_s": 2.5})
    assert proxy.extra_outages == [(1000.0, 2.5)]
    for bad in ({"start_at": "soon"}, {"outage_s": -1}, {"reboot": True}):
        with pytest.raises(ValueError):
            proxy.control(bad)
    proxy.close()


# --------------------------------------------------------------------------------------- the command line


@pytest.mark.parametrize(
    ("args", "flag"),
    [
        (["--listen", "127.0.0.1", "--upstream", "127.0.0.1:7447"], "--listen"),
        (["--listen", "127.0.0.1:0", "--upstream", "127.0.0.1:0"], "--upstream"),
        (["--listen", "127.0.0.1:0", "--upstream", "127.0.0.1:1", "--loss", "1.5"], "--loss"),
        (["--listen", "127.0.0.1:0", "--upstream", "127.0.0.1:1", "--jitter", "inf"], "--jitter"),
        (["--listen", "127.0.0.1:0", "--upstream", "127.0.0.1:1", "--outage", "5"], "--outage"),
        (["--listen", "127.0.0.1:0", "--upstream", "127.0.0.1:1", "--outage", "5:0"], "--outage"),
        (["--listen", "127.0.0.1:0", "--upstream", "127.0.0.1:1", "--seed", "-1"], "--seed"),
        (["--listen", "127.0.0.1:0", "--upstream", "127.0.0.1:1", "--start-at", "x"], "--start-at"),
        (
            ["--listen", "127.0.0.1:0", "--upstream", "127.0.0.1:1", "--stats-json", "/nonexistent/s.json"],
            "--stats-json",
        ),
    ],
)
def test_bad_flags_are_one_line_naming_the_flag(
    args: list[str], flag: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as info:
        sys.exit(cli.main(["netproxy", *args]))
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and flag in err and "Traceback" not in err


def test_a_taken_port_is_one_line_and_exit_1(capsys: pytest.CaptureFixture[str]) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        code = cli.main(["netproxy", "--listen", f"127.0.0.1:{port}", "--upstream", "127.0.0.1:1"])
    assert code == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"--listen 127.0.0.1:{port}" in err


def test_the_command_forwards_and_writes_its_counters_on_sigterm(tmp_path: Path) -> None:
    stats_path, control = tmp_path / "proxy.json", tmp_path / "proxy.sock"
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen()
        up_port = server.getsockname()[1]
        argv = [sys.executable, "-m", "hil_mock.cli", "netproxy", "--listen", "127.0.0.1:0"]
        argv += ["--upstream", f"tcp/127.0.0.1:{up_port}", "--delay", "0.01", "--outage", "100:1"]
        argv += ["--id", "3", "--stats-json", str(stats_path), "--control", str(control)]
        env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parent.parent)}
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        try:
            assert proc.stdout is not None
            line = proc.stdout.readline().strip()
            assert line.startswith("tcp/127.0.0.1:")
            start = time.time()
            reply = send_control(str(control), {"start_at": start})
            assert reply["ok"] and reply["start_unix_s"] == start
            with socket.create_connection(("127.0.0.1", int(line.rsplit(":", 1)[1])), timeout=5) as c:
                conn, _ = server.accept()
                with conn:
                    conn.settimeout(5)
                    c.sendall(b"ping")
                    assert conn.recv(16) == b"ping"
                    status = send_control(str(control), {"status": True})
                    assert status["up"]["bytes"] == 4 and status["connections"]["open"] == 1
                    assert not send_control(str(control), {"reboot": True})["ok"]
                    proc.send_signal(signal.SIGTERM)
                    assert proc.wait(timeout=5) == 0
        finally:
            proc.kill()
            proc.wait()
    assert proc.stderr is not None and proc.stderr.read() == ""
    stats = json.loads(stats_path.read_text())
    assert stats["up"]["bytes"] == 4 and stats["connections"]["accepted"] == 1
    assert stats["start_unix_s"] == start
    assert stats["impairment"]["delay_s"] == 0.01 and stats["impairment"]["outages"] == [[100.0, 1.0]]
    assert stats["impairment"]["robot_id"] == 3
    assert not control.exists()


# -- the best-effort (UDP) link ---------------------------------------------------------------------------


def test_a_datagram_is_lost_or_forwarded_after_its_latency_and_never_overtakes() -> None:
    s = DatagramSchedule(Impairment(delay_s=0.02, jitter_s=0.02, loss=0.1, seed=3), "k")
    got = [s.forward_at(k * 0.01, 150) for k in range(2000)]
    kept = [(k * 0.01, at) for k, at in enumerate(got) if at is not None]
    assert all(0.02 <= at - t < 0.04 for t, at in kept)  # at 100 Hz the queue adds nothing beyond the jitter
    assert 0.07 < s.stats.lost_by_loss / 2000 < 0.13 and s.stats.forwarded == len(kept)
    assert all(a[1] <= b[1] for a, b in itertools.pairwise(kept))  # a queue: no reordering
    burst = DatagramSchedule(Impairment(delay_s=0.0, jitter_s=0.02, seed=1), "b")
    ats = [burst.forward_at(0.0, 10) for _ in range(50)]
    assert ats == sorted(ats)  # type: ignore[type-var]
    again = DatagramSchedule(Impairment(delay_s=0.02, jitter_s=0.02, loss=0.1, seed=3), "k")
    assert [again.forward_at(k * 0.01, 150) for k in range(2000)] == got  # seeded


def test_an_outage_loses_what_would_be_in_the_network_and_nothing_after_it() -> None:
    s = DatagramSchedule(Impairment(delay_s=0.01, outages=((1.0, 0.5),)), "k")
    assert s.forward_at(1.2, 10) is not None  # outages count from the start only
    s.set_start(100.0)
    assert s.forward_at(100.985, 10) is not None  # arrives at 100.995, before it
    assert s.forward_at(100.995, 10) is None  # would arrive at 101.005: in the outage
    assert s.forward_at(101.3, 10) is None
    assert s.forward_at(101.5, 10) == pytest.approx(101.51)  # at once after it: no retransmission backlog
    assert s.stats.lost_by_outage == 2


def test_the_udp_link_relays_both_ways_through_the_proxy_thread() -> None:
    server = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    server.bind(("127.0.0.1", 0))
    server.settimeout(2.0)
    proxy = NetProxy(0, "127.0.0.1", 1, Impairment(delay_s=0.01).schedule)
    proxy.start()
    link = DatagramLink(proxy, Impairment(delay_s=0.01), server.getsockname())
    th = threading.Thread(target=proxy.run, daemon=True)
    th.start()
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    client.settimeout(2.0)
    try:
        t0 = time.monotonic()
        client.sendto(b"state", ("127.0.0.1", link.port))
        data, back = server.recvfrom(100)
        assert data == b"state" and time.monotonic() - t0 >= 0.01
        server.sendto(b"reply", back)
        assert client.recvfrom(100)[0] == b"reply"
        proxy.add_outage(time.time(), 0.3)
        client.sendto(b"lost", ("127.0.0.1", link.port))
        time.sleep(0.35)
        client.sendto(b"after", ("127.0.0.1", link.port))
        assert server.recvfrom(100)[0] == b"after"
        st = proxy.stats()["udp"][0]
        assert st["up"]["forwarded"] == 2 and st["up"]["lost_by_outage"] == 1 and st["down"]["forwarded"] == 1
    finally:
        proxy.close()
        th.join(2.0)
        client.close()
        server.close()
