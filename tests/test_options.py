"""hil_mock/options.py: the ranges of the hil-mock commands' numeric options (finite, in a stated range,
one error line), and ``hil-mock fleet``'s options, which use them (a fleet run itself is in
tests/test_fleet.py)."""

from __future__ import annotations

import argparse
import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from hil_mock.cli import build_parser
from hil_mock.options import BAUD, CONTROL_HZ, DURATION_S, LOSS, SEED, Range


def test_a_range_is_an_argparse_type_that_names_itself() -> None:
    assert CONTROL_HZ("100") == 100.0
    assert DURATION_S("1e5") == 1e5
    assert SEED("7") == 7 and isinstance(SEED("7"), int)
    bad = [(CONTROL_HZ, "1e9"), (CONTROL_HZ, "nan"), (DURATION_S, "inf"), (DURATION_S, "0"), (LOSS, "1")]
    bad += [(SEED, "1.0"), (SEED, "9" * 5000), (BAUD, "0"), (CONTROL_HZ, "fast")]
    for rng, text in bad:
        with pytest.raises(argparse.ArgumentTypeError, match=r"^expected (a number|an integer) with "):
            rng(text)
    with pytest.raises(argparse.ArgumentTypeError) as info:
        DURATION_S("-1")
    assert str(info.value) == "expected a number with 0 < value <= 100000 (s), got '-1'"
    with pytest.raises(argparse.ArgumentTypeError) as info:
        SEED("-1")
    assert str(info.value) == "expected an integer with 0 <= value <= 9223372036854775807, got '-1'"


def test_problem_checks_a_parsed_value() -> None:
    assert BAUD.problem("--baud", None) is None
    assert BAUD.problem("--baud", 1_000_000) is None
    assert (
        BAUD.problem("--baud", 0) == "--baud: expected an integer with 50 <= value <= 4000000 (bit/s), got 0"
    )
    assert BAUD.problem("--baud", 9600.0) is not None  # not an integer
    assert DURATION_S.problem("--duration", math.inf) is not None


@given(st.one_of(st.floats(), st.integers(), st.text(max_size=30)))
def test_a_range_admits_only_finite_values_inside(value: object) -> None:
    rng = Range(-1.0, 1.0, lo_open=True)
    try:
        x = rng(str(value))
    except argparse.ArgumentTypeError:
        return
    assert math.isfinite(x) and -1.0 < x <= 1.0


@pytest.mark.parametrize(
    "args",
    [
        ("--duration", "inf"),  # passed "--duration must be > 0" and ran for ever
        ("--duration", "-1"),
        ("--duration", "nan"),
        ("--duration", "1e9"),
        ("--ready-timeout", "0"),
        ("--ready-timeout", "inf"),
    ],
)
def test_fleet_numeric_options_are_bounded(args: tuple[str, str], capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        build_parser().parse_args(["fleet", "--scenario", "paper-experiment", *args])
    assert info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert err.startswith(f"hil-mock fleet: error: argument {args[0]}: expected a number with 0 < value <= ")


def test_the_router_runs_below_the_daemons_unless_told(capsys: pytest.CaptureFixture[str]) -> None:
    parse = build_parser().parse_args
    assert parse(["fleet", "--scenario", "paper-experiment"]).router_scheduling == "fifo"
    assert parse(["fleet", "--scenario", "x", "--router-scheduling", "nice"]).router_scheduling == "nice"
    with pytest.raises(SystemExit) as info:
        parse(["fleet", "--scenario", "x", "--router-scheduling", "rr"])
    assert info.value.code == 2
    assert "--router-scheduling: invalid choice: 'rr'" in capsys.readouterr().err
