import pytest

from onboard.core.model import RobotState
from onboard.core.neighbours import NeighbourCache, NeighbourState

S = RobotState(0.0, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0)


def msg(rid: int, seq: int, sent_s: float) -> NeighbourState:
    return NeighbourState(rid, seq, int(sent_s * 1e9), S, 4)


def test_keeps_only_in_neighbours_and_newest() -> None:
    c = NeighbourCache((0, 1), timeout_s=0.5)
    assert not c.accept(msg(2, 1, 100.0), now_mono_s=10.0)  # not an in-neighbour
    assert c.accept(msg(0, 5, 100.0), now_mono_s=10.0)
    assert not c.accept(msg(0, 5, 100.0), now_mono_s=10.0)  # duplicate
    assert not c.accept(msg(0, 4, 99.99), now_mono_s=10.0)  # older
    assert c.accept(msg(0, 0, 100.5), now_mono_s=10.5)  # restarted sender: seq 0 but later
    v = c.view(0, now_unix_s=100.6, now_mono_s=10.6)
    assert v is not None and v.seq == 0
    assert v.age_s == pytest.approx(0.1) and v.recv_age_s == pytest.approx(0.1)
    assert c.counters()[0]["old"] == 2 and c.counters()[0]["accepted"] == 2


def test_freshness_by_sender_age_reception_age_and_liveliness() -> None:
    c = NeighbourCache((0,), timeout_s=0.5)
    assert "no valid state" in (c.problem(0, 100.0, 10.0) or "")
    c.accept(msg(0, 1, 100.0), now_mono_s=10.0)
    assert c.problem(0, 100.4, 10.4) is None
    assert "stale: age" in (c.problem(0, 100.6, 10.1) or "")
    # the sender's clock is 5 s ahead: the sender age is negative, but reception age still times out
    c2 = NeighbourCache((0,), timeout_s=0.5)
    c2.accept(msg(0, 1, 100.3), now_mono_s=10.0)
    assert c2.problem(0, 100.0, 10.2) is None
    assert "last received" in (c2.problem(0, 100.1, 10.6) or "")
    c3 = NeighbourCache((0,), timeout_s=0.5)
    c3.accept(msg(0, 1, 105.0), now_mono_s=10.0)
    assert "clock skew" in (c3.problem(0, 100.0, 10.0) or "")
    c.set_alive(0, False)
    assert "liveliness" in (c.problem(0, 100.1, 10.1) or "")
    c.set_alive(0, True)
    assert c.problem(0, 100.1, 10.1) is None


def test_first_problem_and_fresh_views_and_rejects() -> None:
    c = NeighbourCache((1, 2), timeout_s=0.5)
    c.accept(msg(1, 1, 100.0), now_mono_s=10.0)
    assert "in-neighbour 2" in (c.first_problem(100.1, 10.1) or "")
    assert list(c.fresh_views(100.1, 10.1)) == [1]
    c.accept(msg(2, 1, 100.0), now_mono_s=10.0)
    assert c.first_problem(100.1, 10.1) is None
    c.reject(2, "id_mismatch")
    c.reject(2, "id_mismatch")
    c.reject(7, "version")  # unknown id: ignored
    assert c.counters()[2]["rejected"] == {"id_mismatch": 2}
    assert c.rejected_total() == 2


def test_bad_timeout() -> None:
    with pytest.raises(ValueError):
        NeighbourCache((1,), timeout_s=0)
