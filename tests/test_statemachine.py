import pytest

from onboard.core.model import WheelTorques
from onboard.core.statemachine import StartRefused, State, StateMachine, Transition

T = WheelTorques(0.5, 0.5, -0.5, -0.5)


def ready_sm(log: list[Transition] | None = None) -> StateMachine:
    sm = StateMachine(on_transition=None if log is None else log.append)
    sm.booted(0.0)
    sm.hello(True, "protocol 1", 1.0)
    sm.calibrated("bias 0.01 rad/s", 2.0)
    assert sm.state is State.READY
    return sm


def running_sm() -> StateMachine:
    sm = ready_sm()
    assert sm.start_command(10.0, now_unix_s=3.0)
    sm.tick(10.0, None)
    assert sm.state is State.RUNNING
    return sm


def test_happy_path_and_every_transition_has_a_cause() -> None:
    log: list[Transition] = []
    sm = ready_sm(log)
    sm.start_command(10.0, 3.0)
    assert sm.tick(9.99, None) is None and sm.state is State.READY
    assert sm.t_s(9.5) == pytest.approx(-0.5)
    tr = sm.tick(10.001, None)
    assert tr is not None and tr.dst is State.RUNNING and "start time" in tr.cause
    sm.stop_command("operator", 20.0)
    assert sm.state is State.STOPPING
    sm.halted("zero torque sent, disarmed", 20.1)
    assert sm.state is State.STOPPED
    assert [(t.src, t.dst) for t in log] == [
        (State.BOOT, State.LINK),
        (State.LINK, State.CALIBRATE),
        (State.CALIBRATE, State.READY),
        (State.READY, State.RUNNING),
        (State.RUNNING, State.STOPPING),
        (State.STOPPING, State.STOPPED),
    ]
    assert all(t.cause for t in log)
    assert log == sm.history


def test_waits_for_fresh_in_neighbours_at_start_time() -> None:
    sm = ready_sm()
    sm.start_command(10.0, 3.0)
    assert sm.tick(10.5, "in-neighbour 0: no valid state received yet") is None
    assert sm.state is State.READY
    assert sm.tick(10.6, None) is not None and sm.state is State.RUNNING
    assert sm.t_s(10.6) == pytest.approx(0.6)  # t = 0 stays the start command's time


def test_version_mismatch_latches_stopped() -> None:
    sm = StateMachine()
    sm.booted(0.0)
    sm.hello(False, "MCU protocol 2, ours 1", 1.0)
    assert sm.state is State.STOPPED and "version mismatch" in (sm.stop_cause or "")
    assert not sm.start_command(5.0, 2.0)
    sm.tick(6.0, None)
    assert sm.state is State.STOPPED


@pytest.mark.parametrize(
    "event",
    [
        lambda sm: sm.tick(11.0, "in-neighbour 0 stale: age 0.6 s > 0.5 s"),
        lambda sm: sm.link_lost("no telemetry for 0.2 s", 11.0),
        lambda sm: sm.estop("operator", 11.0),
        lambda sm: sm.stop_command("operator", 11.0),
        lambda sm: sm.fault("funnel breach", 11.0),
        lambda sm: sm.shutdown("SIGTERM", 11.0),
    ],
)
def test_running_stops_in_a_controlled_way(event) -> None:  # type: ignore[no-untyped-def]
    sm = running_sm()
    tr = event(sm)
    assert tr is not None and tr.dst is State.STOPPING and tr.cause
    assert sm.stop_cause == tr.cause
    assert sm.gate(T) == WheelTorques.zero()
    assert event(sm) is None  # a second cause does not re-enter
    sm.halted("disarmed", 12.0)
    assert sm.state is State.STOPPED


def test_link_lost_before_running_goes_back_to_link() -> None:
    sm = ready_sm()
    sm.link_lost("device closed", 5.0)
    assert sm.state is State.LINK
    sm.hello(True, "protocol 1", 6.0)
    assert sm.state is State.CALIBRATE


def test_stop_cancels_a_pending_start_and_estop_latches() -> None:
    sm = ready_sm()
    sm.start_command(10.0, 3.0)
    sm.stop_command("operator", 4.0)
    assert sm.start_at_unix_s is None
    sm.tick(11.0, None)
    assert sm.state is State.READY
    sm.estop("operator", 12.0)
    assert sm.state is State.STOPPED
    assert not sm.start_command(20.0, 13.0)


def test_shutdown_from_any_state() -> None:
    for n in range(4):
        sm = StateMachine()
        steps = [
            lambda m: m.booted(0.0),
            lambda m: m.hello(True, "", 0.0),
            lambda m: m.calibrated("", 0.0),
        ]
        for step in steps[:n]:
            step(sm)
        sm.shutdown("SIGTERM", 1.0)
        assert sm.state is State.STOPPING
        sm.halted("done", 1.1)
        assert sm.state is State.STOPPED


def test_never_torque_outside_running() -> None:
    sm = StateMachine()
    seen: dict[State, WheelTorques] = {}

    def probe() -> None:
        seen[sm.state] = sm.gate(T)
        assert sm.torque_allowed == (sm.state is State.RUNNING)

    probe()
    sm.booted(0.0)
    probe()
    sm.hello(True, "", 0.0)
    probe()
    sm.calibrated("", 0.0)
    probe()
    sm.start_command(1.0, 0.0)
    sm.tick(0.5, None)
    probe()
    sm.tick(1.0, None)
    probe()
    sm.fault("x", 2.0)
    probe()
    sm.halted("y", 2.0)
    probe()
    assert set(seen) == set(State)
    for state, tq in seen.items():
        assert tq == (T if state is State.RUNNING else WheelTorques.zero()), state


def test_start_is_refused_while_running() -> None:
    sm = running_sm()
    assert not sm.start_command(50.0, 12.0)
    assert sm.start_at_unix_s == 10.0


def test_a_start_in_the_past_or_too_far_ahead_is_refused() -> None:
    """Before: a start 30 s in the past half-started the fleet (t = 30 s at once) and one 10 years ahead armed
    every board indefinitely. Now neither is accepted, and a pending start is left as it was."""
    sm = ready_sm()
    with pytest.raises(StartRefused, match="in the past"):
        sm.start_command(3.0 - 30.0, 3.0)
    with pytest.raises(StartRefused, match="max_start_ahead_s"):
        sm.start_command(3.0 + 10 * 365 * 86400.0, 3.0)
    with pytest.raises(StartRefused):
        sm.start_command(float("nan"), 3.0)
    assert sm.start_at_unix_s is None
    assert sm.start_command(3.0 + 60.0, 3.0)  # the bound is inclusive
    with pytest.raises(StartRefused):
        sm.start_command(2.0, 3.0)
    assert sm.start_at_unix_s == 63.0


def test_the_board_is_armed_only_when_running_is_imminent() -> None:
    sm = ready_sm()
    assert not sm.arm_wanted(3.0, 0.5)
    sm.start_command(40.0, 3.0)
    assert not sm.arm_wanted(3.0, 0.5) and not sm.arm_wanted(39.4, 0.5)
    assert sm.arm_wanted(39.5, 0.5)
    sm.tick(40.0, None)
    assert sm.state is State.RUNNING and sm.arm_wanted(41.0, 0.5)
    sm.stop_command("op", 42.0)
    assert not sm.arm_wanted(42.0, 0.5)


def test_a_start_missed_by_more_than_the_grace_is_cancelled_and_reported() -> None:
    log: list[Transition] = []
    sm = ready_sm(log)
    sm.start_grace_s = 0.5
    sm.start_command(10.0, 3.0)
    assert sm.tick(10.4, "in-neighbour 0 is READY") is None
    tr = sm.tick(10.6, "in-neighbour 0 is READY")
    assert tr is not None and tr.missed_start and "start missed" in tr.cause and "READY" in tr.cause
    assert sm.state is State.READY and sm.start_at_unix_s is None
    assert sm.tick(11.0, None) is None and sm.state is State.READY  # no late start without a new command


def test_a_refused_config_latches_stopped_and_never_runs() -> None:
    sm = ready_sm()
    sm.start_command(10.0, 3.0)
    tr = sm.mcu_refused("Config out of range", 4.0)
    assert tr is not None and tr.dst is State.STOPPED and sm.start_at_unix_s is None
    assert not sm.start_command(20.0, 5.0)
    sm.tick(20.0, None)
    assert sm.state is State.STOPPED


def test_commanded_stops_are_marked_and_own_stops_are_not() -> None:
    for event, commanded in (
        (lambda m: m.stop_command("op", 12.0), True),
        (lambda m: m.estop("op", 12.0), True),
        (lambda m: m.fleet_halt("robot 2: link lost", 12.0), True),
        (lambda m: m.finished("duration reached", 12.0), True),
        (lambda m: m.fault("funnel breach", 12.0), False),
        (lambda m: m.link_lost("unplugged", 12.0), False),
        (lambda m: m.shutdown("SIGTERM", 12.0), False),
        (lambda m: m.tick(12.0, "in-neighbour 0 stale"), False),
    ):
        sm = running_sm()
        tr = event(sm)
        assert tr is not None and tr.dst is State.STOPPING and tr.commanded is commanded, tr


def test_a_fleet_halt_cancels_a_pending_start() -> None:
    sm = ready_sm()
    sm.start_command(10.0, 3.0)
    assert sm.fleet_halt("robot 3: start missed", 4.0) is None
    assert sm.start_at_unix_s is None and sm.state is State.READY


def _stopped(stop: str) -> StateMachine:
    sm = running_sm()
    {
        "stop": lambda: sm.stop_command("operator", 11.0),
        "finished": lambda: sm.finished("duration reached", 11.0),
        "fleet_halt": lambda: sm.fleet_halt("robot 2: funnel breach", 11.0),
        "neighbour": lambda: sm.tick(11.0, "in-neighbour 0: stale for 0.6 s"),
        "link": lambda: sm.link_lost("no telemetry for 0.3 s", 11.0),
        "estop": lambda: sm.estop("operator", 11.0),
        "fault": lambda: sm.fault("funnel breach", 11.0),
        "shutdown": lambda: sm.shutdown("SIGTERM", 11.0),
    }[stop]()
    assert sm.state is State.STOPPING
    sm.halted("zero torque sent, disarmed", 11.1)
    assert sm.state is State.STOPPED
    return sm


@pytest.mark.parametrize("stop", ["stop", "finished", "fleet_halt", "neighbour"])
def test_a_clearable_stop_runs_again_on_a_new_start(stop: str) -> None:
    sm = _stopped(stop)
    assert not sm.latched and sm.stop_cause
    assert sm.start_command(20.0, 15.0)
    assert sm.state is State.READY and sm.stop_cause is None and sm.restarts == 1
    assert "restart" in sm.history[-1].cause and sm.history[-1].src is State.STOPPED
    assert not sm.torque_allowed and sm.gate(T) == WheelTorques.zero()
    assert sm.tick(19.9, None) is None and sm.state is State.READY
    assert sm.tick(20.0, None) is not None and sm.state is State.RUNNING
    assert sm.t_s(21.0) == pytest.approx(1.0)  # t = 0 is the new start


def test_a_restart_after_a_lost_link_goes_through_the_handshake_again() -> None:
    sm = _stopped("link")
    assert not sm.latched and sm.relink
    assert sm.start_command(20.0, 15.0)
    assert sm.state is State.LINK  # the MCU may have reset: hello, Config and calibration again
    assert sm.tick(20.0, None) is None and sm.state is State.LINK
    sm.hello(True, "protocol 1", 16.0)
    assert not sm.relink
    sm.calibrated("bias", 18.0)
    assert sm.state is State.READY and sm.start_at_unix_s == 20.0
    assert sm.tick(20.0, None) is not None and sm.state is State.RUNNING


def test_a_link_lost_while_stopped_makes_the_restart_relink() -> None:
    sm = _stopped("stop")
    sm.link_lost("MCU reset", 12.0)
    assert sm.state is State.STOPPED
    assert sm.start_command(20.0, 15.0) and sm.state is State.LINK


@pytest.mark.parametrize("stop", ["estop", "fault", "shutdown"])
def test_estop_own_faults_and_shutdown_stay_latched(stop: str) -> None:
    sm = _stopped(stop)
    assert sm.latched
    assert not sm.start_command(20.0, 15.0)
    assert sm.state is State.STOPPED and sm.start_at_unix_s == 10.0 and sm.restarts == 0  # unchanged


def test_an_estop_after_a_clearable_stop_latches_it() -> None:
    sm = _stopped("neighbour")
    sm.estop("operator", 12.0)
    assert sm.latched and not sm.start_command(20.0, 15.0) and sm.state is State.STOPPED


def test_a_restart_start_time_is_checked_like_any_start() -> None:
    sm = _stopped("stop")
    with pytest.raises(StartRefused):
        sm.start_command(14.0, 15.0)
    assert sm.state is State.STOPPED and sm.restarts == 0


def test_no_restart_while_stopping() -> None:
    sm = running_sm()
    sm.stop_command("operator", 11.0)
    assert sm.state is State.STOPPING
    assert not sm.start_command(20.0, 11.05)
    assert sm.state is State.STOPPING and sm.start_at_unix_s == 10.0
