import pytest

from onboard.core.model import RobotState
from onboard.core.neighbours import NeighbourCache, NeighbourState, seq_newer

S = RobotState(0.0, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0)


def msg(rid: int, seq: int, sent_s: float, boot: int = 1) -> NeighbourState:
    return NeighbourState(rid, seq, int(sent_s * 1e9), S, 4, boot_id=boot)


def test_keeps_only_watched_robots_and_newest() -> None:
    c = NeighbourCache((0, 1), timeout_s=0.5)
    assert not c.accept(msg(2, 1, 100.0), 100.0, now_mono_s=10.0)  # not watched
    assert c.accept(msg(0, 5, 100.0), 100.0, now_mono_s=10.0)
    assert not c.accept(msg(0, 5, 100.0), 100.0, now_mono_s=10.0)  # duplicate
    assert not c.accept(msg(0, 4, 99.99), 100.0, now_mono_s=10.0)  # older
    assert c.accept(msg(0, 0, 100.4, boot=2), 100.4, now_mono_s=10.4)  # restarted sender: new boot, later
    v = c.view(0, now_unix_s=100.5, now_mono_s=10.5)
    assert v is not None and v.seq == 0
    assert v.age_s == pytest.approx(0.1) and v.recv_age_s == pytest.approx(0.1)
    cnt = c.counters()[0]
    assert cnt["old"] == 2 and cnt["accepted"] == 2 and cnt["reboots"] == 1


def test_seq_is_serial_number_arithmetic() -> None:
    assert seq_newer(1, 0) and not seq_newer(0, 1) and not seq_newer(5, 5)
    assert seq_newer(0, 0xFFFFFFFF)  # a wrap is a step forward
    assert not seq_newer(0x80000000, 0)  # half the circle away: not newer
    c = NeighbourCache((0,), timeout_s=0.5)
    assert c.accept(msg(0, 0xFFFFFFFE, 100.0), 100.0, 10.0)
    assert c.accept(msg(0, 0xFFFFFFFF, 100.01), 100.01, 10.01)
    assert c.accept(msg(0, 0, 100.02), 100.02, 10.02)  # the sender's counter wrapped: still its stream
    assert c.accept(msg(0, 1, 100.03), 100.03, 10.03)


def test_one_forged_state_from_the_future_cannot_lock_a_neighbour_out() -> None:
    """Before: a state with seq 0xFFFFFFFF and a sender time 1 h ahead was held, and every genuine state
    after it was "old" until the receiver restarted. Now it is rejected as clock skew and held never."""
    c = NeighbourCache((0,), timeout_s=0.5)
    assert c.accept(msg(0, 10, 100.0), 100.0, 10.0)
    assert not c.accept(msg(0, 0xFFFFFFFF, 3700.0), 100.0, 10.0)
    assert c.counters()[0]["rejected"] == {"clock_skew": 1}
    for k in range(1, 50):  # the genuine stream goes on being used
        assert c.accept(msg(0, 10 + k, 100.0 + 0.01 * k), 100.0 + 0.01 * k, 10.0 + 0.01 * k)
    assert c.problem(0, 100.5, 10.5) is None


def test_a_forged_seq_jump_locks_out_for_at_most_the_timeout_and_the_neighbour_is_stale_meanwhile() -> None:
    """A message that looks genuine (same boot, plausible time) with a seq far ahead: the genuine ones are old
    while it is held, but it expires on this host's clock after the timeout and the stream is used again."""
    c = NeighbourCache((0,), timeout_s=0.5)
    c.accept(msg(0, 10, 100.0), 100.0, 10.0)
    assert c.accept(msg(0, 10 + 0x7FFFFFFF, 100.01), 100.01, 10.01)
    t = 0.02
    while not c.accept(msg(0, 10 + int(t * 100), 100.0 + t), 100.0 + t, 10.0 + t):
        t += 0.01
        assert t < 1.0
    assert 0.5 < t <= 0.53, t  # locked out for the timeout, no longer
    assert c.view(0, 100.0 + t, 10.0 + t).seq == 10 + int(t * 100)  # type: ignore[union-attr]


def test_a_sender_restarted_after_its_clock_ran_ahead_is_used_again_at_once() -> None:
    """Before: a robot whose clock ran 60 s ahead, then restarted with the right time, was ignored for 50 s.
    Its states from 60 s ahead are never held now, so its first state after the restart is taken."""
    c = NeighbourCache((0,), timeout_s=0.5)
    for k in range(5):
        assert not c.accept(msg(0, 1000 + k, 160.0 + 0.01 * k, boot=7), 100.0 + 0.01 * k, 10.0 + 0.01 * k)
    assert c.counters()[0]["rejected"] == {"clock_skew": 5}
    assert c.accept(msg(0, 0, 100.1, boot=8), 100.1, 10.1)  # restarted, right clock: used at once
    assert c.problem(0, 100.11, 10.11) is None


def test_a_restarted_sender_whose_clock_stepped_back_is_used_within_the_timeout() -> None:
    c = NeighbourCache((0,), timeout_s=0.5)
    c.accept(msg(0, 500, 100.3, boot=1), 100.0, 10.0)  # its clock was 0.3 s ahead
    assert not c.accept(msg(0, 0, 100.05, boot=2), 100.05, 10.05)  # restarted, clock right: older time
    t = 0.06
    while not c.accept(msg(0, int(t * 100), 100.0 + t, boot=2), 100.0 + t, 10.0 + t):
        t += 0.01
    assert t <= 0.51, t


def test_late_states_are_counted_not_held() -> None:
    c = NeighbourCache((0,), timeout_s=0.5)
    assert not c.accept(msg(0, 1, 99.0), 100.0, 10.0)
    assert c.counters()[0]["late"] == 1 and c.view(0, 100.0, 10.0) is None
    assert "no valid state" in (c.problem(0, 100.0, 10.0) or "")


def test_freshness_by_sender_age_reception_age_and_liveliness() -> None:
    c = NeighbourCache((0,), timeout_s=0.5)
    assert "no valid state" in (c.problem(0, 100.0, 10.0) or "")
    c.accept(msg(0, 1, 100.0), 100.0, now_mono_s=10.0)
    assert c.problem(0, 100.4, 10.4) is None
    assert "stale: age" in (c.problem(0, 100.6, 10.1) or "")
    # the sender's clock is 0.3 s ahead: the sender age is negative, but reception age still times out
    c2 = NeighbourCache((0,), timeout_s=0.5)
    c2.accept(msg(0, 1, 100.3), 100.0, now_mono_s=10.0)
    assert c2.problem(0, 100.0, 10.2) is None
    assert "last received" in (c2.problem(0, 100.1, 10.6) or "")
    c3 = NeighbourCache((0,), timeout_s=0.5)
    c3.accept(msg(0, 1, 100.45), 100.0, now_mono_s=10.0)  # held, then the receiver's clock steps back
    assert "clock skew" in (c3.problem(0, 99.9, 10.0) or "")
    c4 = NeighbourCache((0,), timeout_s=0.5, kinds={0: "out-neighbour"})
    assert not c4.accept(msg(0, 1, 105.0), 100.0, 10.0)
    assert (c4.problem(0, 100.0, 10.0) or "").startswith("out-neighbour 0: no valid state received yet")
    assert "clock_skew: 1 rejected" in (c4.problem(0, 100.0, 10.0) or "")
    c.set_alive(0, False)
    assert "liveliness" in (c.problem(0, 100.1, 10.1) or "")
    c.set_alive(0, True)
    assert c.problem(0, 100.1, 10.1) is None


def test_first_problem_and_fresh_views_and_rejects() -> None:
    c = NeighbourCache((1, 2), timeout_s=0.5)
    c.accept(msg(1, 1, 100.0), 100.0, now_mono_s=10.0)
    assert "in-neighbour 2" in (c.first_problem(100.1, 10.1) or "")
    assert list(c.fresh_views(100.1, 10.1)) == [1]
    assert c.problem_of((1,), 100.1, 10.1) is None and list(c.fresh_views(100.1, 10.1, (2,))) == []
    c.accept(msg(2, 1, 100.0), 100.0, now_mono_s=10.0)
    assert c.first_problem(100.1, 10.1) is None
    c.reject(2, "id_mismatch")
    c.reject(2, "id_mismatch")
    c.reject(7, "version")  # unknown id: ignored
    assert c.counters()[2]["rejected"] == {"id_mismatch": 2}
    assert c.rejected_total() == 2


def test_bad_timeout() -> None:
    with pytest.raises(ValueError):
        NeighbourCache((1,), timeout_s=0)
