"""Per-tick recording of one robot, and the one reader of every recording (daemon, simulator, HIL, ground
station; docs/recording.md).

Two formats, chosen by the file name:

- ``*.mcap`` (the default): MCAP with JSON messages on JSON-schema channels (Foxglove opens it), zstd-
  compressed chunks, one chunk written out at least every :data:`FLUSH_EVERY_S` (a daemon killed with
  SIGKILL leaves a file readable up to its last chunk), size-based rotation (``recording.max_bytes``: the
  next file is ``<stem>-0001.mcap``, then ``-0002`` ...; each one complete with its schemas, channels and
  metadata). Channels, for robot k: ``/robot<k>/tick`` every tick (state machine, estimated state, torques,
  the leader's reference or the follower's controller quantities, ρ and the funnel bounds, the tick's
  lateness and dt, the neighbours' ages), ``/robot<k>/health`` and ``/robot<k>/estimator`` every
  :data:`HEALTH_EVERY` ticks (the worst lateness and dt since the previous one, overruns, link and bus
  counters; the estimator's own state and counters); the simulator and the HIL mock add
  ``/robot<k>/truth`` (the plant's true state); ``onboard-ctl record`` writes ``/bus/robot<k>/state``,
  ``/status``, ``/health``, ``/halt`` and ``/bus/cmd`` (onboard/ctl_record.py). :data:`SCHEMAS` are the
  channels' JSON schemas (the same in every file).
- ``*.jsonl``: the simulator's trace format (hil_mock/report.py): the first line ``{"meta": {...}}``, every
  further line one tick as a flat object, ``null`` for "not recorded".

The daemon's row is one flat list of floats in the order of :func:`columns` (the simulator's trace names,
``<k>.x_m`` ...); the control tick only appends it to a batch handed over every ``BATCH`` rows to a
background thread, which splits it into the channels' messages and writes them. :func:`read` gives any
recording (either format, its rotated files included) back as those flat rows; :func:`read_mcap` gives the
channels' messages; :func:`merge` joins several robots' recordings into one fleet trace.
"""

from __future__ import annotations

import json
import math
import operator
import os
import queue
import re
import struct
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Protocol

from onboard.core.formation import AXES
from onboard.core.laws import FOLLOWER_RECORDED, RECORDED_COLUMNS
from onboard.core.model import WHEELS

BATCH = 25
FLUSH_EVERY_S = 1.0
"""A chunk is written out (and the file flushed) at least this often: what a SIGKILL can lose."""
CHUNK_BYTES = 256 * 1024
"""Uncompressed chunk size beyond which a chunk is written out earlier."""
HEALTH_EVERY = 10
"""``/health`` and ``/estimator`` are written every this many ticks (10 Hz at 100 Hz; ``/tick`` every tick,
with the tick's own lateness, dt and neighbour ages); the daemon samples the link's counters at that rate."""
METADATA_NAME = "formation"
"""The MCAP metadata record holding the recording's ``meta`` (as JSON, key ``meta``)."""
SCHEMA_ENCODING = "jsonschema"
_MAGIC = b"\x89MCAP0\r\n"
_NUMBER_TYPES = frozenset((float, int))
_ENCODE = json.JSONEncoder(check_circular=False, separators=(",", ":")).encode
"""The messages' JSON: compact (smaller before and after compression), no cycle check (flat objects)."""
MESSAGE_ENCODING = "json"

# ------------------------------------------------------------------------------------------- channels

_NUM = ["number", "null"]
_INT = ["integer", "null"]


def _props(fields: Mapping[str, tuple[list[str], str]]) -> dict[str, Any]:
    return {n: {"type": t, "description": d} for n, (t, d) in fields.items()}


_TIME = {
    "t_s": (_NUM, "the fleet's time, s since the start (null before a start is scheduled)"),
    "unix_s": (_NUM, "wall time of the tick, s since the Unix epoch"),
}
_STATE = {
    "x_m": (_NUM, "head point x, m"),
    "y_m": (_NUM, "head point y, m"),
    "yaw_rad": (_NUM, "heading, rad"),
    "v_mps": (_NUM, "speed, m/s"),
    "omega_radps": (_NUM, "yaw rate, rad/s"),
}
_TORQUES = {f"tau_{w}_nm": (_NUM, f"wheel torque {w}, N·m") for w in WHEELS}
TICK_FIELDS: dict[str, tuple[list[str], str]] = {
    **_TIME,
    "state": (_NUM, "state machine state, its number (onboard.core.statemachine.State)"),
    **{k: (t, f"{d} (the robot's estimate)") for k, (t, d) in _STATE.items()},
    "frame_yaw_rad": (_NUM, "formation frame heading θ_F, rad"),
    **_TORQUES,
    "ref_v_mps": (_NUM, "the leader's reference speed, m/s (leader)"),
    "ref_omega_radps": (_NUM, "the leader's reference yaw rate, rad/s (leader)"),
    **{
        RECORDED_COLUMNS[q].format(a=a): (_NUM, f"{q} on axis {a} (follower)")
        for q in FOLLOWER_RECORDED
        for a in AXES
    },
    "rho_m": (_NUM, "the funnel ρ(t), m (follower)"),
    "eta_max_m": (_NUM, "upper funnel bound of η: ρ, m"),
    "eta_min_m": (_NUM, "lower funnel bound of η: -k_η ρ, m"),
    **{f"k_s_{a}": (_NUM, f"the effective k_s of axis {a}") for a in AXES},
    **{f"S_max_{a}": (_NUM, f"upper bound of S_{a}: k_s ρ") for a in AXES},
    **{f"S_min_{a}": (_NUM, f"lower bound of S_{a}: -k_s k_η ρ") for a in AXES},
    **{f"margin_{a}": (_NUM, f"least normalised funnel margin of the true η_{a} (sim)") for a in AXES},
    "lateness_us": (_NUM, "the control loop's wake-up lateness of this tick, µs"),
    "dt_s": (_NUM, "measured period of this tick, s"),
}
HEALTH_FIELDS: dict[str, tuple[list[str], str]] = {
    **_TIME,
    "lateness_max_us": (_NUM, "the largest wake-up lateness since the previous health message, µs"),
    "dt_max_s": (_NUM, "the longest tick period since the previous health message, s"),
    "overruns": (_INT, "ticks whose work ran past the next deadline, so far"),
    "skipped": (_INT, "whole periods skipped, so far"),
    "frames_in": (_INT, "serial frames received (sampled every few ticks)"),
    "crc_errors": (_INT, "serial CRC errors (sampled every few ticks)"),
    "resyncs": (_INT, "serial decoder resyncs (sampled every few ticks)"),
    "reconnects": (_INT, "serial reconnects (sampled every few ticks)"),
    "tx_dropped": (_INT, "serial sends refused (sampled every few ticks)"),
    "states_received": (_INT, "neighbour states received from Zenoh"),
    "states_dropped": (_INT, "neighbour states dropped before the loop drained them"),
    "states_rejected": (_INT, "neighbour states rejected by the cache"),
}
ESTIMATOR_FIELDS: dict[str, tuple[list[str], str]] = {
    **_TIME,
    "mcu_t_s": (_NUM, "MCU time of the last frame, s since the first frame"),
    "gyro_bias_radps": (_NUM, "calibrated plus tracked yaw-rate bias, rad/s"),
    "slip": (_NUM, "estimated skid-steer slip s"),
    "frames": (_INT, "telemetry frames seen"),
    "rejected": (_INT, "frames rejected"),
    "gaps": (_INT, "accepted frames later than 1.5 telemetry periods"),
    "frames_lost": (_INT, "frames the gaps imply"),
}
TRUTH_FIELDS: dict[str, tuple[list[str], str]] = {
    **_TIME,
    **{k: (t, f"{d} (the plant's true state)") for k, (t, d) in _STATE.items()},
    **{k: (t, f"{d} (applied)") for k, (t, d) in _TORQUES.items()},
    "armed": (_INT, "the motor board armed (1) or not (0)"),
}
GROUND_STATE_FIELDS: dict[str, tuple[list[str], str]] = {
    "robot_id": (_INT, "sender"),
    "seq": (_INT, "sender's sequence number"),
    "stamp_unix_s": (_NUM, "sender's wall time"),
    **{k: (t, f"{d} (published)") for k, (t, d) in _STATE.items()},
    "frame_yaw_rad": (_NUM, "formation frame heading θ_F, rad"),
    "frame_omega_radps": (_NUM, "formation frame yaw rate, rad/s"),
    "status": (_INT, "sender's state machine state"),
    "boot_id": (_INT, "sender's boot id"),
}


def _schema(title: str, fields: Mapping[str, tuple[list[str], str]], ages: bool = False) -> dict[str, Any]:
    s: dict[str, Any] = {"title": title, "type": "object", "properties": _props(fields)}
    if ages:
        s["patternProperties"] = {
            r"^age_[0-9]+_s$": {"type": _NUM, "description": "age of in-neighbour j's state, s"}
        }
    return s


_OPEN_OBJECT: dict[str, Any] = {"type": "object", "additionalProperties": True}
SCHEMAS: dict[str, dict[str, Any]] = {
    "tick": _schema("formation.Tick", TICK_FIELDS, ages=True),
    "health": _schema("formation.Health", HEALTH_FIELDS),
    "estimator": _schema("formation.Estimator", ESTIMATOR_FIELDS),
    "truth": _schema("formation.Truth", TRUTH_FIELDS),
    "state": _schema("formation.State", GROUND_STATE_FIELDS),
    "status": {"title": "formation.Status", **_OPEN_OBJECT},
    "halt": {"title": "formation.Halt", **_OPEN_OBJECT},
    "cmd": {"title": "formation.Command", **_OPEN_OBJECT},
}
"""Channel kind -> its JSON schema (schema name: the ``title``)."""
_HEALTH_COLS = set(HEALTH_FIELDS) - set(_TIME) - {"lateness_max_us", "dt_max_s"}
_AGE = re.compile(r"^age_[0-9]+_s$")
_TOPIC = re.compile(r"^/robot([0-9]+)/([a-z_]+)$")


def topic(robot_id: int, kind: str) -> str:
    """The channel of robot ``robot_id``: ``/robot<id>/<kind>``."""
    return f"/robot{robot_id}/{kind}"


def parse_topic(name: str) -> tuple[int, str] | None:
    """(robot id, kind) of ``/robot<id>/<kind>``, or None."""
    m = _TOPIC.match(name)
    return (int(m.group(1)), m.group(2)) if m else None


# ------------------------------------------------------------------------------------------- columns


def columns(robot_id: int, role: str, in_neighbours: Sequence[int]) -> list[str]:
    """The daemon's row, in order: the simulator's trace names (``<k>.x_m`` ...), then health and
    estimator columns (``<k>.est_*``). Which channel each goes to: :func:`route`."""
    k = robot_id
    cols = ["t_s", "unix_s", f"{k}.state"]
    cols += [f"{k}.{n}" for n in ("x_m", "y_m", "yaw_rad", "v_mps", "omega_radps", "frame_yaw_rad")]
    cols += [f"{k}.tau_{w}_nm" for w in WHEELS]
    if role == "leader":
        cols += ["ref.v_mps", "ref.omega_radps"]
    else:
        for q in FOLLOWER_RECORDED:  # the daemon writes StepOutput's eta, s, xi, delta_hat, u in this order
            cols += [f"{k}." + RECORDED_COLUMNS[q].format(a=a) for a in AXES]
        cols.append(f"{k}.rho_m")
        cols += [f"{k}.k_s_{a}" for a in AXES]
    cols += [f"{k}.age_{j}_s" for j in in_neighbours]
    cols += [f"{k}.lateness_us", f"{k}.dt_s"]
    cols += [f"{k}.{n}" for n in ("overruns", "skipped", "states_received", "states_dropped")]
    cols += [f"{k}.states_rejected"]
    cols += [f"{k}.{n}" for n in ("frames_in", "crc_errors", "resyncs", "reconnects", "tx_dropped")]
    cols += [f"{k}.est_{n}" for n in ESTIMATOR_FIELDS if n not in _TIME]
    return cols


def route(robot_id: int, name: str) -> tuple[str, str] | None:
    """(channel kind, field) of a flat column of robot ``robot_id``; None for ``t_s`` and ``unix_s``
    (in every channel) and for other robots' columns."""
    if name.startswith("ref."):
        return "tick", "ref_" + name[4:]
    head = f"{robot_id}."
    if not name.startswith(head):
        return None
    f = name[len(head) :]
    if f.startswith("est_"):
        return "estimator", f[4:]
    if f in _HEALTH_COLS:
        return "health", f
    return "tick", f


def column_of(robot_id: int, kind: str, f: str) -> str:
    """The flat column of a channel's field (the inverse of :func:`route`)."""
    if f in _TIME:
        return f
    if kind == "tick" and f.startswith("ref_"):
        return "ref." + f[4:]
    if kind == "estimator":
        return f"{robot_id}.est_{f}"
    if kind == "truth":
        return f"{robot_id}.{f}"
    return f"{robot_id}.{f}"


# ------------------------------------------------------------------------------------------- MCAP writer


def _clean(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


class McapSink:
    """An MCAP file (or a rotated series of them) of JSON messages on JSON-schema channels.

    Not thread-safe: one writer. ``max_bytes``: start the next file (``<stem>-0001.mcap`` ...) once this
    one is that large (checked whenever a chunk is written out, so a file exceeds it by up to one chunk).
    :meth:`tick` writes the chunk out when ``flush_every_s`` passed since the last one."""

    def __init__(
        self,
        path: str | Path,
        meta: Mapping[str, Any],
        max_bytes: int | None = None,
        flush_every_s: float = FLUSH_EVERY_S,
        chunk_bytes: int = CHUNK_BYTES,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        from mcap.writer import CompressionType, Writer

        self._Writer = Writer
        self._zstd = CompressionType.ZSTD
        self.path = Path(path)
        self.paths: list[Path] = []
        self.meta = dict(meta)
        self.max_bytes = max_bytes
        self.flush_every_s = flush_every_s
        self.chunk_bytes = chunk_bytes
        self._clock = clock
        self._channels: list[tuple[str, str]] = []  # our id -> (topic, kind)
        self._ids: list[int] = []  # our id -> the current file's channel id
        self._schema_ids: dict[str, int] = {}
        self.messages = 0
        self._open()

    def _open(self) -> None:
        n = len(self.paths)
        p = self.path if n == 0 else self.path.with_name(f"{self.path.stem}-{n:04d}{self.path.suffix}")
        self._fh: IO[bytes] = open(p, "wb")  # noqa: SIM115 (closed in close() or at rotation)
        self.paths.append(p)
        w = self._Writer(self._fh, chunk_size=self.chunk_bytes, compression=self._zstd)
        w.start(profile="", library="formation-onboard")
        w.add_metadata(METADATA_NAME, {"meta": json.dumps(self.meta), "part": str(n)})
        self._w = w
        self._schema_ids = {}
        self._ids = [self._register(t, kind) for t, kind in self._channels]
        self._w.flush()  # type: ignore[no-untyped-call]  # the header on disk: a readable file from now on
        self._last_flush = self._clock()

    def _register(self, topic_name: str, kind: str) -> int:
        sid = self._schema_ids.get(kind)
        if sid is None:
            s = SCHEMAS[kind]
            sid = self._w.register_schema(s["title"], SCHEMA_ENCODING, json.dumps(s).encode())
            self._schema_ids[kind] = sid
        return int(self._w.register_channel(topic_name, MESSAGE_ENCODING, sid))

    def channel(self, topic_name: str, kind: str) -> int:
        """Register a channel (schema :data:`SCHEMAS` [kind]); returns its id for :meth:`write`."""
        self._channels.append((topic_name, kind))
        self._ids.append(self._register(topic_name, kind))
        self._w.flush()  # type: ignore[no-untyped-call]  # written out at once (no chunk is open)
        return len(self._channels) - 1

    def write(self, channel: int, log_time_ns: int, data: bytes) -> None:
        self._w.add_message(self._ids[channel], log_time_ns, data, log_time_ns)
        self.messages += 1

    def write_obj(self, channel: int, log_time_ns: int, obj: Mapping[str, Any]) -> None:
        self.write(channel, log_time_ns, json.dumps({k: _clean(v) for k, v in obj.items()}).encode())

    def tick(self) -> None:
        """Write the chunk out if ``flush_every_s`` passed; rotate if the file reached ``max_bytes``."""
        if self._clock() - self._last_flush >= self.flush_every_s:
            self.flush()

    def flush(self) -> None:
        self._w.flush()  # type: ignore[no-untyped-call]
        self._last_flush = self._clock()
        if self.max_bytes is not None and self._fh.tell() >= self.max_bytes:
            self._w.finish()  # type: ignore[no-untyped-call]
            self._fh.close()
            self._open()

    def close(self) -> None:
        self._w.finish()  # type: ignore[no-untyped-call]
        self._fh.close()


# ------------------------------------------------------------------------------------------- recorders


class Recorder(Protocol):
    """What the daemon's tick uses."""

    rows: int
    errors: int

    def record(self, values: Sequence[float | None]) -> None: ...

    def close(self) -> None: ...


_STOP = object()


def below_creator() -> int | None:
    """Put the calling thread one real-time priority below the one it inherited (SCHED_FIFO or SCHED_RR,
    priority > 1); returns the new priority, or None where nothing changed (not real-time, or not permitted).

    The recorder's writer runs this first. SCHED_FIFO does not share a CPU between equal priorities: at the
    control loop's own priority, a batch (up to about a millisecond of work every ``BATCH`` ticks) kept the
    CPU from the other daemons' ticks on a shared host until it was done. One below, any control loop that
    wakes takes the CPU from it at once, and it still runs before everything that is not real-time
    (docs/daemon.md, "Scheduling")."""
    try:
        policy = os.sched_getscheduler(0)
        if policy not in (os.SCHED_FIFO, os.SCHED_RR):
            return None
        prio = os.sched_getparam(0).sched_priority
        if prio <= 1:
            return None
        os.sched_setscheduler(0, policy, os.sched_param(prio - 1))
    except (OSError, AttributeError):  # not Linux, or not permitted: the inherited priority stays
        return None
    return prio - 1


class _Threaded:
    """Rows queued from the control tick, batched; a thread writes them (:meth:`_write_batch`)."""

    def __init__(self, names: Sequence[str]) -> None:
        self.names = list(names)
        self.rows = 0
        self.errors = 0
        self._q: queue.SimpleQueue[object] = queue.SimpleQueue()
        self._batch: list[tuple[float | None, ...]] = []
        self._closed = False
        self._thread = threading.Thread(target=self._writer, name="recorder", daemon=True)

    def record(self, values: Sequence[float | None]) -> None:
        """One row, values in the order of ``names`` (None or NaN: not recorded). Cheap: only queues."""
        if not self._closed:
            self._batch.append(tuple(values))
            self.rows += 1
            if len(self._batch) >= BATCH:
                self._q.put(self._batch)
                self._batch = []

    def _writer(self) -> None:
        below_creator()
        while True:
            item = self._q.get()
            if item is _STOP:
                break
            assert isinstance(item, list)
            try:
                self._write_batch(item)
            except (OSError, ValueError):
                self.errors += 1

    def _write_batch(self, rows: list[tuple[float | None, ...]]) -> None:
        raise NotImplementedError

    def _finish(self) -> None:
        raise NotImplementedError

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._batch:
            self._q.put(self._batch)
            self._batch = []
        self._q.put(_STOP)
        self._thread.join(timeout=2.0)
        try:
            self._finish()
        except (OSError, ValueError):
            self.errors += 1


class JsonlRecorder(_Threaded):
    """The simulator's trace format: JSON lines (``--record X.jsonl``)."""

    def __init__(self, path: str | Path, names: Sequence[str], meta: Mapping[str, Any]) -> None:
        super().__init__(names)
        self.path = Path(path)
        self._fh: IO[str] = open(self.path, "w", encoding="utf-8")  # noqa: SIM115 (closed in close())
        self._fh.write(json.dumps({"meta": dict(meta)}) + "\n")
        self._fh.flush()
        self._thread.start()

    def _write_batch(self, rows: list[tuple[float | None, ...]]) -> None:
        names = self.names
        lines = []
        for values in rows:
            row = {n: _clean(v) for n, v in zip(names, values, strict=True)}
            lines.append(json.dumps(row) + "\n")
        self._fh.write("".join(lines))
        self._fh.flush()

    def _finish(self) -> None:
        self._fh.close()


class McapRecorder(_Threaded):
    """The daemon's MCAP recording: each row split into ``/robot<k>/tick``, ``/health`` and ``/estimator``
    messages (log time: the row's ``unix_s``); ρ's funnel bounds added from ``meta['k_eta']``."""

    def __init__(
        self,
        path: str | Path,
        names: Sequence[str],
        meta: Mapping[str, Any],
        max_bytes: int | None = None,
        flush_every_s: float = FLUSH_EVERY_S,
    ) -> None:
        super().__init__(names)
        self.path = Path(path)
        rid = int(meta["robot_id"])
        self._sink = McapSink(path, meta, max_bytes=max_bytes, flush_every_s=flush_every_s)
        self.paths = self._sink.paths
        self._k_eta = float(meta.get("k_eta", math.nan))
        by_kind: dict[str, list[tuple[str, int]]] = {}
        for i, n in enumerate(self.names):
            r = route(rid, n)
            if r is not None:
                by_kind.setdefault(r[0], []).append((r[1], i))
        self._unix = self.names.index("unix_s")
        t_idx = self.names.index("t_s")
        self._plan: list[tuple[int, list[tuple[str, int]]]] = []
        for kind in ("tick", "health", "estimator"):
            if kind in by_kind:
                ch = self._sink.channel(topic(rid, kind), kind)
                self._plan.append((ch, [("t_s", t_idx), ("unix_s", self._unix), *by_kind[kind]]))
        late, dt = f"{rid}.lateness_us", f"{rid}.dt_s"
        self._late = self.names.index(late) if late in self.names else None
        self._dt = self.names.index(dt) if dt in self.names else None
        self._late_max = self._dt_max = -math.inf
        self._n = 0
        self._rho = self.names.index(f"{rid}.rho_m") if f"{rid}.rho_m" in self.names else None
        ks = [f"{rid}.k_s_{a}" for a in AXES]
        self._ks = [self.names.index(n) for n in ks] if all(n in self.names for n in ks) else None
        # The tick message of a row whose fields are all finite numbers (nearly every row) as one %-format:
        # the JSON the encoder writes (its key spellings, float.__repr__ / int.__repr__ for the values).
        tick_plan = self._plan[0][1] if self._plan else []
        keys = [f for f, _ in tick_plan]
        bound_keys = {"eta_max_m", "eta_min_m"} | {f"S_{m}_{a}" for m in ("max", "min") for a in AXES}
        self._tick_fast: tuple[Callable[[Sequence[Any]], Any], str] | None = None
        if len(keys) >= 2 and not bound_keys & set(keys):
            form = ",".join(json.dumps(k).replace("%", "%%") + ":%r" for k in keys)
            self._tick_fast = (operator.itemgetter(*(i for _, i in tick_plan)), "{" + form + "}")
        self._thread.start()

    def _bounds(self, values: tuple[float | None, ...]) -> dict[str, float | None]:
        assert self._rho is not None
        rho = values[self._rho]
        if rho is None or not math.isfinite(rho):
            return {}
        k_eta = self._k_eta
        out: dict[str, float | None] = {"eta_max_m": rho, "eta_min_m": -k_eta * rho}
        if self._ks is not None:
            for a, q in zip(AXES, self._ks, strict=True):
                ks = values[q]
                if ks is not None:
                    out[f"S_max_{a}"] = ks * rho
                    out[f"S_min_{a}"] = -ks * k_eta * rho
        return out

    def _write_batch(self, rows: list[tuple[float | None, ...]]) -> None:
        sink = self._sink
        dumps = _ENCODE
        isfinite = math.isfinite
        unix = self._unix
        tick_ch, tick_plan = self._plan[0]
        slow = self._plan[1:]
        li, di = self._late, self._dt
        fast = self._tick_fast
        for values in rows:
            u = values[unix]
            t_ns = int(u * 1e9) if u is not None and isfinite(u) else 0
            text = None
            if fast is not None:
                vals = fast[0](values)
                try:  # plain finite numbers only (a NaN or an infinity makes the sum non-finite)
                    if _NUMBER_TYPES.issuperset(map(type, vals)) and isfinite(sum(vals)):
                        text = fast[1] % vals
                except OverflowError:  # a sum beyond the float range: the general way
                    text = None
            if text is None:
                obj: dict[str, float | None] = {}
                for f, i in tick_plan:
                    v = values[i]
                    if v is not None and (isfinite(v) or not isinstance(v, float)):
                        obj[f] = v
                if self._rho is not None:
                    obj.update(self._bounds(values))
                text = dumps(obj)
            elif self._rho is not None and (bounds := self._bounds(values)):
                text = text[:-1] + "," + dumps(bounds)[1:]  # what the encoder writes for the merged dict
            sink.write(tick_ch, t_ns, text.encode())
            if li is not None and (lv := values[li]) is not None and lv > self._late_max:
                self._late_max = lv
            if di is not None and (dv := values[di]) is not None and dv > self._dt_max:
                self._dt_max = dv
            if self._n % HEALTH_EVERY == 0:  # health and estimator: every HEALTH_EVERY ticks
                for ch, plan in slow:
                    obj = {}
                    for f, i in plan:
                        v = values[i]
                        if v is not None and (isfinite(v) or not isinstance(v, float)):
                            obj[f] = v
                    if ch == slow[0][0] and self._late_max > -math.inf:
                        obj["lateness_max_us"] = self._late_max
                        obj["dt_max_s"] = self._dt_max
                    sink.write(ch, t_ns, dumps(obj).encode())
                self._late_max = self._dt_max = -math.inf
            self._n += 1
        sink.tick()

    def _finish(self) -> None:
        self._sink.close()


def open_recorder(
    path: str | Path, names: Sequence[str], meta: Mapping[str, Any], max_bytes: int | None = None
) -> Recorder:
    """JSON lines for ``*.jsonl``, MCAP otherwise."""
    if str(path).endswith(".jsonl"):
        return JsonlRecorder(path, names, meta)
    return McapRecorder(path, names, meta, max_bytes=max_bytes)


# ------------------------------------------------------------------------------------------- reader


class RecordingError(ValueError):
    """A file that is not a recording (neither MCAP nor JSON lines), or unreadable from its start."""


@dataclass
class Recording:
    """What :func:`read_mcap` read: ``meta`` (the first file's, updated by the others), per channel its
    schema name and its messages ``(log_time_ns, object)`` in file order; ``truncated``: a file ended inside
    a record (no footer: a killed writer), everything before it was read."""

    meta: dict[str, Any] = field(default_factory=dict)
    schemas: dict[str, str] = field(default_factory=dict)
    messages: dict[str, list[tuple[int, dict[str, Any]]]] = field(default_factory=dict)
    truncated: bool = False
    paths: list[Path] = field(default_factory=list)


def recording_files(path: str | Path) -> list[Path]:
    """A recording's files: a directory's ``*.mcap`` (sorted), or one file followed by its rotations
    (``<stem>-0001.mcap`` ...)."""
    p = Path(path)
    if p.is_dir():
        return sorted(p.glob("*.mcap"))
    rotated = sorted(p.parent.glob(f"{p.stem}-[0-9][0-9][0-9][0-9]{p.suffix}"))
    return [p, *rotated]


def read_mcap(paths: str | Path | Iterable[str | Path]) -> Recording:
    """Every message of one or more MCAP files, non-strict: a file without footer (its writer killed) is read
    up to its last complete chunk."""
    from mcap.exceptions import McapError
    from mcap.records import Channel, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader

    if isinstance(paths, (str, Path)):
        paths = [paths]
    rec = Recording()
    for p in paths:
        p = Path(p)
        rec.paths.append(p)
        schemas: dict[int, str] = {}
        channels: dict[int, str] = {}
        with open(p, "rb") as fh:
            head = fh.read(8)
            if len(head) < 8 and _MAGIC.startswith(head):
                rec.truncated = True  # killed before its header was out: an empty recording
                continue
            if head != _MAGIC:
                raise RecordingError(f"{p}: not an MCAP file")
            fh.seek(0)
            reader = StreamReader(fh, validate_crcs=False)
            try:
                for r in reader.records:
                    if isinstance(r, Message):
                        name = channels.get(r.channel_id)
                        if name is not None:
                            obj = json.loads(r.data)
                            rec.messages.setdefault(name, []).append((r.log_time, obj))
                    elif isinstance(r, Channel):
                        channels[r.id] = r.topic
                        rec.schemas[r.topic] = schemas.get(r.schema_id, "")
                        rec.messages.setdefault(r.topic, [])
                    elif isinstance(r, Schema):
                        schemas[r.id] = r.name
                    elif isinstance(r, Metadata) and r.name == METADATA_NAME:
                        with _suppress_json():
                            m = json.loads(r.metadata.get("meta", "{}"))
                            if isinstance(m, dict):
                                for k, v in m.items():
                                    rec.meta.setdefault(k, v)
            except (McapError, struct.error, EOFError, ValueError, OSError, RuntimeError) as e:
                if isinstance(e, json.JSONDecodeError):
                    raise RecordingError(f"{p}: a message is not JSON: {e.msg}") from None
                rec.truncated = True  # zstd's errors are RuntimeError subclasses (ZstdError)
    return rec


class _suppress_json:
    def __enter__(self) -> None:
        return None

    def __exit__(self, et: Any, ev: Any, tb: Any) -> bool:
        return et is not None and issubclass(et, ValueError)


def robot_rows(
    rec: Recording, robot_id: int, kinds: Sequence[str] = ("tick", "health", "estimator")
) -> list[dict[str, Any]]:
    """One robot's flat rows (the daemon's columns, :func:`column_of`), one per log time, in time order."""
    grid: dict[int, dict[str, Any]] = {}
    for kind in kinds:
        for lt, obj in rec.messages.get(topic(robot_id, kind), ()):
            row = grid.setdefault(lt, {})
            for f, v in obj.items():
                row[column_of(robot_id, kind, f)] = v
    return [grid[k] for k in sorted(grid)]


def robots_in(rec: Recording, kind: str = "tick") -> list[int]:
    out = []
    for name in rec.messages:
        pt = parse_topic(name)
        if pt is not None and pt[1] == kind:
            out.append(pt[0])
    return sorted(out)


def _read_jsonl(path: Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    meta: dict[str, Any] = {}
    rows: list[dict[str, Any]] = []
    with open(path, encoding="utf-8") as fh:
        for n, line in enumerate(fh, 1):
            line = line.strip()
            if not line:
                continue
            try:
                obj = json.loads(line)
            except json.JSONDecodeError as e:
                raise RecordingError(f"{path}:{n}: not JSON: {e.msg}") from None
            if isinstance(obj, dict) and set(obj) == {"meta"}:
                meta.update(obj["meta"])
            elif isinstance(obj, dict):
                rows.append(obj)
    return meta, rows


def read(path: str | Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """(meta, flat rows) of one robot's recording: JSON lines, or MCAP (with its rotated files)."""
    p = Path(path)
    if p.suffix == ".jsonl":
        return _read_jsonl(p)
    rec = read_mcap(recording_files(p))
    rid = rec.meta.get("robot_id")
    ids = [int(rid)] if rid is not None else robots_in(rec)
    rows: list[dict[str, Any]] = []
    for k in ids:
        rows += robot_rows(rec, k)
    return rec.meta, rows


def merge(
    paths: Iterable[str | Path], period_s: float | None = None
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Join several robots' recordings into one fleet trace: rows with t_s >= 0, aligned on the tick grid
    (t_s rounded to the control period), robot columns side by side; only ticks every robot recorded.

    Returns (meta, rows) for the simulator's ``Trace`` (write them as JSON lines, or build a Trace with
    ``Trace.append``). ``meta`` has ``ids`` and ``control_hz`` as the simulator's does.
    """
    metas: list[dict[str, Any]] = []
    grids: list[dict[int, dict[str, Any]]] = []
    for p in paths:
        meta, rows = read(p)
        metas.append(meta)
        grids.append({})
        period = period_s or 1.0 / float(meta.get("control_hz", 100.0))
        for r in rows:
            t = r.get("t_s")
            if t is None or t < 0:
                continue
            grids[-1].setdefault(round(t / period), r)
    if not grids:
        return {}, []
    period = period_s or 1.0 / float(metas[0].get("control_hz", 100.0))
    common = sorted(set.intersection(*(set(g) for g in grids)))
    out: list[dict[str, Any]] = []
    for k in common:
        row: dict[str, Any] = {"t_s": k * period}
        for g in grids:
            for n, v in g[k].items():
                if n not in ("t_s", "unix_s"):
                    row[n] = v
        out.append(row)
    ids = sorted(m["robot_id"] for m in metas if "robot_id" in m)
    leader = next((m["robot_id"] for m in metas if m.get("role") == "leader"), None)
    merged_meta = {
        "scenario": metas[0].get("scenario"),
        "control_hz": 1.0 / period,
        "ids": ([leader] if leader is not None else []) + [i for i in ids if i != leader],
        "leader_id": leader,
        "source": "onboard recordings",
    }
    for m in metas:
        if "fleet" in m:
            merged_meta["fleet"] = m["fleet"]
            break
    return merged_meta, out
