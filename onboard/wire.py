"""The neighbour-state binary layout on Zenoh (``<prefix>/<fleet>/robot/<id>/state``). Pure: no I/O.

Version 2, 104 bytes, little-endian, no padding (``struct`` format ``<2sBBHHIIq10d``):

    offset size type     field
    0      2    bytes    magic b"FS" (formation state)
    2      1    u8       version (2)
    3      1    u8       status: the sender's state machine state (onboard.core.statemachine.State)
    4      2    u16      robot id (must match the id in the key)
    6      2    u16      flags (0; reserved, ignored by readers)
    8      4    u32      boot id: random, drawn once per start of the sender's daemon
    12     4    u32      seq (the sender's tick counter, wraps after 2^32)
    16     8    i64      sender wall time, ns since the Unix epoch
    24     8    f64      head point x, m (world frame)
    32     8    f64      head point y, m
    40     8    f64      θ, rad
    48     8    f64      v, m/s (centroid speed)
    56     8    f64      ω, rad/s
    64     8    f64      θ_F, rad (formation frame heading, docs/design.md)
    72     8    f64      ω_F, rad/s
    80     8    f64      commanded head-point acceleration ax, m/s² (world frame; 0 if not known)
    88     8    f64      commanded head-point acceleration ay, m/s²
    96     8    f64      formation frame angular acceleration, rad/s²

Version 1 (100 bytes) had no boot id: a receiver could not tell a restarted sender (seq from 0 again) from an
old message, and ordered by "seq or sender time newer", which one forged or clock-ahead message could lock
for good. The ordering rule that uses the boot id is in onboard/core/neighbours.py and docs/daemon.md.

:func:`decode` rejects (raises :class:`WireError` with a ``reason``): a wrong length (``length``), wrong magic
(``magic``), another version (``version``), any non-finite float (``non_finite``), implausible values
(``implausible``: |v| > 5 m/s, |ω| or |ω_F| > 20 rad/s, |p| > 1e5 m, |a| > 50 m/s², |α_F| > 200 rad/s²,
|θ| > 1e6 rad, an unknown status) and an id that does not match the key (``id_mismatch``).
"""

from __future__ import annotations

import math
import struct

from onboard.core.model import RobotState
from onboard.core.neighbours import NeighbourState
from onboard.core.statemachine import State

MAGIC = b"FS"
VERSION = 2
_LAYOUT = struct.Struct("<2sBBHHIIq10d")
SIZE = _LAYOUT.size  # 104

MAX_SPEED_MPS = 5.0
MAX_RATE_RADPS = 20.0
MAX_POSITION_M = 1e5
MAX_ACCEL_MPS2 = 50.0
MAX_ANG_ACCEL_RADPS2 = 200.0
MAX_ANGLE_RAD = 1e6
_STATUSES = frozenset(int(s) for s in State)

REASONS = ("length", "magic", "version", "non_finite", "implausible", "id_mismatch")


class WireError(ValueError):
    """A state message that must not be used. ``reason`` is one of :data:`REASONS` (for counting)."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


def encode(msg: NeighbourState) -> bytes:
    s = msg.state
    return _LAYOUT.pack(
        MAGIC,
        VERSION,
        int(msg.status),
        msg.robot_id,
        0,
        msg.boot_id & 0xFFFFFFFF,
        msg.seq & 0xFFFFFFFF,
        msg.sent_unix_ns,
        s.x_m,
        s.y_m,
        s.yaw_rad,
        s.v_mps,
        s.omega_radps,
        s.frame_yaw_rad,
        s.frame_omega_radps,
        s.ax_mps2,
        s.ay_mps2,
        s.frame_alpha_radps2,
    )


def decode(data: bytes | bytearray | memoryview, expected_id: int | None = None) -> NeighbourState:
    """Decode and validate one state message; ``expected_id`` is the id in the key it arrived on."""
    if len(data) != SIZE:
        raise WireError("length", f"{len(data)} bytes, expected {SIZE}")
    magic, version, status, rid, _flags, boot_id, seq, sent_ns, x, y, yaw, v, w, fyaw, fw, ax, ay, falpha = (
        _LAYOUT.unpack(data)
    )
    if magic != MAGIC:
        raise WireError("magic", f"{bytes(magic)!r}, expected {MAGIC!r}")
    if version != VERSION:
        raise WireError("version", f"version {version}, expected {VERSION}")
    fin = math.isfinite  # each of the ten floats, written out (a generator costs more per message)
    finite = fin(x) and fin(y) and fin(yaw) and fin(v) and fin(w) and fin(fyaw) and fin(fw)
    if not (finite and fin(ax) and fin(ay) and fin(falpha)):
        raise WireError("non_finite", "a field is NaN or infinite")
    if abs(v) > MAX_SPEED_MPS:
        raise WireError("implausible", f"|v| = {abs(v):g} m/s > {MAX_SPEED_MPS:g}")
    if abs(w) > MAX_RATE_RADPS or abs(fw) > MAX_RATE_RADPS:
        raise WireError("implausible", f"|ω| or |ω_F| > {MAX_RATE_RADPS:g} rad/s")
    if abs(x) > MAX_POSITION_M or abs(y) > MAX_POSITION_M:
        raise WireError("implausible", f"|p| > {MAX_POSITION_M:g} m")
    if abs(ax) > MAX_ACCEL_MPS2 or abs(ay) > MAX_ACCEL_MPS2:
        raise WireError("implausible", f"|a| > {MAX_ACCEL_MPS2:g} m/s²")
    if abs(falpha) > MAX_ANG_ACCEL_RADPS2:
        raise WireError("implausible", f"|α_F| > {MAX_ANG_ACCEL_RADPS2:g} rad/s²")
    if abs(yaw) > MAX_ANGLE_RAD or abs(fyaw) > MAX_ANGLE_RAD:
        raise WireError("implausible", f"|θ| > {MAX_ANGLE_RAD:g} rad")
    if status not in _STATUSES:
        raise WireError("implausible", f"unknown status {status}")
    if expected_id is not None and rid != expected_id:
        raise WireError("id_mismatch", f"robot id {rid} on the key of robot {expected_id}")
    return NeighbourState(
        rid, seq, sent_ns, RobotState(x, y, yaw, v, w, fyaw, fw, ax, ay, falpha), status, boot_id
    )
