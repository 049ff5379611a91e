"""fast_frozen: the frozen dataclasses' faster constructor behaves as the dataclass's own."""

from __future__ import annotations

import copy
import dataclasses
import pickle
from dataclasses import dataclass
from typing import Generic, TypeVar

import pytest

from onboard.core.ftppc import ControlOutput
from onboard.core.model import RobotState, WheelTorques
from onboard.core.values import fast_frozen


@fast_frozen
@dataclass(frozen=True)
class _Value:
    a: float
    b: float = 2.0
    c: tuple[float, float] = (0.0, 1.0)


@dataclass(frozen=True)
class _Plain:
    a: float
    b: float = 2.0
    c: tuple[float, float] = (0.0, 1.0)


def test_same_construction_equality_and_repr_as_the_dataclass() -> None:
    pairs = [
        (_Value(1.0), _Plain(1.0)),
        (_Value(1.0, 3.0), _Plain(1.0, 3.0)),
        (_Value(a=1.0, c=(5.0, 6.0)), _Plain(a=1.0, c=(5.0, 6.0))),
    ]
    for v, p in pairs:
        assert dataclasses.astuple(v) == dataclasses.astuple(p)
        assert repr(v).replace("_Value", "_Plain") == repr(p)
    assert _Value(1.0) == _Value(1.0, 2.0) and hash(_Value(1.0)) == hash(_Value(1.0, 2.0))
    assert _Value(1.0) != _Value(1.5)


def test_argument_errors_are_the_usual_ones() -> None:
    with pytest.raises(TypeError):
        _Value()  # type: ignore[call-arg]
    with pytest.raises(TypeError):
        _Value(1.0, d=3.0)  # type: ignore[call-arg]
    with pytest.raises(TypeError):
        _Value(1.0, a=1.0)  # type: ignore[misc]


def test_still_frozen_and_replace_asdict_pickle_work() -> None:
    v = _Value(1.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        v.a = 2.0  # type: ignore[misc]
    assert dataclasses.replace(v, b=4.0) == _Value(1.0, 4.0)
    assert dataclasses.asdict(v) == {"a": 1.0, "b": 2.0, "c": (0.0, 1.0)}
    assert pickle.loads(pickle.dumps(v)) == v
    assert copy.copy(v) == v and copy.deepcopy(v) == v and type(copy.deepcopy(v)) is _Value


M = TypeVar("M")


@fast_frozen
@dataclass(frozen=True)
class _Held(Generic[M]):
    message: M
    seq: int = 0


def test_a_generic_value_and_what_it_refuses_as_a_base() -> None:
    h = _Held[str]("a", 3)
    assert (h.message, h.seq, type(h)) == ("a", 3, _Held)
    assert pickle.loads(pickle.dumps(h)) == h and dataclasses.replace(h, seq=4).seq == 4
    with pytest.raises(dataclasses.FrozenInstanceError):
        h.seq = 5  # type: ignore[misc]
    with pytest.raises(TypeError, match="has its own __setattr__"):

        @fast_frozen
        @dataclass(frozen=True)
        class _Derived(_Plain):
            d: float = 0.0


def test_the_core_values_use_it_and_keep_their_fields() -> None:
    s = RobotState(1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0)
    assert (s.ax_mps2, s.ay_mps2, s.frame_alpha_radps2) == (0.0, 0.0, 0.0)
    assert dataclasses.replace(s, ax_mps2=1.5).ax_mps2 == 1.5
    assert WheelTorques(1.0, 2.0, 3.0, 4.0).left_nm == 3.0
    assert len(dataclasses.fields(ControlOutput)) == 31


def test_refuses_what_it_cannot_do() -> None:
    with pytest.raises(TypeError, match="not a frozen dataclass"):

        @fast_frozen
        @dataclass
        class _Mutable:
            a: float

    with pytest.raises(TypeError, match="__post_init__"):

        @fast_frozen
        @dataclass(frozen=True)
        class _Post:
            a: float

            def __post_init__(self) -> None:
                pass

    with pytest.raises(TypeError, match="default_factory"):

        @fast_frozen
        @dataclass(frozen=True)
        class _Factory:
            a: list[float] = dataclasses.field(default_factory=list)
