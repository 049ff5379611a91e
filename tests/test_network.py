"""Neighbour-exchange impairment: delay, jitter, loss; seeded; newest-wins holding."""

from __future__ import annotations

import pytest

from hil_mock.network import Network
from onboard.core.config import NetworkConfig, Outage

EDGES = ((0, 1), (0, 2), (1, 3), (2, 3))


def run(net: Network[int], n: int, dt: float, sender: int = 0) -> list[tuple[int, float]]:
    """Send n messages at dt spacing, deliver at every send instant; return (seq, age) seen by receiver 1."""
    seen = []
    for k in range(n):
        t = k * dt
        net.send(t, sender, k)
        net.deliver(t)
        d = net.latest(1, sender)
        seen.append((d.seq, t - d.sent_s) if d else (0, -1.0))
    return seen


def test_ideal_network_delivers_at_once() -> None:
    net: Network[str] = Network(EDGES)
    net.send(1.0, 0, "hello")
    got = net.latest(1, 0)
    assert got is not None and got.message == "hello" and got.sent_s == got.arrived_s == 1.0
    assert net.latest(2, 0) is not None and net.latest(3, 0) is None  # 3 does not read 0
    assert net.latest(3, 1) is None


def test_fixed_delay() -> None:
    net: Network[int] = Network(EDGES, delay_s=0.05)
    net.send(0.0, 0, 7)
    net.deliver(0.049)
    assert net.latest(1, 0) is None
    net.deliver(0.05)
    got = net.latest(1, 0)
    assert got is not None and got.message == 7 and got.arrived_s == pytest.approx(0.05)
    # in steady state the held message is always exactly the delay old (sent every 10 ms)
    net2: Network[int] = Network(EDGES, delay_s=0.05)
    ages = [age for _, age in run(net2, 200, 0.01)[10:]]
    assert min(ages) == pytest.approx(0.05) and max(ages) == pytest.approx(0.05)


def test_loss_ratio_matches_configuration() -> None:
    net: Network[int] = Network(EDGES, loss=0.1, seed=5)
    for k in range(20000):
        net.send(k * 0.01, 0, k)
        net.send(k * 0.01, 1, k)
    for link in ((0, 1), (0, 2), (1, 3)):
        st = net.stats[link]
        assert st.sent == 20000
        assert st.loss_ratio == pytest.approx(0.1, abs=0.01)
    assert net.stats[(0, 1)].lost != net.stats[(0, 2)].lost  # independent streams per link


def test_jitter_statistics_and_newest_wins() -> None:
    delay, jitter = 0.02, 0.03
    net: Network[int] = Network(EDGES, delay_s=delay, jitter_s=jitter, seed=1)
    dt = 0.005  # faster than the jitter: messages get reordered
    latest_seq = 0
    for k in range(20000):
        t = k * dt
        net.send(t, 0, k)
        net.deliver(t)
        d = net.latest(1, 0)
        if d is not None:
            assert d.seq >= latest_seq  # never goes back to an older message
            latest_seq = d.seq
            assert d.message == d.seq - 1
    net.deliver(1e9)
    st = net.stats[(0, 1)]
    assert st.stale_dropped > 0  # reordering happened and was handled
    assert st.delivered + st.stale_dropped == st.sent
    # the mean latency over everything delivered in order is biased low by dropping stale ones; check the
    # distribution on a slow link where no reordering happens instead
    slow: Network[int] = Network(EDGES, delay_s=delay, jitter_s=jitter, seed=2)
    for k in range(5000):
        slow.send(k * 0.1, 0, k)
    slow.deliver(1e9)
    st = slow.stats[(0, 1)]
    assert st.stale_dropped == 0
    assert st.mean_latency_s == pytest.approx(delay + jitter / 2, abs=0.001)


def test_latency_bounds() -> None:
    net: Network[int] = Network(EDGES, delay_s=0.01, jitter_s=0.02, seed=3)
    for k in range(2000):
        net.send(k * 1.0, 0, k)
    latencies = [item[0] - item[5] for item in net._queue]
    assert min(latencies) >= 0.01 and max(latencies) < 0.03
    assert max(latencies) - min(latencies) > 0.018


def test_seeded_and_reproducible() -> None:
    def trace(seed: int) -> list[tuple[int, float]]:
        return run(Network(EDGES, delay_s=0.01, jitter_s=0.02, loss=0.2, seed=seed), 500, 0.01)

    assert trace(1) == trace(1)
    assert trace(1) != trace(2)


def test_from_config_and_validation() -> None:
    cfg = NetworkConfig(delay_s=0.01, jitter_s=0.002, loss=0.05, seed=9)
    net: Network[int] = Network.from_config(EDGES, cfg)
    assert (net.delay_s, net.jitter_s, net.loss, net.seed) == (0.01, 0.002, 0.05, 9)
    with pytest.raises(ValueError):
        Network(EDGES, loss=1.0)
    with pytest.raises(ValueError):
        Network(EDGES, delay_s=-0.1)


def test_prime_gives_initial_values_without_traffic() -> None:
    net: Network[str] = Network(EDGES, delay_s=0.1)
    net.prime(0, "initial")
    got = net.latest(1, 0)
    assert got is not None and got.message == "initial" and got.seq == 0
    assert net.stats[(0, 1)].sent == 0
    net.send(0.0, 0, "first")
    net.deliver(0.05)
    assert net.latest(1, 0).message == "initial"  # type: ignore[union-attr]
    net.deliver(0.1)
    assert net.latest(1, 0).message == "first"  # type: ignore[union-attr]


def test_an_outage_loses_everything_from_and_to_the_robot() -> None:
    # robot 1 is cut off in [1, 2) s: 0 -> 1 and 1 -> 3 carry nothing sent in it; 0 -> 2 is untouched
    net: Network[int] = Network(EDGES, outages=(Outage(robot_id=1, at_s=1.0, duration_s=1.0),))
    got: dict[tuple[int, int], list[int]] = {(0, 1): [], (0, 2): [], (1, 3): []}
    for k in range(300):
        t = k * 0.01
        net.send(t, 0, k)
        net.send(t, 1, k)
        for src, dst in got:
            d = net.latest(dst, src)
            if d is not None:
                got[(src, dst)].append(d.message)
    assert got[(0, 2)] == list(range(300))
    for link in ((0, 1), (1, 3)):
        assert got[link] == [*range(100), *[99] * 100, *range(200, 300)]  # held the last one before
        st = net.stats[link]
        assert st.lost == st.outage_lost == 100 and st.delivered == 200
    assert net.stats[(0, 2)].lost == 0
    assert net.cut_off(1, 1.0) and net.cut_off(1, 1.999)
    assert not net.cut_off(1, 2.0) and not net.cut_off(0, 1.5)


def test_a_message_arriving_in_an_outage_is_lost() -> None:
    # 50 ms delay: sent at 0.96 s, it would arrive at 1.01 s, inside robot 1's outage [1, 2) s
    net: Network[int] = Network(EDGES, delay_s=0.05, outages=(Outage(robot_id=1, at_s=1.0, duration_s=1.0),))
    net.send(0.96, 0, 1)
    for k, t in enumerate((1.0, 1.5, 1.999)):  # sent in the outage: lost at once
        net.send(t, 0, 2 + k)
    net.send(2.0, 0, 5)  # sent at the outage's end, arrives at 2.05
    net.deliver(3.0)
    got = net.latest(1, 0)
    assert got is not None and got.message == 5
    st = net.stats[(0, 1)]
    assert (st.sent, st.lost, st.outage_lost, st.delivered) == (5, 4, 4, 1)
    assert net.latest(2, 0) is not None and net.latest(2, 0).message == 5  # type: ignore[union-attr]
    assert net.stats[(0, 2)].lost == 0


def test_outages_from_config() -> None:
    cfg = NetworkConfig(outages=(Outage(robot_id=2, at_s=0.5, duration_s=0.25),))
    net: Network[int] = Network.from_config(EDGES, cfg)
    assert net.cut_off(2, 0.6) and not net.cut_off(2, 0.75)
    with pytest.raises(ValueError):
        Network(EDGES, outages=(Outage(robot_id=2, at_s=-1.0, duration_s=1.0),))
