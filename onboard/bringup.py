"""``onboard bringup``: the first power-on of a new robot: are its motors, encoders and IMU wired as the
software expects? (docs/bringup.md)

    onboard bringup --id N --i-have-lifted-the-wheels [--fleet NAME|FILE] [--port DEV] [--baud B]
                    [--torque NM] [--no-floor]

It speaks to the motor board through the daemon's own hardware component (onboard/hardware: Hello, Config,
Arm; the fleet file's ``robots[k].wiring`` applied), then, with the wheels off the ground: the IMU at rest
(gravity on +z), and per wheel (front-left, rear-left, front-right, rear-right) a forward pulse of
``--torque`` N·m for 0.4 s: its encoder must count up, no other wheel may move. Then it asks for the robot
to be put on the floor (unless ``--no-floor``) and repeats the pulses there (the gyro tells which way each
motor really pushed) and turns in place (left wheels back, right forward: the gyro's yaw rate and the
encoders' differential must both rise). The torque is zero and the board disarmed between the steps, at the
end and on every failure path (Ctrl-C included); the board's command watchdog covers a crash.

Prints the table (check | expected | measured | PASS/FAIL) and, when something is reversed, the fleet-file
lines that fix it. Exit codes: 0 every check passed, 1 a check failed or the board did not answer,
2 a command-line or fleet-file error (or no --i-have-lifted-the-wheels).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import os
import signal
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass

from onboard.cli import DocHelpFormatter, OneLineParser, config_error, load_fleet_or_exit
from onboard.core.bringup import BringupThresholds, Recording, Window, analyse, snippet, table
from onboard.core.config import SERIAL_BAUD_MAX, SERIAL_BAUD_MIN, WHEELS, FleetConfig
from onboard.core.imu import ImuScale
from onboard.core.model import RawSensorFrame, WheelTorques
from onboard.hardware import BoardEvent, BoardLimits, BoardState, MotorBoard

PROG = "onboard bringup"
TICK_S = 0.01
"""Commands at 100 Hz (the daemon's control rate): well inside any watchdog the fleet file may set."""
REST_S = 0.5
BEFORE_S = 0.1
PULSE_S = 0.4
SETTLE_S = 0.4
CONNECT_TIMEOUT_S = 5.0
ARM_TIMEOUT_S = 2.0
TORQUE_MAX_NM = 0.5
"""The largest ``--torque`` accepted: a bring-up pulse is small whatever the robot's torque limit."""
DEFAULT_TORQUE_NM = 0.1


class BringupError(RuntimeError):
    """The board did not do what the sequence needs (no answer, refused, disarmed): one line for the user."""


@dataclass(frozen=True)
class BringupOptions:
    fleet: FleetConfig
    robot_id: int
    device: str
    baud: int
    torque_nm: float
    floor: bool


def _zero() -> WheelTorques:
    return WheelTorques.zero()


class _Session:
    """The board and the 100 Hz command loop of the sequence."""

    def __init__(self, opts: BringupOptions) -> None:
        cfg = opts.fleet
        self.opts = opts
        self.events: list[BoardEvent] = []
        self.board = MotorBoard(
            opts.device,
            opts.baud,
            BoardLimits(cfg.serial.watchdog_ms, cfg.controller.torque_limit_nm, cfg.rates.telemetry_hz),
            clock=time.monotonic,
            on_event=self._event,
            wiring=cfg.robot(opts.robot_id).wiring,
        )

    def _event(self, e: BoardEvent) -> None:
        self.events.append(e)

    def _problem(self) -> str | None:
        for e in self.events:
            if e.kind in ("mismatch", "refused", "fault", "reset", "link_down"):
                return f"{e.kind}: {e.detail}"
        return None

    async def connect(self) -> None:
        b = self.board
        deadline = time.monotonic() + CONNECT_TIMEOUT_S
        while b.state not in (BoardState.INACTIVE, BoardState.ACTIVE):
            now = time.monotonic()
            if b.state in (BoardState.MISMATCH, BoardState.REFUSED):
                raise BringupError(f"the motor board on {b.device} {self._problem() or b.state.value}")
            if now > deadline:
                what = (
                    "the link did not open (does the device exist, is it in use?)"
                    if not b.connected
                    else f"no answer (state {b.state.value})"
                )
                raise BringupError(f"the motor board on {b.device}: {what} within {CONNECT_TIMEOUT_S:g} s")
            b.configure(now)
            await asyncio.sleep(TICK_S)
            b.poll()  # the board's link is polled: its replies are read here
        b.read(time.monotonic())
        self.events.clear()

    async def arm(self) -> None:
        b = self.board
        deadline = time.monotonic() + ARM_TIMEOUT_S
        while not b.activate(time.monotonic()):
            b.write(time.monotonic(), _zero(), enable=False)
            if time.monotonic() > deadline:
                raise BringupError(f"the motor board did not arm within {ARM_TIMEOUT_S:g} s ({self._why()})")
            await asyncio.sleep(TICK_S)
            b.poll()  # the board's link is polled: its replies are read here

    async def disarm(self) -> None:
        b = self.board
        deadline = time.monotonic() + ARM_TIMEOUT_S
        b.write(time.monotonic(), _zero(), enable=False)
        while not b.deactivate(time.monotonic()) and time.monotonic() < deadline:
            await asyncio.sleep(TICK_S)
            b.poll()  # the board's link is polled: its replies are read here

    def _why(self) -> str:
        return self._problem() or f"state {self.board.state.value}, faults {self.board.faults:#x}"

    async def hold(
        self, torques: WheelTorques, duration_s: float, *, armed: bool
    ) -> tuple[RawSensorFrame, ...]:
        """Command ``torques`` (zero unless ``armed``) for ``duration_s``; the frames received meanwhile."""
        b = self.board
        frames: list[RawSensorFrame] = []
        end = time.monotonic() + duration_s
        while True:
            now = time.monotonic()
            frames += b.read(now)
            problem = self._problem()
            if problem is not None:
                raise BringupError(f"the motor board: {problem}")
            if armed and not b.armed:
                raise BringupError(f"the motor board disarmed during the sequence ({self._why()})")
            if now >= end:
                break
            b.write(now, torques if armed else _zero(), enable=armed)
            await asyncio.sleep(min(TICK_S, max(0.0, end - now)))
        if not frames:
            raise BringupError(f"no telemetry from the motor board for {duration_s:g} s")
        return tuple(frames)

    async def pulse(self, torques: WheelTorques) -> Window:
        before = await self.hold(_zero(), BEFORE_S, armed=True)
        during = await self.hold(torques, PULSE_S, armed=True)
        after = await self.hold(_zero(), SETTLE_S, armed=True)
        return Window(before, during, after)

    def safe_off(self) -> None:
        self.board.safe_off()


def _wheel_torques(k: int, nm: float) -> WheelTorques:
    t = [0.0, 0.0, 0.0, 0.0]
    t[k] = nm
    return WheelTorques(t[0], t[1], t[2], t[3])


async def _wait_for_enter(prompt: str) -> None:
    """Print ``prompt`` and wait for a line on stdin (without a thread: a Ctrl-C meanwhile stops at once);
    end of input counts as the answer too."""
    print(prompt, flush=True)
    loop = asyncio.get_running_loop()
    done: asyncio.Future[None] = loop.create_future()
    fd = sys.stdin.fileno()

    def ready() -> None:
        data = os.read(fd, 4096)
        if (not data or b"\n" in data) and not done.done():
            done.set_result(None)

    loop.add_reader(fd, ready)
    try:
        await done
    finally:
        loop.remove_reader(fd)


def _say(text: str) -> None:
    print(text, flush=True)


async def _sequence(s: _Session, opts: BringupOptions) -> Recording:
    await s.connect()
    _say(f"robot {opts.robot_id}: the motor board answers on {opts.device}; the wheels are off the ground")
    rest = await s.hold(_zero(), REST_S, armed=False)
    await s.arm()
    lifted: list[Window] = []
    for k in range(4):
        _say(f"  lifted: {WHEELS[k]} forward, {opts.torque_nm:g} N·m for {PULSE_S:g} s")
        lifted.append(await s.pulse(_wheel_torques(k, opts.torque_nm)))
    await s.disarm()
    if not opts.floor:
        return Recording(rest, (lifted[0], lifted[1], lifted[2], lifted[3]))
    await _wait_for_enter(
        f"Put robot {opts.robot_id} down on the floor with 1 m free around it, then press Enter "
        "(the motors are off meanwhile; Ctrl-C stops)"
    )
    await s.hold(_zero(), BEFORE_S, armed=False)
    await s.arm()
    floor: list[Window] = []
    for k in range(4):
        _say(f"  on the floor: {WHEELS[k]} forward, {opts.torque_nm:g} N·m for {PULSE_S:g} s")
        floor.append(await s.pulse(_wheel_torques(k, opts.torque_nm)))
    _say(f"  on the floor: in-place turn (left wheels back, right forward), {opts.torque_nm:g} N·m")
    tq = opts.torque_nm
    turn = await s.pulse(WheelTorques(-tq, -tq, tq, tq))
    await s.disarm()
    return Recording(
        rest, (lifted[0], lifted[1], lifted[2], lifted[3]), (floor[0], floor[1], floor[2], floor[3]), turn
    )


async def _run(opts: BringupOptions) -> Recording:
    s = _Session(opts)
    link = asyncio.create_task(s.board.run())
    me = asyncio.current_task()
    loop = asyncio.get_running_loop()
    if me is not None:
        loop.add_signal_handler(signal.SIGTERM, me.cancel)
    try:
        return await _sequence(s, opts)
    finally:
        s.safe_off()  # zero torque and disarm, whatever happened
        with contextlib.suppress(Exception):
            await asyncio.sleep(0.05)  # let the link write them
        loop.remove_signal_handler(signal.SIGTERM)
        with contextlib.suppress(Exception):
            await s.board.close()
        link.cancel()
        with contextlib.suppress(BaseException):
            await link


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog=PROG, description=__doc__, formatter_class=DocHelpFormatter)
    p.add_argument("--id", type=int, required=True, metavar="N", help="the robot's id in the fleet file")
    p.add_argument(
        "--fleet",
        "--config",
        dest="config",
        metavar="NAME|FILE",
        help="fleet file or shipped scenario (default: the embedded paper-experiment fleet)",
    )
    p.add_argument(
        "--port",
        "--serial",
        dest="port",
        metavar="DEV",
        help="the motor board's device (default serial.device)",
    )
    p.add_argument("--baud", type=int, metavar="B", help="baud rate (default: serial.baud)")
    p.add_argument(
        "--torque",
        type=float,
        default=DEFAULT_TORQUE_NM,
        metavar="NM",
        help=f"the pulses' torque per wheel, N·m (default {DEFAULT_TORQUE_NM:g}, at most {TORQUE_MAX_NM:g})",
    )
    p.add_argument(
        "--no-floor", action="store_true", help="only the lifted checks (no floor steps, no prompt)"
    )
    p.add_argument(
        "--i-have-lifted-the-wheels",
        action="store_true",
        dest="lifted",
        help="required: the robot stands on a block, no wheel touches anything",
    )
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if not args.lifted:
        return config_error(
            PROG,
            "refusing to run: the wheels will turn, so first put the robot on a block with no wheel touching "
            "anything, then pass --i-have-lifted-the-wheels",
        )
    if args.baud is not None and not SERIAL_BAUD_MIN <= args.baud <= SERIAL_BAUD_MAX:
        return config_error(
            PROG,
            f"argument --baud: expected an integer in [{SERIAL_BAUD_MIN}, {SERIAL_BAUD_MAX}], "
            f"got {args.baud}",
        )
    cfg = load_fleet_or_exit(args.config, prog=PROG)
    ids = [r.id for r in cfg.robots]
    if args.id not in ids:
        return config_error(
            PROG, f"--id {args.id}: no such robot in {args.config or 'the fleet'} (ids: {ids})"
        )
    limit = min(TORQUE_MAX_NM, cfg.controller.torque_limit_nm)
    if not 0.0 < args.torque <= limit:
        return config_error(PROG, f"--torque: expected N·m in (0, {limit:g}], got {args.torque:g}")
    opts = BringupOptions(
        fleet=cfg,
        robot_id=args.id,
        device=args.port or cfg.serial.device,
        baud=args.baud or cfg.serial.baud,
        torque_nm=args.torque,
        floor=not args.no_floor,
    )
    logging.getLogger("onboard.link").setLevel(logging.ERROR)  # its retries: the outcome is one line below
    try:
        rec = asyncio.run(_run(opts))
    except BringupError as e:
        print(f"{PROG}: {e} (torque zero, board disarmed)", file=sys.stderr)
        return 1
    except (KeyboardInterrupt, asyncio.CancelledError):
        print(f"{PROG}: stopped (torque zero, board disarmed)", file=sys.stderr)
        return 1
    current = cfg.robot(args.id).wiring
    s = cfg.sensors
    result = analyse(
        rec,
        current,
        scale=ImuScale(s.gyro_full_scale_dps, s.accel_full_scale_g),
        counts_per_rev=s.encoder_counts_per_rev,
        wheel_radius_m=cfg.vehicle.wheel_radius_m,
        half_track_m=cfg.vehicle.half_track_m,
        thresholds=BringupThresholds.for_encoders(s.encoder_counts_per_rev, cfg.rates.telemetry_hz),
    )
    print()
    print(table(result.checks))
    print()
    if result.wiring != current:
        where = args.config or "the fleet file"
        print(f"The fix: in {where}, give robot {args.id} this wiring (merge into its robots entry):")
        print(snippet(args.id, result.wiring))
    for line in result.unresolved:
        print(f"not fixed by the fleet file: {line}")
    failed = sum(1 for c in result.checks if c.ok is False)
    print("all checks passed" if result.passed else f"{failed} check(s) failed")
    return 0 if result.passed else 1
