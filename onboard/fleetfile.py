"""Reading a fleet file (docs/design.md §5.3; docs/fleet-file.md): the file and its YAML, as untrusted input.

The core (:mod:`onboard.core.config`) takes plain data; this is the shell's part: a regular file of at most
:data:`MAX_FLEET_FILE_BYTES` (checked before reading: a pipe, a device such as /dev/zero or a directory is
refused), UTF-8, read by a safe YAML loader (no object construction, no duplicate keys) nested at most
:data:`MAX_YAML_DEPTH` deep and of at most :data:`MAX_YAML_NODES` nodes with aliases expanded. Every failure
is one :class:`onboard.core.config.FleetConfigError` naming the file, the line when it is known, the field
and what was expected, never a traceback. The shipped scenarios are ``onboard/scenarios/*.yaml``.

    cfg = load_scenario("paper-experiment")  # or load_scenario("my.yaml"), load_fleet("my.yaml")
"""

from __future__ import annotations

import importlib.resources
import os
import re
import stat
from collections.abc import Hashable
from importlib.resources.abc import Traversable
from pathlib import Path
from typing import Any

import yaml

from onboard.core.config import FleetConfig, FleetConfigError, parse_fleet

__all__ = [
    "MAX_FLEET_FILE_BYTES",
    "MAX_YAML_DEPTH",
    "MAX_YAML_NODES",
    "load_fleet",
    "load_scenario",
    "scenario_names",
]

MAX_FLEET_FILE_BYTES = 256 * 1024
"""A fleet file is a few kB (1000 robots: ~110 kB); larger files are refused by their size, before reading.
(PyYAML reads ~60 k values a second here: 1 MiB of them took 18 s.)"""
MAX_YAML_DEPTH = 32
"""Nesting depth of the YAML (a fleet file needs 6)."""
MAX_YAML_NODES = 50_000
"""YAML values (nodes) with aliases expanded: a four-robot fleet has about 200, 1000 robots about 15 000."""


class _Loader(yaml.SafeLoader):
    """yaml.SafeLoader (no object construction) that rejects duplicate keys and reads ``1e-3`` as a float
    (YAML 1.1, and so PyYAML, wants ``1.0e-3``).

    Untrusted text: nesting deeper than :data:`MAX_YAML_DEPTH` (PyYAML's composer recurses: RecursionError)
    and more than :data:`MAX_YAML_NODES` nodes with aliases expanded ("billion laughs") are refused while
    composing; a scalar that does not convert (an integer of 5000 digits, the date 2024-13-45) is a marked
    error, not a ValueError."""

    _depth: int = 0
    _total: int = 0  # nodes so far, aliases expanded
    _sizes: dict[int, int] | None = None  # id(node) -> its size, aliases expanded

    def compose_node(self, parent: yaml.Node | None, index: int) -> yaml.Node | None:
        if self._depth >= MAX_YAML_DEPTH:
            raise yaml.composer.ComposerError(
                None,
                None,
                f"nested deeper than {MAX_YAML_DEPTH} levels (a fleet file needs 6)",
                self.peek_event().start_mark,  # type: ignore[no-untyped-call]
            )
        self._depth += 1
        try:
            node = super().compose_node(parent, index)  # type: ignore[no-untyped-call]
        finally:
            self._depth -= 1
        if node is None:
            return None
        sizes = self._sizes if self._sizes is not None else {}
        self._sizes = sizes
        if id(node) in sizes:  # an alias: its anchor's node once more, all of it
            self._total += sizes[id(node)]
        else:  # a new node (its children are counted already)
            size = 1
            if isinstance(node, yaml.SequenceNode):
                size += sum(sizes.get(id(c), 1) for c in node.value)
            elif isinstance(node, yaml.MappingNode):
                size += sum(sizes.get(id(k), 1) + sizes.get(id(v), 1) for k, v in node.value)
            sizes[id(node)] = size
            self._total += 1
        if self._total > MAX_YAML_NODES:
            raise yaml.composer.ComposerError(
                None,
                None,
                f"more than {MAX_YAML_NODES} values, aliases expanded (a fleet file has hundreds)",
                node.start_mark,
            )
        return node

    def construct_object(self, node: yaml.Node, deep: bool = False) -> Any:
        try:
            return super().construct_object(node, deep=deep)
        except (ValueError, OverflowError) as e:
            what = " ".join(str(e).split(";")[0].split())[:120]  # (not the advice to raise the limit)
            raise yaml.constructor.ConstructorError(
                None, None, f"cannot read the value: {what}", node.start_mark
            ) from None

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        keys: set[Any] = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=True)
            if isinstance(key, Hashable) and key in keys:
                raise yaml.constructor.ConstructorError(
                    None, None, f"duplicate key {key!r}", key_node.start_mark
                )
            keys.add(key)
        return super().construct_mapping(node, deep=deep)


_Loader.yaml_implicit_resolvers = {k: list(v) for k, v in yaml.SafeLoader.yaml_implicit_resolvers.items()}
_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"),
)


def _parse_yaml(text: str, source: str) -> tuple[object, yaml.Node | None]:
    """The data and its node tree (for the lines of errors), composed once."""
    loader: _Loader | None = None
    try:
        loader = _Loader(text)  # a SafeLoader subclass; it checks the characters at once
        node: yaml.Node | None = loader.get_single_node()  # type: ignore[no-untyped-call]
        data = None if node is None else loader.construct_document(node)  # type: ignore[no-untyped-call]
        return data, node
    except yaml.MarkedYAMLError as e:
        mark = e.problem_mark or e.context_mark
        where = f"{source}:{mark.line + 1}:{mark.column + 1}" if mark else source
        what = " ".join(" ".join(str(s).split()) for s in (e.context, e.problem) if s)
        raise FleetConfigError(f"{where}: YAML syntax error: {what}") from None
    except yaml.YAMLError as e:  # e.g. a ReaderError: a control character
        raise FleetConfigError(f"{source}: YAML error: {' '.join(str(e).split())}") from None
    except RecursionError:  # not expected (the depth is bounded): a last line of defence
        raise FleetConfigError(f"{source}: YAML nested too deeply") from None
    finally:
        if loader is not None:
            loader.dispose()  # type: ignore[no-untyped-call]


_FILE_KINDS = (
    (stat.S_ISDIR, "a directory"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
    (stat.S_ISFIFO, "a pipe"),
    (stat.S_ISSOCK, "a socket"),
)


def _read_fleet_file(p: Path) -> str:
    """The text of a regular file of at most MAX_FLEET_FILE_BYTES, UTF-8; else a FleetConfigError. Opened
    without blocking (a FIFO would wait for a writer) and checked before reading (/dev/zero never ends)."""
    try:
        fd = os.open(p, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOCTTY", 0))
    except OSError as e:
        raise FleetConfigError(f"{p}: cannot read the fleet file: {e.strerror or e}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            kind = next((k for test, k in _FILE_KINDS if test(st.st_mode)), "not a file")
            raise FleetConfigError(f"{p}: expected a regular file (a fleet file), got {kind}")
        if st.st_size > MAX_FLEET_FILE_BYTES:
            raise FleetConfigError(
                f"{p}: expected a fleet file of at most {MAX_FLEET_FILE_BYTES} bytes, got {st.st_size} bytes"
            )
        chunks: list[bytes] = []
        left = MAX_FLEET_FILE_BYTES + 1
        while left > 0:
            chunk = os.read(fd, left)
            if not chunk:
                break
            chunks.append(chunk)
            left -= len(chunk)
    except OSError as e:
        raise FleetConfigError(f"{p}: cannot read the fleet file: {e.strerror or e}") from None
    finally:
        os.close(fd)
    data = b"".join(chunks)
    if len(data) > MAX_FLEET_FILE_BYTES:  # it grew while being read
        raise FleetConfigError(f"{p}: expected a fleet file of at most {MAX_FLEET_FILE_BYTES} bytes")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise FleetConfigError(
            f"{p}: cannot read the fleet file: not UTF-8 text ({e.reason} at byte {e.start})"
        ) from None


def load_fleet(path: str | Path) -> FleetConfig:
    """Read and validate a fleet file (untrusted: only :class:`FleetConfigError` is raised)."""
    p = Path(path)
    return _load_text(_read_fleet_file(p), str(p))


def _load_text(text: str, source: str) -> FleetConfig:
    """YAML text to a fleet; errors as parse_fleet's, with the line of the offending field when it is found:
    ``<source>:<line>: <field path>: <what was expected>``."""
    data, root = _parse_yaml(text, source)
    try:
        return parse_fleet(data, source)
    except FleetConfigError as e:
        line = _line_of(root, e.field_path)
        if line is None:
            raise
        more = [f"line {n}: {what}" if (n := _line_of(root, path)) else what for path, what in e.problems[1:]]
        tail = f" (and {len(more)} more: {'; '.join(more)})" if more else ""
        raise FleetConfigError(
            f"{source}:{line}: {e.problem}{tail}", e.field_path, e.problem, e.problems
        ) from None


def _line_of(root: yaml.Node | None, path: str) -> int | None:
    """The 1-based line of the YAML node at a field path like ``robots[2].initial_pose`` (or of the deepest
    node on the way there: a missing key is reported at its parent)."""
    if not path:
        return None
    node = root
    line = None
    for token in re.findall(r"[^.\[\]]+|\[\d+\]", path):
        if isinstance(node, yaml.SequenceNode) and token.startswith("["):
            k = int(token[1:-1])
            if k >= len(node.value):
                break
            node = node.value[k]
            line = node.start_mark.line + 1
        elif isinstance(node, yaml.MappingNode):
            found = [
                (kn, vn) for kn, vn in node.value if isinstance(kn, yaml.ScalarNode) and kn.value == token
            ]
            if not found:
                break
            key_node, node = found[0]
            line = key_node.start_mark.line + 1
        else:
            break
    return line


def _scenario_dir() -> Traversable:
    return importlib.resources.files("onboard") / "scenarios"


def scenario_names() -> list[str]:
    """The scenarios shipped with the package (``onboard/scenarios/*.yaml``), sorted."""
    return sorted(e.name[: -len(".yaml")] for e in _scenario_dir().iterdir() if e.name.endswith(".yaml"))


def load_scenario(name_or_path: str) -> FleetConfig:
    """A shipped scenario by name (e.g. ``paper-experiment``), else a fleet file path."""
    if name_or_path in scenario_names():
        res = _scenario_dir() / f"{name_or_path}.yaml"
        source = f"scenario {name_or_path}"
        return _load_text(res.read_text(encoding="utf-8"), source)
    if Path(name_or_path).is_file():
        return load_fleet(name_or_path)
    raise FleetConfigError(
        f"{name_or_path}: neither a shipped scenario ({', '.join(scenario_names())}) nor a fleet file"
    )
