"""python -m firmware_protocol decode / encode / schema."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import firmware_protocol as fp
from firmware_protocol.golden import edge_messages


def cli(*args: str, data: bytes = b"") -> subprocess.CompletedProcess[bytes]:
    return subprocess.run(
        [sys.executable, "-m", "firmware_protocol", *args], input=data, capture_output=True, timeout=60
    )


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
