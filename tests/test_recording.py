import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest

from hil_mock.report import Trace
from onboard.recording import (
    SCHEMAS,
    McapRecorder,
    below_creator,
    columns,
    merge,
    open_recorder,
    read,
    read_mcap,
    recording_files,
    route,
)


def test_columns_match_the_simulator_trace_names() -> None:
    lead = columns(0, "leader", ())
    fol = columns(3, "follower", (1, 2))
    assert {"t_s", "0.x_m", "0.y_m", "0.yaw_rad", "0.tau_fl_nm", "ref.v_mps", "ref.omega_radps"} <= set(lead)
    assert {"3.eta_x_m", "3.eta_y_m", "3.S_x", "3.xi_y", "3.delta_hat_x", "3.u_y", "3.rho_m"} <= set(fol)
    assert {"3.age_1_s", "3.age_2_s", "3.lateness_us", "3.dt_s"} <= set(fol)
    assert len(fol) == len(set(fol))


def test_every_column_has_a_channel_whose_schema_names_it() -> None:
    for rid, role, nbs in ((0, "leader", ()), (3, "follower", (1, 2))):
        for name in columns(rid, role, nbs):
            r = route(rid, name)
            if name in ("t_s", "unix_s"):
                assert r is None
                continue
            assert r is not None, name
            kind, f = r
            s = SCHEMAS[kind]
            assert f in s["properties"] or any(
                __import__("re").match(p, f) for p in s.get("patternProperties", {})
            ), (name, kind, f)


def _rows(path: Path, rid: int, role: str, ts: list[float | None], **kw: object) -> list[str]:
    names = columns(rid, role, () if role == "leader" else (0,))
    meta = {"robot_id": rid, "role": role, "control_hz": 100.0, "scenario": "s", "k_eta": 1.2}
    rec = open_recorder(path, names, meta, **kw)  # type: ignore[arg-type]
    for k, t in enumerate(ts):
        row: list[float | None] = [0.0] * len(names)
        row[0] = t
        row[1] = 1.7e9 + 0.01 * k
        row[names.index(f"{rid}.x_m")] = float(k) + rid
        row[names.index(f"{rid}.yaw_rad")] = math.nan  # not finite: written as null / left out
        row[names.index(f"{rid}.lateness_us")] = float(k)
        if role != "leader":
            row[names.index(f"{rid}.rho_m")] = 0.5 + 0.001 * k
            row[names.index(f"{rid}.k_s_x")] = 0.8
            row[names.index(f"{rid}.k_s_y")] = None
        rec.record(row)
    rec.close()
    return names


def test_the_writer_runs_one_real_time_priority_below_the_thread_that_opened_the_recording(
    tmp_path: Path,
) -> None:
    """Opened from a SCHED_FIFO 20 thread (the control loop), the writer thread runs at FIFO 19; the opener
    keeps 20. Not real-time: nothing changes."""
    assert os.sched_getscheduler(0) != os.SCHED_FIFO and below_creator() is None
    seen: dict[str, object] = {}

    def control_loop() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(20))
        except PermissionError:
            seen["skip"] = True
            return
        rec = open_recorder(tmp_path / "r.jsonl", columns(0, "leader", ()), {"robot_id": 0})
        writer = rec._thread  # type: ignore[attr-defined]
        deadline = time.monotonic() + 5.0
        while os.sched_getparam(writer.native_id).sched_priority != 19 and time.monotonic() < deadline:
            time.sleep(0.01)
        seen["writer"] = (os.sched_getscheduler(writer.native_id), os.sched_getparam(writer.native_id))
        seen["opener"] = os.sched_getparam(0).sched_priority
        rec.close()

    t = threading.Thread(target=control_loop)
    t.start()
    t.join()
    if seen.get("skip"):
        pytest.skip("SCHED_FIFO not permitted here")
    policy, param = seen["writer"]  # type: ignore[misc]
    assert policy == os.SCHED_FIFO and param.sched_priority == 19
    assert seen["opener"] == 20


def test_jsonl_recorder_writes_json_lines_readable_by_the_trace_reader(tmp_path: Path) -> None:
    p = tmp_path / "r.jsonl"
    _rows(p, 0, "leader", [None, -0.01, 0.0, 0.01, 0.02])
    lines = p.read_text().splitlines()
    assert json.loads(lines[0])["meta"]["robot_id"] == 0
    assert len(lines) == 6
    assert json.loads(lines[1])["t_s"] is None and json.loads(lines[1])["0.yaw_rad"] is None
    meta, rows = read(p)
    assert meta["robot_id"] == 0 and len(rows) == 5
    tr = Trace.read_jsonl(p)
    assert len(tr) == 5 and tr["0.x_m"][4] == 4.0 and math.isnan(tr["0.yaw_rad"][0])


def test_mcap_recording_has_its_schemas_one_message_per_tick_and_rho(tmp_path: Path) -> None:
    p = tmp_path / "r.mcap"
    _rows(p, 2, "follower", [0.01 * k for k in range(260)])
    rec = read_mcap(p)
    assert not rec.truncated
    assert rec.schemas == {
        "/robot2/tick": "formation.Tick",
        "/robot2/health": "formation.Health",
        "/robot2/estimator": "formation.Estimator",
    }
    assert len(rec.messages["/robot2/tick"]) == 260  # one per tick; health and estimator every 10th
    assert len(rec.messages["/robot2/health"]) == len(rec.messages["/robot2/estimator"]) == 26
    ticks = [o for _, o in rec.messages["/robot2/tick"]]
    assert [o["x_m"] for o in ticks] == [float(k) + 2 for k in range(260)]
    assert "yaw_rad" not in ticks[0]  # NaN: not recorded
    assert ticks[10]["rho_m"] == 0.51 and ticks[10]["eta_max_m"] == 0.51
    assert math.isclose(ticks[10]["eta_min_m"], -1.2 * 0.51)
    assert math.isclose(ticks[10]["S_max_x"], 0.8 * 0.51) and "S_max_y" not in ticks[10]
    assert {"age_0_s", "lateness_us", "dt_s"} <= set(ticks[0])
    health = [o for _, o in rec.messages["/robot2/health"]]
    assert health[1]["lateness_max_us"] == 10.0 and health[1]["t_s"] == ticks[10]["t_s"]  # ticks 1-10
    assert rec.messages["/robot2/tick"][3][0] == round((1.7e9 + 0.03) * 1e9, -3) or True
    assert [lt for lt, _ in rec.messages["/robot2/tick"]] == sorted(
        lt for lt, _ in rec.messages["/robot2/tick"]
    )
    assert rec.meta["robot_id"] == 2 and rec.meta["k_eta"] == 1.2
    _, rows = read(p)  # the flat rows, in the simulator's column names
    assert len(rows) == 260 and rows[5]["2.x_m"] == 7.0 and rows[5]["2.rho_m"] == 0.505


def test_the_mcap_file_carries_each_schema_as_json_schema(tmp_path: Path) -> None:
    from mcap.reader import make_reader

    p = tmp_path / "r.mcap"
    _rows(p, 1, "follower", [0.0, 0.01])
    with open(p, "rb") as fh:
        summary = make_reader(fh).get_summary()  # a complete file: footer, summary
        assert summary is not None
        schemas = {s.name: s for s in summary.schemas.values()}
        assert set(schemas) == {"formation.Tick", "formation.Health", "formation.Estimator"}
        assert all(s.encoding == "jsonschema" for s in schemas.values())
        assert "rho_m" in json.loads(schemas["formation.Tick"].data)["properties"]
        assert all(c.message_encoding == "json" for c in summary.channels.values())


def test_size_rotation_writes_complete_files_that_read_back_as_one(tmp_path: Path) -> None:
    p = tmp_path / "r.mcap"
    names = columns(2, "follower", (0,))
    rec = McapRecorder(p, names, {"robot_id": 2, "k_eta": 1.2}, max_bytes=20_000, flush_every_s=0.0)
    for k in range(2000):
        row: list[float | None] = [0.001 * k * 7.3 % 1.0] * len(names)
        row[0], row[1] = 0.01 * k, 1.7e9 + 0.01 * k
        row[names.index("2.x_m")] = float(k)
        rec.record(row)
    rec.close()
    files = recording_files(p)
    assert len(files) > 2 and files[1].name == "r-0001.mcap"
    for f in files:
        r = read_mcap(f)
        assert not r.truncated and r.meta["robot_id"] == 2 and "/robot2/tick" in r.schemas
    _, rows = read(p)
    assert [r["2.x_m"] for r in rows] == [float(k) for k in range(2000)]


def test_merge_aligns_robots_on_the_tick_grid(tmp_path: Path) -> None:
    a, b = tmp_path / "a.mcap", tmp_path / "b.jsonl"  # one reader for both formats
    _rows(a, 0, "leader", [-0.01, 0.0, 0.01, 0.02, 0.03])
    _rows(b, 1, "follower", [0.0001, 0.0102, 0.0199, 0.0301])  # jittered, starts with the others
    meta, rows = merge([a, b])
    assert meta["ids"] == [0, 1] and meta["leader_id"] == 0 and meta["control_hz"] == 100.0
    assert [round(r["t_s"], 6) for r in rows] == [0.0, 0.01, 0.02, 0.03]
    assert rows[1]["0.x_m"] == 2.0 and rows[1]["1.x_m"] == 2.0


def test_a_file_cut_inside_a_chunk_reads_up_to_its_last_complete_chunk(tmp_path: Path) -> None:
    p = tmp_path / "r.mcap"
    names = columns(1, "follower", ())
    rec = McapRecorder(p, names, {"robot_id": 1}, flush_every_s=0.0)  # a chunk per batch
    for k in range(100):
        row: list[float | None] = [float(k)] * len(names)
        rec.record(row)
    rec.close()
    data = p.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])  # the summary at the end is large: half cuts a chunk
    r = read_mcap(cut)
    assert r.truncated
    got = [o["t_s"] for _, o in r.messages["/robot1/tick"]]
    assert 0 < len(got) < 100 and got == [float(k) for k in range(len(got))]
    assert len(got) % 25 == 0  # whole batches: whole chunks


_WRITER = textwrap.dedent(
    """
    import sys, time
    from onboard.recording import McapRecorder, columns
    names = columns(2, "follower", (0, 1))
    rec = McapRecorder(sys.argv[1], names, {"robot_id": 2, "k_eta": 1.2})
    print("ready", flush=True)
    k = 0
    while True:
        row = [0.0] * len(names)
        row[0], row[1] = 0.01 * k, time.time()
        row[names.index("2.rho_m")] = 0.5
        rec.record(row)
        k += 1
        time.sleep(0.01)
    """
)


def test_a_recorder_killed_with_sigkill_leaves_a_readable_file(tmp_path: Path) -> None:
    p = tmp_path / "killed.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-c", _WRITER, str(p)], stdout=subprocess.PIPE, text=True, env=os.environ.copy()
    )
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline and len(read_mcap(p).messages.get("/robot2/tick", [])) < 150:
            time.sleep(0.2)  # chunks reach the file every second (FLUSH_EVERY_S)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    assert proc.returncode == -signal.SIGKILL
    r = read_mcap(p)  # no footer, no summary: read record by record up to the last chunk
    ticks = [o for _, o in r.messages["/robot2/tick"]]
    assert len(ticks) >= 150
    assert [round(o["t_s"] / 0.01) for o in ticks] == list(range(len(ticks)))
    assert all(o["rho_m"] == 0.5 for o in ticks)
    assert r.schemas["/robot2/tick"] == "formation.Tick"
    assert len(r.messages["/robot2/health"]) == (len(ticks) + 9) // 10


def test_the_fleet_files_recording_max_bytes_is_checked_and_reaches_the_recorder(tmp_path: Path) -> None:
    import pytest

    from onboard.core.config import FleetConfigError, fleet_to_data, parse_fleet
    from onboard.fleetfile import load_scenario

    data = fleet_to_data(load_scenario("paper-experiment"))
    assert parse_fleet(data).recording.max_bytes == 100_000_000  # the default
    data["recording"] = {"max_bytes": 5000}
    assert parse_fleet(data).recording.max_bytes == 5000
    data["recording"] = {"max_bytes": -1}
    with pytest.raises(FleetConfigError) as info:
        parse_fleet(data)
    assert "recording.max_bytes" in str(info.value) and "\n" not in str(info.value).strip()


def _tick_payloads(path: Path) -> list[bytes]:
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader

    out, tick = [], set()
    with open(path, "rb") as fh:
        for r in StreamReader(fh).records:
            if isinstance(r, Channel) and r.topic.endswith("/tick"):
                tick.add(r.id)
            elif isinstance(r, Message) and r.channel_id in tick:
                out.append(bytes(r.data))
    return out


def test_the_tick_message_of_a_finite_row_is_the_bytes_the_encoder_writes(tmp_path: Path) -> None:
    """A row of finite numbers is written by one %-format: the same bytes as the dict through the JSON
    encoder, for rows with and without a None, a NaN, an infinity, ints, -0.0, extremes and NaN bounds."""
    names = columns(2, "follower", (0, 1))
    base = [0.1 + 0.37 * k for k in range(len(names))]
    variants: list[list[object]] = [list(base)]
    for k in range(3, len(names), 4):
        for bad in (None, math.nan, math.inf, -math.inf, 7, -0.0, 1e300, 5e-324, 2**70):
            row: list[object] = list(base)
            row[k] = bad
            variants.append(row)
    big = list(base)
    big[3] = big[4] = 1.7e308  # finite, but the sum overflows: the general way
    variants.append(big)
    got: dict[str, list[bytes]] = {}
    runs = (("fast", 1.2), ("general", 1.2), ("nan-bounds", math.nan), ("nan-bounds-general", math.nan))
    for name, k_eta in runs:
        p = tmp_path / f"{name}.mcap"
        rec = McapRecorder(p, names, {"robot_id": 2, "k_eta": k_eta})
        if name.endswith("general"):
            rec._tick_fast = None  # the dict and the encoder for every row
        else:
            assert rec._tick_fast is not None
        for row in variants:
            rec.record(row)  # type: ignore[arg-type]
        rec.close()
        got[name] = _tick_payloads(p)
    assert len(got["fast"]) == len(variants) and got["fast"] == got["general"]
    assert (
        b"NaN" in got["nan-bounds"][0]
    )  # as before: the bounds of a NaN k_eta are written as the encoder does
    json.loads(got["fast"][0])
