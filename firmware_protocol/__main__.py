"""Command line for debugging captures (SPEC.md §12).

python -m firmware_protocol decode [FILE|-]     raw bytes -> JSON lines, then {"summary": ...}
python -m firmware_protocol encode [FILE|-]     JSON lines (as decode prints them) -> frames on stdout
python -m firmware_protocol vectors [DIR]       rewrite the golden vectors
python -m firmware_protocol schema              print the schema text and its hash
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import BinaryIO

from firmware_protocol.codec import Decoder, encode
from firmware_protocol.messages import SCHEMA_HASH, ProtocolValueError, message_from_json, schema_text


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
    with _open_in(path) as f:
        for lineno, line in enumerate(f, 1):
            text = line.strip()
            if not text or text.startswith(b"#"):
                continue
            try:
                obj = json.loads(text)
            except json.JSONDecodeError as e:
                print(f"line {lineno}: not JSON: {e}", file=sys.stderr)
                return 2
            if isinstance(obj, dict) and "summary" in obj:
                continue
            try:
                frames += encode(message_from_json(obj))
            except ProtocolValueError as e:
                print(f"line {lineno}: {e}", file=sys.stderr)
                return 2
    sys.stdout.buffer.write(frames)
    sys.stdout.buffer.flush()
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m firmware_protocol", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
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
    except OSError as e:
        print(f"{e.filename or a.file}: {e.strerror or e}", file=sys.stderr)
        return 2
    if a.cmd == "vectors":
        from pathlib import Path

        from firmware_protocol.golden import VECTOR_DIR, write_vectors

        for path in write_vectors(Path(a.dir) if a.dir else VECTOR_DIR):
            print(path)
        return 0
    print(schema_text(), end="")
    print(f"schema_hash 0x{SCHEMA_HASH:08x}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
