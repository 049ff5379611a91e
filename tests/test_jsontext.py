"""firmware_protocol.jsontext: the iterative nesting check that guards json.loads on untrusted text."""

from __future__ import annotations

import json

from firmware_protocol.jsontext import depth_within


def test_depth_is_counted_outside_strings_only() -> None:
    assert depth_within('{"a": [1, {"b": 2}]}', 3) and not depth_within('{"a": [1, {"b": 2}]}', 2)
    assert depth_within('{"s": "[[[[[[[[[[\\"]]]"}', 1)  # brackets and an escaped quote inside a string
    assert depth_within("", 0) and depth_within("42", 0) and not depth_within("[]", 0)


def test_what_it_lets_through_json_loads_parses_without_recursing_out() -> None:
    deep = "[" * 100_000 + "]" * 100_000
    assert not depth_within(deep, 64)  # json.loads(deep) would raise RecursionError
    ok = "[" * 64 + "]" * 64
    assert depth_within(ok, 64) and json.loads(ok)
