"""The motor board component (onboard/hardware) against the firmware's own session logic
(firmware_protocol.mcu), synchronously: a fake link that hands each message to the MCU state machine and its
replies straight back, and a clock the test moves."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pytest

from firmware_protocol import ACK_OUT_OF_RANGE, Ack, Arm, Config, Disarm, Hello, Message, TorqueCommand
from firmware_protocol.mcu import McuStateMachine
from onboard.core.model import RawSensorFrame, WheelTorques
from onboard.hardware import BoardEvent, BoardLimits, BoardState, MotorBoard
from onboard.hardware.motor_board import HELLO_PERIOD_S, READ_QUEUE, RETRY_S

LIMITS = BoardLimits(watchdog_ms=100, torque_limit_nm=2.0, telemetry_hz=200)


class SyncLink:
    """An MCU behind a wire that loses nothing (unless ``drop`` says so) and answers at once."""

    def __init__(
        self, on_message: Callable[[Message], None], on_connection: Callable[[bool, str], None]
    ) -> None:
        self.on_message = on_message
        self.on_connection = on_connection
        self.mcu = McuStateMachine(firmware_id=0xF00D, now_us=0)
        self.now_us = 0
        self.connected = False
        self.sent: list[Message] = []
        self.drop: Callable[[Message], bool] = lambda m: False

    def counters(self) -> dict[str, Any]:
        return {"frames_out": len(self.sent)}

    def poll(self) -> int:  # delivers on arrival: nothing waits for a poll
        return 0

    async def run(self) -> None:  # pragma: no cover - not used synchronously
        return None

    async def close(self) -> None:  # pragma: no cover
        return None

    def plug(self) -> None:
        self.connected = True
        self.on_connection(True, "test")

    def unplug(self) -> None:
        self.connected = False
        self.on_connection(False, "test")

    def send(self, msg: Message) -> bool:
        if not self.connected:
            return False
        self.sent.append(msg)
        if self.drop(msg):
            return True
        for r in self.mcu.on_message(msg, self.now_us):
            self.on_message(r)
        return True

    def telemetry(self, counts: tuple[int, int, int, int] = (0, 0, 0, 0)) -> None:
        t = self.mcu.telemetry(self.now_us, counts, (1, 2, 3), (0, 0, 16384))
        self.on_message(t)


class Rig:
    def __init__(self, limits: BoardLimits = LIMITS) -> None:
        self.t = 0.0
        self.events: list[BoardEvent] = []
        self.links: list[SyncLink] = []

        def factory(dev: str, baud: int, on_msg: Any, on_conn: Any) -> SyncLink:
            link = SyncLink(on_msg, on_conn)
            self.links.append(link)
            return link

        self.board = MotorBoard(
            "fake", 1_000_000, limits, link_factory=factory, clock=lambda: self.t, on_event=self.events.append
        )
        self.link = self.links[0]

    def step(self, dt: float = 0.01) -> None:
        self.t += dt
        self.link.now_us = int(self.t * 1e6)

    def kinds(self) -> list[str]:
        return [e.kind for e in self.events]

    def sent(self, cls: type) -> list[Message]:
        return [m for m in self.link.sent if isinstance(m, cls)]


def configured_rig() -> Rig:
    r = Rig()
    r.link.plug()
    r.board.configure(r.t)
    assert r.board.state is BoardState.INACTIVE
    return r


def test_configure_runs_the_hello_then_the_config_and_nothing_arms_by_itself() -> None:
    r = Rig()
    assert r.board.state is BoardState.DISCONNECTED and r.board.configure(r.t) is BoardState.DISCONNECTED
    r.link.plug()
    assert r.board.state is BoardState.HANDSHAKE
    r.board.configure(r.t)
    assert r.kinds() == ["link_up", "hello"] and r.board.state is BoardState.INACTIVE
    (cfg,) = r.sent(Config)
    assert (cfg.watchdog_ms, cfg.torque_limit_mnm, cfg.telemetry_hz) == (100, 2000, 200)  # type: ignore[attr-defined]
    assert r.board.configured and not r.board.armed and not r.sent(Arm)


def test_hello_is_repeated_until_answered_and_the_config_until_acknowledged() -> None:
    r = Rig()
    r.link.drop = lambda m: isinstance(m, Hello) and len(r.sent(Hello)) < 3
    r.link.plug()
    for _ in range(int(2 * HELLO_PERIOD_S / 0.01) + 1):
        r.board.configure(r.t)
        r.step()
    assert len(r.sent(Hello)) == 3 and r.board.configured
    r2 = Rig()
    r2.link.drop = lambda m: isinstance(m, Config) and len(r2.sent(Config)) < 2
    r2.link.plug()
    r2.board.configure(r2.t)
    assert r2.board.state is BoardState.CONFIGURING
    r2.step(RETRY_S / 2)
    r2.board.configure(r2.t)
    assert len(r2.sent(Config)) == 1  # not before the retry time
    r2.step(RETRY_S / 2)
    r2.board.configure(r2.t)
    assert len(r2.sent(Config)) == 2 and r2.board.configured


def test_a_refused_config_never_leads_to_arming() -> None:
    r = Rig()
    orig = r.link.mcu.on_message
    r.link.mcu.on_message = lambda m, t: (  # type: ignore[method-assign]
        [Ack(Config.TYPE, m.seq, ACK_OUT_OF_RANGE)] if isinstance(m, Config) else orig(m, t)
    )
    r.link.plug()
    r.board.configure(r.t)
    assert r.board.state is BoardState.REFUSED and r.kinds()[-1] == "refused"
    assert "out_of_range" in r.events[-1].detail
    for _ in range(50):
        r.step()
        assert not r.board.activate(r.t)
        r.board.configure(r.t)
    assert not r.sent(Arm) and not r.link.mcu.armed


@pytest.mark.parametrize("limits", [BoardLimits(100, 70.0, 200), BoardLimits(5000, 2.0, 200)])
def test_a_config_that_cannot_be_sent_or_is_out_of_spec_is_refused_here(limits: BoardLimits) -> None:
    r = Rig(limits)
    r.link.plug()
    r.board.configure(r.t)
    assert r.board.state is BoardState.REFUSED and not r.sent(Config) and not r.sent(Arm)


def test_a_version_mismatch_is_reported_and_holds() -> None:
    r = Rig()
    orig = r.link.mcu.on_message

    def old_firmware(m: Message, t: int) -> list[Message]:
        out = orig(m, t)
        return [Hello(1, 0xF00D, 0x1234) if isinstance(x, Hello) else x for x in out]

    r.link.mcu.on_message = old_firmware  # type: ignore[method-assign]
    r.link.plug()
    r.board.configure(r.t)
    assert r.board.state is BoardState.MISMATCH and r.kinds()[-1] == "mismatch"
    r.step(1.0)
    r.board.configure(r.t)
    assert not r.sent(Config) and not r.board.activate(r.t)


def test_activate_arms_with_retries_and_deactivate_disarms() -> None:
    r = configured_rig()
    r.link.drop = lambda m: isinstance(m, Arm) and len(r.sent(Arm)) == 1
    r.board.activate(r.t)
    r.link.telemetry()
    assert not r.board.armed
    r.step(RETRY_S)
    r.board.activate(r.t)
    r.link.telemetry()
    assert r.board.armed and r.board.state is BoardState.ACTIVE and len(r.sent(Arm)) == 2
    assert r.board.deactivate(r.t, at_once=True) is False  # sent; the status bit says so next frame
    r.link.telemetry()
    assert r.board.deactivate(r.t) and r.board.state is BoardState.INACTIVE and r.sent(Disarm)


def test_write_sends_the_torques_and_nothing_before_the_hello() -> None:
    r = Rig()
    r.link.plug()
    assert not r.board.write(r.t, WheelTorques(0.1, 0.1, -0.1, -0.1), enable=True)
    r.board.configure(r.t)
    assert r.board.write(r.t, WheelTorques(0.1, 0.2, -0.1, -0.2), enable=False)
    (cmd,) = r.sent(TorqueCommand)
    assert cmd.torque_mnm == (100, 200, -100, -200) and not cmd.enable  # type: ignore[attr-defined]


def test_read_gives_the_frames_since_the_last_read_and_counts_what_it_drops() -> None:
    r = configured_rig()
    for k in range(3):
        r.step(0.005)
        r.link.telemetry((k, k, k, k))
    frames = r.board.read(r.t)
    assert [f.encoder_counts for f in frames] == [(0, 0, 0, 0), (1, 1, 1, 1), (2, 2, 2, 2)]
    assert all(isinstance(f, RawSensorFrame) for f in frames) and r.board.read(r.t) == []
    for k in range(READ_QUEUE + 5):
        r.link.telemetry((k, 0, 0, 0))
    frames = r.board.read(r.t)
    assert len(frames) == READ_QUEUE and frames[0].encoder_counts[0] == 5 and r.board.frames_dropped == 5
    assert r.board.telemetry_age_s(r.t + 0.1) == pytest.approx(0.1)


def test_a_board_reset_is_reported_and_the_handshake_starts_again() -> None:
    r = configured_rig()
    r.board.activate(r.t)
    r.link.telemetry()
    assert r.board.armed
    r.link.mcu = McuStateMachine(firmware_id=0xF00D, now_us=r.link.now_us)  # reset: the handshake is gone
    r.link.telemetry()
    assert r.kinds()[-1] == "reset" and r.board.state is BoardState.HANDSHAKE and not r.board.armed
    assert not r.board.activate(r.t)
    r.step(HELLO_PERIOD_S)
    r.board.configure(r.t)
    assert r.board.configured and r.kinds()[-1] == "hello"


def test_restart_does_the_handshake_and_the_config_again() -> None:
    r = configured_rig()
    r.board.restart()
    assert r.board.state is BoardState.HANDSHAKE and r.board.hello is None
    r.step(0.01)
    r.board.configure(r.t)
    assert r.board.configured and len(r.sent(Hello)) == 2 and len(r.sent(Config)) == 2
    r.link.unplug()
    r.board.restart()  # nothing to talk to: stays disconnected
    assert r.board.state is BoardState.DISCONNECTED


def test_unplug_forgets_everything_and_a_fault_report_is_an_event() -> None:
    r = configured_rig()
    r.board.activate(r.t)
    r.link.telemetry()
    r.step(0.2)  # no command for 200 ms > the 100 ms watchdog
    tick = r.link.mcu.tick(r.link.now_us)
    assert tick.fault_report is not None
    r.link.on_message(tick.fault_report)
    assert r.kinds()[-1] == "fault" and "watchdog" in r.events[-1].detail
    r.link.unplug()
    assert r.board.state is BoardState.DISCONNECTED and r.board.hello is None and not r.board.armed
    assert r.kinds()[-1] == "link_down"


# --- the fleet file's wiring, applied here only -------------------------------------------------------------


def test_the_wiring_is_applied_to_what_is_read_and_what_is_written() -> None:
    from onboard.core.config import WiringConfig
    from onboard.hardware.motor_board import wired_frame

    w = WiringConfig(motor_sign=(1, -1, 1, 1), encoder_sign=(1, 1, -1, 1), imu_axes="+x-y-z")
    r = Rig()

    def factory(dev: str, baud: int, on_msg: Any, on_conn: Any) -> SyncLink:
        r.link = SyncLink(on_msg, on_conn)
        return r.link

    r.board = MotorBoard(
        "fake", 1_000_000, LIMITS, link_factory=factory, clock=lambda: r.t, on_event=print, wiring=w
    )
    r.link.plug()
    r.board.configure(r.t)
    r.link.telemetry((10, 20, 30, -(2**31)))
    (f,) = r.board.read(r.t)
    assert f.encoder_counts == (10, 20, -30, -(2**31))
    assert f.gyro_raw == (1, -2, -3) and f.accel_raw == (0, 0, -16384)
    assert r.board.write(r.t, WheelTorques(0.1, 0.2, 0.3, 0.4), enable=True)
    (cmd,) = r.sent(TorqueCommand)
    assert cmd.torque_mnm == (100, -200, 300, 400)  # type: ignore[attr-defined]
    # wraps and saturates like the wire's types; a swap of axes moves the values
    raw = RawSensorFrame(0, (-(2**31), 0, 0, 0), (-32768, 5, 7), (-32768, 1, 2))
    swapped = wired_frame(raw, WiringConfig(encoder_sign=(-1, 1, 1, 1), imu_axes="-y+x+z"))
    assert swapped.encoder_counts[0] == -(2**31)
    assert swapped.gyro_raw == (-5, -32768, 7) and swapped.accel_raw == (-1, -32768, 2)
    neg = wired_frame(raw, WiringConfig(imu_axes="-x+y+z"))
    assert neg.gyro_raw[0] == 32767 and neg.accel_raw[0] == 32767


def test_the_default_wiring_changes_nothing() -> None:
    r = configured_rig()
    r.link.telemetry((1, 2, 3, 4))
    (f,) = r.board.read(r.t)
    assert f.encoder_counts == (1, 2, 3, 4) and f.gyro_raw == (1, 2, 3) and f.accel_raw == (0, 0, 16384)
    r.board.write(r.t, WheelTorques(0.1, 0.2, 0.3, 0.4), enable=True)
    assert r.sent(TorqueCommand)[-1].torque_mnm == (100, 200, 300, 400)  # type: ignore[attr-defined]


def test_raw_frame_is_the_telemetry_sensor_content_as_a_frozen_frame() -> None:
    import dataclasses

    from firmware_protocol import Telemetry
    from onboard.hardware.motor_board import raw_frame

    t = Telemetry(7, (1, -2, 3, -4), (5, 6, 7), (8, 9, 10), 0, 0, 0)
    f = raw_frame(t)
    assert type(f) is RawSensorFrame and f == RawSensorFrame(7, (1, -2, 3, -4), (5, 6, 7), (8, 9, 10))
    with pytest.raises(dataclasses.FrozenInstanceError):
        f.mcu_time_us = 8  # type: ignore[misc]
