"""python -m firmware_protocol decode / encode / schema."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import firmware_protocol as fp
from firmware_protocol.__main__ import MAX_LINE_BYTES, EncodeInputError, encode_line
from firmware_protocol.golden import edge_messages


def _small() -> None:
    import resource

    resource.setrlimit(resource.RLIMIT_AS, (768 << 20, 768 << 20))  # bounded memory: MemoryError beyond


def cli(*args: str, data: bytes = b"") -> subprocess.CompletedProcess[bytes]:
    return subprocess.run(
        [sys.executable, "-m", "firmware_protocol", *args],
        input=data,
        capture_output=True,
        timeout=60,
        preexec_fn=_small,
    )


def assert_one_line(r: subprocess.CompletedProcess[bytes], *needles: bytes) -> None:
    assert r.returncode == 2, (r.returncode, r.stderr[-300:])
    err = r.stderr.decode("utf-8", "replace").strip()
    assert len(err.splitlines()) == 1 and len(err) < 400, err[:600]
    assert b"Traceback" not in r.stderr
    for n in needles:
        assert n in r.stderr, (n, err)


def test_decode_prints_messages_then_summary(tmp_path: Path) -> None:
    msgs = edge_messages()
    capture = b"\x13\x37" + b"".join(fp.encode(m) for m in msgs) + fp.encode(msgs[0])[:9]
    f = tmp_path / "capture.bin"
    f.write_bytes(capture)
    for args, data in (((str(f),), b""), (("-",), capture), ((), capture)):
        r = cli("decode", *args, data=data)
        assert r.returncode == 0, r.stderr
        lines = [json.loads(x) for x in r.stdout.decode().splitlines()]
        assert lines[:-1] == [m.to_json() for m in msgs]
        summary = lines[-1]["summary"]
        assert summary["frames"] == len(msgs) and summary["bytes_in"] == len(capture)
        assert summary["resyncs"] == 2  # the leading noise and the frame cut off at the end of the capture
        assert summary["bytes_dropped"] == 2 + 8


def test_encode_is_the_inverse_of_decode() -> None:
    msgs = edge_messages()
    text = "".join(json.dumps(m.to_json()) + "\n" for m in msgs)
    text = "# a comment\n\n" + text + '{"summary": {"frames": 1}}\n'
    r = cli("encode", "-", data=text.encode())
    assert r.returncode == 0, r.stderr
    assert r.stdout == b"".join(fp.encode(m) for m in msgs)
    back = cli("decode", data=r.stdout)
    assert [json.loads(x) for x in back.stdout.decode().splitlines()[:-1]] == [m.to_json() for m in msgs]


def test_encode_reports_bad_lines_with_exit_code_2() -> None:
    for bad, what in (
        (b'{"type": "TorqueCommand", "torque_mnm": [0, 0, 0, 99999], "enable": true}\n', b"99999"),
        (b'{"type": "Nope"}\n', b"unknown message type"),
        (b"not json\n", b"not JSON"),
    ):
        r = cli("encode", data=b'{"type": "Arm"}\n' + bad)
        assert r.returncode == 2
        assert b"line 2" in r.stderr and what in r.stderr
        assert b"Traceback" not in r.stderr


def test_missing_file_is_one_line_error() -> None:
    r = cli("decode", "/nonexistent/capture.bin")
    assert r.returncode == 2 and b"No such file" in r.stderr and b"Traceback" not in r.stderr


def test_schema_prints_hash() -> None:
    r = cli("schema")
    assert r.returncode == 0
    assert f"schema_hash 0x{fp.SCHEMA_HASH:08x}".encode() in r.stdout


# --- bad input never raises (hostile lines: one error line each) ------------------------------------------

BAD_LINES: list[tuple[str, bytes, bytes]] = [
    ("nested", b"[" * 30_000 + b"]" * 30_000, b"nested deeper than"),
    ("5000-digit number", b'{"type": "Arm", "seq": ' + b"9" * 5000 + b"}", b"number"),
    ("401-digit number", b'{"type": "Arm", "seq": 1' + b"0" * 400 + b"}", b"Arm.seq"),
    ("invalid UTF-8", b'{"type": "Arm", "seq": "\xff"}', b"not UTF-8"),
    ("inf", b'{"type": "Arm", "seq": 1e999}', b"Arm.seq"),
    ("NaN", b'{"type": "Arm", "seq": NaN}', b"Arm.seq"),
    ("wrong type", b'{"type": "TorqueCommand", "torque_mnm": "abcd", "enable": true}', b"torque_mnm"),
    ("wrong count", b'{"type": "TorqueCommand", "torque_mnm": [1, 2], "enable": true}', b"torque_mnm"),
    ("bool field", b'{"type": "TorqueCommand", "torque_mnm": [0, 0, 0, 0], "enable": 1}', b"enable"),
    ("nested field", b'{"type": "Arm", "seq": [[[[[[1]]]]]]}', b"Arm.seq"),
    ("long field", b'{"type": "Arm", "seq": [' + b"1, " * 20_000 + b"1]}", b"Arm.seq"),
    ("negative seq", b'{"type": "Arm", "seq": -1}', b"Arm.seq"),
    ("missing field", b'{"type": "Config", "watchdog_ms": 100}', b"missing field"),
    ("unknown field", b'{"type": "Arm", "colour": 1}', b"unknown field"),
    ("type not a string", b'{"type": ["Arm"]}', b"unknown message type"),
    ("not an object", b"[1, 2]", b"expected a JSON object"),
    ("null", b"null", b"expected a JSON object"),
    ("escape in a name", b'{"type": "\\u001b[2J"}', b"unknown message type"),
    ("too long", b'{"type": "Arm", "x": "' + b"a" * MAX_LINE_BYTES + b'"}', b"longer than"),
]


@pytest.mark.timeout(120)
@pytest.mark.parametrize(("bad", "what"), [b[1:] for b in BAD_LINES], ids=[b[0] for b in BAD_LINES])
def test_encode_bad_input_is_one_line_exit_2(bad: bytes, what: bytes) -> None:
    r = cli("encode", data=b'{"type": "Arm"}\n' + bad + b"\n")
    assert_one_line(r, b"line 2", what)
    assert b"\x1b" not in r.stderr and r.stdout == b""


@pytest.mark.timeout(120)
def test_encode_bad_paths(tmp_path: Path) -> None:
    assert_one_line(cli("encode", str(tmp_path / "none.jsonl")), b"No such file")
    assert_one_line(cli("encode", str(tmp_path)), b"Is a directory")
    assert_one_line(cli("encode", "/dev/zero"), b"line 1", b"longer than")  # not read until MemoryError


@pytest.mark.timeout(120)
def test_vectors_bad_paths(tmp_path: Path) -> None:
    f = tmp_path / "a-file"
    f.write_text("x")
    assert_one_line(cli("vectors", "/dev/null/vectors"), b"/dev/null/vectors")
    assert_one_line(cli("vectors", str(f)), str(f).encode())
    assert_one_line(cli("vectors", "/proc/no-such-dir/vectors"), b"/proc/no-such-dir")
    if os.geteuid() != 0:  # root writes anywhere
        ro = tmp_path / "ro"
        ro.mkdir(mode=0o500)
        assert_one_line(cli("vectors", str(ro)), b"Permission denied")


def test_usage_errors_are_one_line() -> None:
    for args in ((), ("nope",), ("encode", "--bogus")):
        assert_one_line(cli(*args), b"python -m firmware_protocol")


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    line=st.one_of(
        st.binary(max_size=100),
        st.builds(
            lambda d: json.dumps(d).encode(),
            st.dictionaries(
                st.sampled_from(["type", "seq", "torque_mnm", "enable", "watchdog_ms", "status", "x"]),
                st.recursive(
                    st.one_of(
                        st.none(),
                        st.booleans(),
                        st.integers(min_value=-(10**30), max_value=10**30),
                        st.floats(),
                        st.sampled_from(["Arm", "TorqueCommand", "Config", "Telemetry", "Hello", "\x1b"]),
                    ),
                    lambda inner: st.lists(inner, max_size=5),
                    max_leaves=8,
                ),
                max_size=5,
            ),
        ),
    )
)
def test_fuzz_encode_line_raises_only_encode_input_error(line: bytes) -> None:
    try:
        frame = encode_line(line)
    except EncodeInputError as e:
        assert "\n" not in str(e) and len(str(e)) < 400
    else:
        assert frame is None or fp.Decoder().feed(frame)
