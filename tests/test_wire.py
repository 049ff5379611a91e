import dataclasses
import math
import struct

import pytest
from hypothesis import given
from hypothesis import strategies as st

from onboard import wire
from onboard.core.model import RobotState
from onboard.core.neighbours import NeighbourState
from onboard.core.statemachine import State


def _msg(**kw: float) -> NeighbourState:
    s = dict(
        x_m=1.5,
        y_m=-2.25,
        yaw_rad=0.3,
        v_mps=0.1,
        omega_radps=-0.05,
        frame_yaw_rad=0.31,
        frame_omega_radps=-0.04,
        ax_mps2=0.01,
        ay_mps2=-0.02,
        frame_alpha_radps2=0.003,
    )
    s.update(kw)
    return NeighbourState(
        robot_id=3,
        seq=42,
        sent_unix_ns=1_765_000_000_123_456_789,
        state=RobotState(**s),
        status=int(State.RUNNING),
        boot_id=0xDEADBEEF,
    )


def test_size_and_layout_is_fixed_little_endian() -> None:
    b = wire.encode(_msg())
    assert len(b) == wire.SIZE == 104
    assert b[:2] == b"FS" and b[2] == 2 and b[3] == int(State.RUNNING)
    assert struct.unpack_from("<H", b, 4)[0] == 3
    assert struct.unpack_from("<I", b, 8)[0] == 0xDEADBEEF
    assert struct.unpack_from("<I", b, 12)[0] == 42
    assert struct.unpack_from("<q", b, 16)[0] == 1_765_000_000_123_456_789
    assert struct.unpack_from("<d", b, 24)[0] == 1.5
    assert struct.unpack_from("<d", b, 96)[0] == 0.003


def test_round_trip() -> None:
    m = _msg()
    assert wire.decode(wire.encode(m), expected_id=3) == m
    assert wire.decode(wire.encode(m)) == m


finite = st.floats(min_value=-4.9, max_value=4.9, allow_nan=False)


@given(
    x=st.floats(-1e4, 1e4),
    v=finite,
    w=finite,
    seq=st.integers(0, 2**32 - 1),
    t=st.integers(0, 2**62),
    rid=st.integers(0, 65535),
    status=st.sampled_from(list(State)),
)
def test_round_trip_property(x: float, v: float, w: float, seq: int, t: int, rid: int, status: State) -> None:
    m = NeighbourState(rid, seq, t, RobotState(x, -x, w, v, w, -w, v, v, -v, w), int(status))
    assert wire.decode(wire.encode(m), expected_id=rid) == m


def _reason(data: bytes, expected_id: int | None = 3) -> str:
    with pytest.raises(wire.WireError) as ei:
        wire.decode(data, expected_id=expected_id)
    return ei.value.reason


def test_rejects_bad_version_magic_length() -> None:
    b = bytearray(wire.encode(_msg()))
    b[2] = 1  # version 1 (no boot id) is not read: its ordering could be locked by one message
    assert _reason(bytes(b)) == "version"
    b = bytearray(wire.encode(_msg()))
    b[0] = ord("X")
    assert _reason(bytes(b)) == "magic"
    assert _reason(wire.encode(_msg())[:-1]) == "length"
    assert _reason(wire.encode(_msg()) + b"\0") == "length"
    assert _reason(b"") == "length"


@pytest.mark.parametrize("field", [f.name for f in dataclasses.fields(RobotState)])  # every float
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_rejects_non_finite(field: str, bad: float) -> None:
    assert _reason(wire.encode(_msg(**{field: bad}))) == "non_finite"


@pytest.mark.parametrize(
    "field,value",
    [
        ("v_mps", 5.01),
        ("v_mps", -6.0),
        ("omega_radps", 21.0),
        ("frame_omega_radps", -25.0),
        ("x_m", 2e5),
        ("ay_mps2", 60.0),
        ("frame_alpha_radps2", 300.0),
        ("yaw_rad", 2e6),
    ],
)
def test_rejects_implausible(field: str, value: float) -> None:
    assert _reason(wire.encode(_msg(**{field: value}))) == "implausible"


def test_plausible_limits_are_inclusive() -> None:
    m = wire.decode(wire.encode(_msg(v_mps=5.0, omega_radps=-20.0)), expected_id=3)
    assert (m.state.v_mps, m.state.omega_radps) == (5.0, -20.0)


def test_rejects_unknown_status() -> None:
    b = bytearray(wire.encode(_msg()))
    b[3] = 99
    assert _reason(bytes(b)) == "implausible"


def test_rejects_id_mismatch() -> None:
    assert _reason(wire.encode(_msg()), expected_id=1) == "id_mismatch"


def test_error_reasons_are_listed() -> None:
    assert set(wire.REASONS) == {"length", "magic", "version", "non_finite", "implausible", "id_mismatch"}
