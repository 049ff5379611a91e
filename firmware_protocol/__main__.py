"""Command line for debugging captures (SPEC.md §12).

python -m firmware_protocol decode [FILE|-]     raw bytes -> JSON lines, then {"summary": ...}
python -m firmware_protocol encode [FILE|-]     JSON lines (as decode prints them) -> frames on stdout
python -m firmware_protocol vectors [DIR]       rewrite the golden vectors
python -m firmware_protocol schema              print the schema text and its hash

Bad input (a line that is not JSON, too long or too deeply nested, a wrong field, a value out of range; a
path that cannot be read or written) is one line on stderr naming the line or the field, and exit code 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Iterator
from typing import BinaryIO, NoReturn

from firmware_protocol.codec import Decoder, encode
from firmware_protocol.jsontext import depth_within
from firmware_protocol.messages import SCHEMA_HASH, ProtocolValueError, message_from_json, schema_text

MAX_LINE_BYTES = 64 * 1024
"""One JSON line of ``encode`` (a message's line is under 300 bytes)."""
MAX_INPUT_BYTES = 64 << 20
"""All of ``encode``'s input (its frames are kept until every line is good)."""
MAX_JSON_DEPTH = 8
"""Nesting of a JSON line (a message's is 2)."""
_MAX_MESSAGE_CHARS = 200


class EncodeInputError(ValueError):
    """One line ``encode`` cannot turn into a frame; the message names the field (one line, escaped)."""


class _OneLineParser(argparse.ArgumentParser):
    """argparse with a one-line error (no usage block), exit code 2."""

    def error(self, message: str) -> NoReturn:
        print(f"{self.prog}: error: {message} (see --help)", file=sys.stderr)
        sys.exit(2)


def _printable(text: str) -> str:
    """One line for a terminal: control characters escaped, at most _MAX_MESSAGE_CHARS characters."""
    out = "".join(c if c.isprintable() else c.encode("unicode_escape").decode("ascii") for c in text)
    return out if len(out) <= _MAX_MESSAGE_CHARS else out[: _MAX_MESSAGE_CHARS - 1] + "…"


def _parse_int(text: str) -> int:
    try:
        return int(text)
    except ValueError:  # more digits than Python converts (4300)
        raise EncodeInputError(f"a number of {len(text)} digits") from None


def encode_line(raw: bytes) -> bytes | None:
    """One line of ``encode``'s input as a frame; None for a blank line, a comment or decode's summary.
    Raises :class:`EncodeInputError` (only) for anything else."""
    if len(raw) > MAX_LINE_BYTES:
        raise EncodeInputError(f"longer than {MAX_LINE_BYTES} bytes")
    try:
        text = raw.decode("utf-8").strip()
    except UnicodeDecodeError as e:
        raise EncodeInputError(f"not UTF-8 ({e.reason} at byte {e.start})") from None
    if not text or text.startswith("#"):
        return None
    if not depth_within(text, MAX_JSON_DEPTH):
        raise EncodeInputError(f"nested deeper than {MAX_JSON_DEPTH} levels")
    try:
        obj = json.loads(text, parse_int=_parse_int)
    except EncodeInputError:
        raise
    except (ValueError, RecursionError) as e:  # json.JSONDecodeError is a ValueError
        raise EncodeInputError(f"not JSON: {_printable(str(e))}") from None
    if isinstance(obj, dict) and "summary" in obj:
        return None
    try:
        return encode(message_from_json(obj))
    except (ProtocolValueError, TypeError, OverflowError) as e:
        raise EncodeInputError(_printable(str(e))) from None


def _lines(f: BinaryIO) -> Iterator[bytes]:
    """The lines of ``f`` without their line ends; a longer line than MAX_LINE_BYTES is cut to one byte more
    (encode_line refuses it), and the input ends with an error after MAX_INPUT_BYTES."""
    total = 0
    while True:
        line = f.readline(MAX_LINE_BYTES + 2)
        if not line:
            return
        total += len(line)
        if total > MAX_INPUT_BYTES:
            raise EncodeInputError(f"the input is longer than {MAX_INPUT_BYTES} bytes")
        yield line.rstrip(b"\r\n")
        if len(line) > MAX_LINE_BYTES and not line.endswith(b"\n"):
            return  # cut: encode_line has refused it


def _open_in(path: str) -> BinaryIO:
    return sys.stdin.buffer if path == "-" else open(path, "rb")


def cmd_decode(path: str) -> int:
    d = Decoder()
    out = sys.stdout
    with _open_in(path) as f:
        while True:
            chunk = f.read(65536)
            if not chunk:
                break
            for msg in d.feed(chunk):
                out.write(json.dumps(msg.to_json(), separators=(",", ":")) + "\n")
    # a trailing partial frame is counted as dropped: the capture ended inside it
    d.reset()
    out.write(json.dumps({"summary": d.counters.as_dict()}, separators=(",", ":")) + "\n")
    return 0


def cmd_encode(path: str) -> int:
    frames = bytearray()
    lineno = 0
    with _open_in(path) as f:
        try:
            for lineno, line in enumerate(_lines(f), 1):  # noqa: B007 (lineno is reported below)
                frame = encode_line(line)
                if frame is not None:
                    frames += frame
        except EncodeInputError as e:
            print(f"line {max(lineno, 1)}: {e}", file=sys.stderr)
            return 2
    sys.stdout.buffer.write(frames)
    sys.stdout.buffer.flush()
    return 0


def main(argv: list[str] | None = None) -> int:
    p = _OneLineParser(prog="python -m firmware_protocol", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True, parser_class=_OneLineParser)
    pd = sub.add_parser("decode", help="decode a raw byte capture to JSON lines")
    pd.add_argument("file", nargs="?", default="-")
    pe = sub.add_parser("encode", help="encode JSON lines to frames")
    pe.add_argument("file", nargs="?", default="-")
    pv = sub.add_parser("vectors", help="rewrite the golden vectors")
    pv.add_argument("dir", nargs="?", default=None)
    sub.add_parser("schema", help="print the schema text and hash")
    a = p.parse_args(argv)
    try:
        if a.cmd == "decode":
            return cmd_decode(a.file)
        if a.cmd == "encode":
            return cmd_encode(a.file)
        if a.cmd == "vectors":
            from pathlib import Path

            from firmware_protocol.golden import VECTOR_DIR, write_vectors

            for path in write_vectors(Path(a.dir) if a.dir else VECTOR_DIR):
                print(path)
            return 0
    except OSError as e:
        where = e.filename or (a.dir if a.cmd == "vectors" else a.file)
        print(_printable(f"{where}: {e.strerror or e}"), file=sys.stderr)
        return 2
    print(schema_text(), end="")
    print(f"schema_hash 0x{SCHEMA_HASH:08x}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
