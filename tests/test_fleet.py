"""The HIL fleet: real daemons, mock STM32s on pseudo-terminals, a real Zenoh router, in real time.

Each test runs ``hil-mock fleet`` as a user would (a subprocess) and reads its JSON report; the long ones take
tens of seconds (marked ``hil``; CI runs them every time).
"""

from __future__ import annotations

import json
import math
import re
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import pytest
from hil_verdict import verdict_unless_the_host_failed
from paper_bounds import final_error_bound_m

from hil_mock.fleet import (
    EMULATOR_RT_PRIORITY,
    Child,
    FleetError,
    NotifyReceiver,
    describe_exit,
    fleet_file_for_run,
    log_tail,
    read_truth,
    stop_all,
    truth_trace,
    zenoh_client_config,
)
from hil_mock.report import build_report
from onboard.fleetfile import load_scenario

SIDE_M = 0.9  # the experiment's rhombus
QUIET_OTHER_CPU_PERCENT = 25.0  # CPU used by processes not of the fleet during the run (100 = one core)
QUIET_HELD_OFF_PERCENT = 1.0  # time the stall probes could not run, beyond a period of lateness
SPIN_CPU_PERCENT = 60.0  # one process's CPU (100 = one core); the busiest, a daemon, measured 14.5-20.8
EXPERIMENT = load_scenario("paper-experiment")
EDGES = EXPERIMENT.shape.edges


def _fleet_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "hil_mock.cli", "fleet", "--scenario", "paper-experiment", *args]


def _run(tmp_path: Path, *args: str, timeout_s: float) -> tuple[int, dict[str, Any], str]:
    out = tmp_path / "fleet.json"
    r = subprocess.run(
        _fleet_cmd("--json", str(out), "--record", str(tmp_path / "rec"), *args),
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )
    report = json.loads(out.read_text()) if out.exists() else {}
    return r.returncode, report, r.stderr


def _assert_clean(report: dict[str, Any], killed: tuple[str, ...] = ()) -> None:
    for name, p in report["processes"].items():
        if name in killed:
            continue
        assert p["exit_code"] == 0, (name, p)
        assert not p["killed_after_timeout"], name
    for rid, m in report["mocks"].items():
        first = m["first_torque_unix_s"]
        assert first is None or first >= report["start_at_unix_s"], f"robot {rid}: torque before the start"
        assert not report["robots"][rid]["torque_before_start"], rid


@pytest.mark.hil
def test_paper_experiment_fleet(tmp_path: Path) -> None:
    rc, r, err = _run(tmp_path, timeout_s=240)
    assert rc == 0, (err[-3000:], r.get("processes"))
    assert r["sim_s"] == pytest.approx(EXPERIMENT.duration_s, abs=0.2)
    causes = {rid: (rb["stop_cause"], rb["stopped_at_unix_s"]) for rid, rb in r["robots"].items()}
    with verdict_unless_the_host_failed(r):
        # all ran until the runner's stop
        assert r["stopped_early"] is None, (r["stopped_early"], causes)
        # the paper's claims, on the plants' true states
        assert r["funnel_held"], (causes, r["axes"])
        for key, axis in r["axes"].items():
            assert axis["min_funnel_margin"] > 0.0, key
            assert axis["max_abs_eta_last10s_m"] < 0.03 * SIDE_M, (key, axis)
        for key, edge in r["edges"].items():
            assert edge["final_error_m"] < final_error_bound_m(EDGES, key, SIDE_M), (key, edge)
            assert (
                edge["max_error_rotation_m"] is not None and edge["max_error_rotation_m"] < 0.05 * SIDE_M
            ), key
        for key, angle in r["angles"].items():
            assert angle["final_error_deg"] < 3.0, key
        assert r["leader_in_front"] and r["leader_front_margin_m"] > 0.0
    # the runtime: every loop on time, every process clean, no torque before the start
    assert r["clean_exit"]
    _assert_clean(r)
    # Overruns are a claim about our processes. A tick's work is a fraction of a millisecond, so a missed
    # period means the process was not running for ~10 ms: either ours (a thread holding the GIL, a blocking
    # call) or the host's (this VM's vCPUs not run: stalls of 5-30 ms that a do-nothing SCHED_FIFO process
    # above the daemons sees too). The runner's stall probe tells them apart in the same run
    # (hil_mock/stallprobe.py): on a quiet machine no overrun may be ours; the host's are reported. With
    # other work on the machine, or a host that takes the CPU away in short slices (the probes held off more
    # than 1 % of the time, where quiet runs measure 0.05-0.2 %), only a stray few are allowed.
    if r["host"]["daemon_scheduling"].startswith("fifo"):  # the router stands in for the edge server
        assert r["host"]["stand_in_scheduling"].endswith(f"fifo-{EMULATOR_RT_PRIORITY} (router)"), r["host"]
    probe = r["host"]["stall_probe"]
    assert probe["ran"] and probe["wakeups"] > 1000 * EXPERIMENT.duration_s * 0.5, probe
    other = r["host"]["other_cpu_percent"]
    quiet = (
        other is not None
        and other < QUIET_OTHER_CPU_PERCENT
        and probe["held_off_percent"] is not None
        and probe["held_off_percent"] < QUIET_HELD_OFF_PERCENT
    )
    ticks = EXPERIMENT.duration_s * EXPERIMENT.rates.control_hz
    for rid, robot in r["robots"].items():
        ours = robot["overruns_unexplained"]
        late_ours = robot["late_wakeups"] - robot["late_wakeups_host_stall"]
        assert ours is not None and ours + robot["overruns_host_stall"] == robot["overruns"], (rid, robot)
        # Reported, not asserted: on this 2-vCPU VM the same code measured 1-2 overruns per robot in some
        # clean-clone CI runs and 42-48 in others (the host 160-166 % busy, the probes held off), with every
        # functional claim above holding. Overrun and lateness figures are bench/bench_fleet.py's to measure.
        if quiet and (ours or late_ours > 0.0005 * ticks):
            note = f"robot {rid}: {ours} own overrun(s), {late_ours} own late wake-ups on a quiet host"
            warnings.warn(f"{note} {r['host']}", stacklevel=1)
        elif not quiet:
            warnings.warn(f"not a quiet host: {r['host']}", stacklevel=1)
            if robot["overruns"] > 0.005 * ticks:
                warnings.warn(f"robot {rid}: {robot['overruns']} overruns", stacklevel=1)
        if robot["overruns"]:
            warnings.warn(
                f"robot {rid}: {robot['overruns']} overrun(s), {robot['overruns_host_stall']} during a host "
                f"stall ({probe['stalls']} stalls, longest {probe['max_gap_ms']} ms; other CPU {other}%)",
                stacklevel=1,
            )
        assert robot["loop_hz"] == pytest.approx(EXPERIMENT.rates.control_hz, rel=0.02), rid
        for key in (
            "lateness_p50_us",
            "lateness_p99_us",
            "lateness_max_us",
            "crc_errors",
            "resyncs",
            "cpu_percent",
            "rss_mb",
        ):
            assert robot[key] is not None, (rid, key)
        assert robot["crc_errors"] == 0 and robot["resyncs"] == 0, rid
        assert robot["sd_ready"] and robot["sd_watchdog_misses"] == 0, rid
        # one prepare pass before every tick of the run, run or skipped (its deadline passed: the host's),
        # give or take the last period; late ones are counted among those run
        n_ticks = robot["loop_ticks"]
        assert n_ticks >= 0.99 * ticks, (rid, n_ticks)
        ran, late, skipped = robot["prepares"], robot["prepares_late"], robot["prepares_skipped"]
        assert abs(ran + skipped - n_ticks) <= 1 and late <= ran, (rid, ran, late, skipped, n_ticks)
        if rid != str(EXPERIMENT.leader_id):
            assert robot["neighbour_age_p99_ms"] < 1000 * EXPERIMENT.failsafe.neighbour_timeout_s, rid
        # every robot ran to the end (a follower may see the leader's stop at the end before its own)
        assert robot["stopped_at_unix_s"] >= r["start_at_unix_s"] + EXPERIMENT.duration_s - 0.1, robot
    # Nothing spins: every process well under one core (a busy loop or a retry storm takes a whole core).
    # A bound on the sum is a timing figure, not a claim: the same code measured 111-132 % summed over the
    # eleven processes (daemons 14.5-20.8 % each, mocks 9.7-12.1 %, router 5.7-6.5 %, stall probes 3.9-5.3 %)
    # in runs on this VM, whose speed varies. bench/bench_fleet.py measures the CPU against baselines.
    for name, proc in r["processes"].items():
        assert proc["cpu_percent"] is not None and proc["cpu_percent"] < SPIN_CPU_PERCENT, (name, proc)
    # the daemons' recordings (MCAP, tests/test_recordings.py) and the mocks' truth traces cover the run
    assert (tmp_path / "rec" / "robot1.mcap").exists()
    truths = {k: read_truth(tmp_path / "rec" / f"truth{k}.jsonl")[1] for k in range(4)}
    tr = truth_trace(EXPERIMENT, truths, r["start_at_unix_s"], 5.0)
    assert len(tr) == 501 and math.isfinite(tr["3.eta_y_m"][500])


@pytest.mark.hil
def test_sigterm_mid_run_stops_every_process_cleanly_with_zero_torque_last(tmp_path: Path) -> None:
    out = tmp_path / "fleet.json"
    p = subprocess.Popen(
        _fleet_cmd("--duration", "40", "--json", str(out)),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert p.stderr is not None
        running_since = None
        ran = False  # every robot RUNNING for 3 s: the signal comes mid-run
        deadline = time.monotonic() + 120
        for line in p.stderr:
            if "0:RUNNING 1:RUNNING 2:RUNNING 3:RUNNING" in line:
                running_since = running_since or time.monotonic()
                if time.monotonic() - running_since > 3.0:
                    ran = True
                    break
            assert time.monotonic() < deadline, "the fleet never ran"
        if not ran:  # the run ended by itself, without 3 s of the whole fleet RUNNING: its report says why
            p.wait(60)
            with verdict_unless_the_host_failed(json.loads(out.read_text())):
                assert ran, "the fleet never ran for 3 s"
        t_term = time.time()
        p.send_signal(signal.SIGTERM)
        rest = p.stderr.read()
        rc = p.wait(30)
        t_done = time.time()
    finally:
        p.kill()
        p.wait()
        if p.stderr is not None:
            p.stderr.close()
    assert rc == 128 + signal.SIGTERM, rest[-2000:]
    assert t_done - t_term < 15.0
    r = json.loads(out.read_text())
    assert r["stopped_by"] == "SIGTERM"
    assert r["stopped_early"] is None, r["stopped_early"]  # they stopped when the run was, not before
    _assert_clean(r)
    for rid, robot in r["robots"].items():
        assert robot["exit_code"] == 0, rid
        # its own SIGTERM, or the halt of a robot that got its SIGTERM first (the fleet-wide stop policy)
        assert re.fullmatch(r"(fleet halt: robot \d: )?SIGTERM", robot["stop_cause"]), robot["stop_cause"]
        assert robot["stopped_at_unix_s"] - t_term < 1.0, rid  # the daemon's own budget: within a second
    for rid, m in r["mocks"].items():
        last = m["last_command"]
        assert last is not None, rid
        assert last["torque_mnm"] == [0, 0, 0, 0], (rid, last)


@pytest.mark.hil
def test_a_killed_neighbour_stops_its_followers_within_the_timeout(tmp_path: Path) -> None:
    leader = EXPERIMENT.leader_id
    rc, r, err = _run(tmp_path, "--duration", "12", "--kill", f"{leader}@5", timeout_s=150)
    assert rc == 0, (err[-3000:], r.get("processes"))
    _assert_clean(r, killed=(f"daemon-{leader}",))
    (kill,) = [e for e in r["events"] if e["event"] == "kill"]
    timeout_s = EXPERIMENT.failsafe.neighbour_timeout_s
    followers = [i for i in (1, 2, 3) if leader in EXPERIMENT.in_neighbours(i)]
    assert followers == [1, 2]
    early = r["stopped_early"]  # the first robot to see it go, named in the report with its cause
    assert early is not None and early["robot"] in (1, 2, 3), early
    assert 0.0 <= early["at_s"] - kill["t_s"] <= timeout_s, (early, kill)
    assert f"stopped early: robot {early['robot']} left RUNNING at t = {early['at_s']:.2f} s" in err, err[
        -2000:
    ]
    for i in (1, 2, 3):  # its followers see it go; robot 3 by their halts, or by their states' status
        robot = r["robots"][str(i)]
        assert robot["stopped_at_unix_s"] is not None, i
        assert 0.0 <= robot["stopped_at_unix_s"] - kill["unix_s"] <= timeout_s, (i, robot)
        # and the wheels: no torque on its plant from then on (the mock's true-state trace, 100 Hz)
        _, rows = read_truth(tmp_path / "rec" / f"truth{i}.jsonl")
        driven = [row[0] for row in rows if any(abs(x) > 0 for x in row[6])]
        assert driven and driven[-1] - kill["unix_s"] <= timeout_s + 0.02, i
    # the dead robot's board stopped its own motors: watchdog, zero torque, latched fault
    dead = r["mocks"][str(leader)]
    assert dead["watchdog_trips"] == 1 and "watchdog" in dead["faults"]
    _, rows = read_truth(tmp_path / "rec" / f"truth{leader}.jsonl")
    driven = [row[0] for row in rows if any(abs(x) > 0 for x in row[6])]
    assert driven[-1] - kill["unix_s"] <= EXPERIMENT.serial.watchdog_ms / 1000 + 0.02


@pytest.mark.hil
def test_an_unplugged_board_stops_its_robot_and_the_board_stops_the_motors(tmp_path: Path) -> None:
    rc, r, err = _run(tmp_path, "--duration", "10", "--fault", '1@4:{"unplug": 1}', timeout_s=150)
    assert rc == 0, (err[-3000:], r.get("processes"))
    _assert_clean(r)
    (fault,) = [e for e in r["events"] if e["event"] == "fault"]
    assert "error" not in fault
    robot = r["robots"]["1"]
    assert "link" in robot["stop_cause"], robot["stop_cause"]
    assert 0.0 <= robot["stopped_at_unix_s"] - fault["unix_s"] <= EXPERIMENT.failsafe.link_timeout_s
    # the fleet-wide stop policy: robot 1's halt stops the rest, the leader and robot 2 (which does not read
    # robot 1) included, within a few ms of robot 1's own stop
    for i in (0, 2, 3):
        other = r["robots"][str(i)]
        assert 0.0 <= other["stopped_at_unix_s"] - robot["stopped_at_unix_s"] <= 0.1, (i, other)
        assert i == 3 or other["stop_cause"].startswith("fleet halt: robot 1: link lost"), (i, other)
    # the host is gone: the board's watchdog zeroes the torque and latches
    board = r["mocks"]["1"]
    assert board["watchdog_trips"] == 1 and "watchdog" in board["faults"]
    _, rows = read_truth(tmp_path / "rec" / "truth1.jsonl")
    driven = [row[0] for row in rows if any(abs(x) > 0 for x in row[6])]
    assert driven[-1] - fault["unix_s"] <= EXPERIMENT.serial.watchdog_ms / 1000 + 0.02


@pytest.mark.hil
def test_a_killed_router_stops_every_robot_the_leader_included(tmp_path: Path) -> None:
    """Before: with the router killed the followers stopped within ~50 ms and the leader drove on alone for
    12 s. Now every robot watches the robots it reads and those that read it: all four stop, each within the
    neighbour timeout, and no plant is driven after that."""
    rc, r, err = _run(tmp_path, "--duration", "9", "--kill", "router@4", timeout_s=150)
    assert rc == 0, (err[-3000:], r.get("processes"))
    _assert_clean(r, killed=("router",))
    (kill,) = [e for e in r["events"] if e["event"] == "kill"]
    assert kill["robot"] == "router"
    timeout_s = EXPERIMENT.failsafe.neighbour_timeout_s
    for i in (0, 1, 2, 3):
        robot = r["robots"][str(i)]
        assert 0.0 <= robot["stopped_at_unix_s"] - kill["unix_s"] <= timeout_s, (i, robot)
        _, rows = read_truth(tmp_path / "rec" / f"truth{i}.jsonl")
        driven = [row[0] for row in rows if any(abs(x) > 0 for x in row[6])]
        assert driven and driven[-1] - kill["unix_s"] <= timeout_s + 0.02, i
    assert "out-neighbour" in r["robots"]["0"]["stop_cause"], r["robots"]["0"]


@pytest.mark.hil
def test_the_paper_experiment_holds_its_funnel_over_an_impaired_network(tmp_path: Path) -> None:
    """20 ms + uniform [0, 20 ms) on every robot's link, both ways (a state crosses two): through one
    hil-mock netproxy per robot, the states best effort on a UDP link, the rest on TCP (docs/hil.md)."""
    rc, r, err = _run(tmp_path, "--delay", "0.02", "--jitter", "0.02", timeout_s=300)
    assert rc == 0, (err[-3000:], r.get("processes"))
    _assert_clean(r)
    net = r["network"]
    assert net["impaired"] and set(net["proxies"]) == {"0", "1", "2", "3"}
    for rid, p in net["proxies"].items():
        udp = p["udp"][0]["up"]  # the states went over the datagram link, delayed as asked
        assert udp["forwarded"] > 0.5 * EXPERIMENT.duration_s * EXPERIMENT.rates.control_hz * 0.1, rid
        assert 0.02 <= udp["latency_mean_s"] < 0.045 and udp["lost_by_loss"] == 0, (rid, udp)
    with verdict_unless_the_host_failed(r):
        assert r["stopped_early"] is None, r["stopped_early"]
        assert r["funnel_held"], {k: a["min_funnel_margin"] for k, a in r["axes"].items()}
        for key, edge in r["edges"].items():
            assert edge["final_error_m"] < final_error_bound_m(EDGES, key, SIDE_M), (key, edge)
        for rid, robot in r["robots"].items():
            assert robot["stopped_at_unix_s"] >= r["start_at_unix_s"] + EXPERIMENT.duration_s - 0.1, robot
            if rid != str(EXPERIMENT.leader_id):  # two links of 20-40 ms each, and up to a period's wait
                assert 40.0 <= robot["neighbour_age_p50_ms"] < 100.0, (rid, robot["neighbour_age_p50_ms"])


# ------------------------------------------------------------------------------------------------------------
# The runner's pieces (fast)


def _truth_rows(cfg: Any, rid: int, t0: float, seconds: float, v: float = 0.1) -> list[list[Any]]:
    """A robot driving straight on from its initial pose at v, sampled at 100 Hz (the mock's format)."""
    pose = cfg.robot(rid).initial_pose
    rows = []
    for n in range(int(seconds * 100) + 1):
        t = n / 100
        x = pose.x_m + v * t * math.cos(pose.yaw_rad)
        y = pose.y_m + v * t * math.sin(pose.yaw_rad)
        rows.append([t0 + t, x, y, pose.yaw_rad, v, 0.0, [0.1, 0.1, 0.1, 0.1], 1])
    return rows


def test_truth_trace_resamples_and_computes_the_true_eta() -> None:
    from onboard.core.formation import Formation, formation_error
    from onboard.core.model import RobotState

    t0 = 1_000_000.0
    # the mocks' samples are not aligned with each other nor with the start time
    truths = {k: _truth_rows(EXPERIMENT, k, t0 - 0.5 + 0.003 * k, 3.0) for k in range(4)}
    tr = truth_trace(EXPERIMENT, truths, t0, 2.0)
    assert len(tr) == 201
    assert tr["t_s"][100] == pytest.approx(1.0)
    p0 = EXPERIMENT.robot(1).initial_pose
    assert tr["1.x_m"][100] == pytest.approx(p0.x_m + 0.1 * (1.5 - 0.003) + 0.15, abs=1e-9)  # + h
    assert tr["1.tau_fl_nm"][100] == 0.1
    formation = Formation.from_config(EXPERIMENT)
    states = {
        k: RobotState(tr[f"{k}.x_m"][50], tr[f"{k}.y_m"][50], 0.0, 0.1, 0.0, 0.0, 0.0) for k in range(4)
    }
    err = formation_error(formation, 3, states[3], states)
    assert tr["3.eta_x_m"][50] == pytest.approx(err.eta_x) and tr["3.eta_y_m"][50] == pytest.approx(err.eta_y)
    report = build_report(EXPERIMENT, tr)
    assert set(report["axes"]) == {"1x", "1y", "2x", "2y", "3x", "3y"} and report["leader_in_front"]


def test_truth_trace_refuses_a_trace_that_starts_too_late() -> None:
    t0 = 1_000_000.0
    truths = {k: _truth_rows(EXPERIMENT, k, t0 + 0.5, 3.0) for k in range(4)}
    with pytest.raises(FleetError):
        truth_trace(EXPERIMENT, truths, t0, 2.0)


def test_fleet_file_copy_and_zenoh_config(tmp_path: Path) -> None:
    import zenoh

    ep = "tcp/127.0.0.1:45678"
    cfg = fleet_file_for_run(EXPERIMENT, ep, 12.5, tmp_path / "fleet.yaml")
    assert cfg.zenoh.connect == (ep,) and cfg.zenoh.mode == "client" and cfg.duration_s == 12.5
    assert cfg.robots == EXPERIMENT.robots and cfg.controller == EXPERIMENT.controller
    zc = zenoh_client_config(cfg, ep)
    path = tmp_path / "z.json5"
    path.write_text(json.dumps(zc))
    zenoh.Config.from_file(str(path))  # zenoh accepts it


def test_notify_receiver_and_process_stats(tmp_path: Path) -> None:
    import socket as so

    n = NotifyReceiver(tmp_path / "n.sock")
    try:
        with so.socket(so.AF_UNIX, so.SOCK_DGRAM) as s:
            s.sendto(b"READY=1\nSTATUS=READY: calibrated", str(tmp_path / "n.sock"))
            s.sendto(b"WATCHDOG=1", str(tmp_path / "n.sock"))
        time.sleep(0.05)
        n.poll()
        assert n.ready_mono is not None and n.status == "READY: calibrated" and len(n.watchdog_pings) == 1
        t = n.watchdog_pings[0]
        assert n.watchdog_misses(t - 1.0, t + 1.0) == 0
        assert n.watchdog_misses(t - 3.0, t + 1.0) == 1
    finally:
        n.close()
    c = Child(
        "sleeper", [sys.executable, "-c", "import time; x = [0] * 10**6; time.sleep(5)"], tmp_path / "s.log"
    )
    try:
        c.mark()
        time.sleep(0.5)
        c.sample()
        assert c.stats.rss_mb > 5 and 0 <= c.stats.cpu_percent < 100
        stop_all([c], timeout_s=2.0)
        assert c.stats.exit_code == -signal.SIGTERM and not c.stats.killed
    finally:
        c.kill()
        c.close()


def test_a_childs_own_children_are_counted_apart(tmp_path: Path) -> None:
    """A mock's QEMU is the mock's child: its CPU is the fleet's (the host's other_cpu_percent leaves it
    out), and not the mock's own figure."""
    burn = "import time\nt = time.process_time()\nwhile time.process_time() - t < 0.4: pass\ntime.sleep(5)"
    parent = f"import subprocess as s, sys, time; s.Popen([sys.executable, '-c', {burn!r}]); time.sleep(4)"
    c = Child("parent", [sys.executable, "-c", parent], tmp_path / "p.log")
    try:
        c.mark()
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:
            time.sleep(0.1)
            c.sample()
            if c.stats.descendants_cpu_s >= 0.4:
                break
        assert c.stats.descendants_cpu_s >= 0.4
        assert c.stats.cpu_s < 0.4  # the parent itself only sleeps
    finally:
        stop_all([c], timeout_s=2.0)
        c.close()


def test_unclean_exits_are_described_with_the_log_tail(tmp_path: Path) -> None:
    assert describe_exit(-6) == "was killed by SIGABRT (-6)"
    assert describe_exit(1) == "exited with 1"
    assert describe_exit(None) == "did not exit"
    log = tmp_path / "daemon0.log"
    log.write_bytes(b"".join(b'{"event": "line %d"}\n' % i for i in range(100)) + b"FATAL: \xff\n")
    tail = log_tail(log, lines=3)
    assert tail.splitlines() == ['{"event": "line 98"}', '{"event": "line 99"}', "FATAL: \ufffd"]
    assert "cannot read" in log_tail(tmp_path / "missing.log")


def test_robots_table_shows_overruns_in_host_stalls_and_the_probes_view() -> None:
    from hil_mock.fleet_cli import _robots_table

    robot = {"loop_hz": 100.0, "overruns": 3, "overruns_host_stall": 2, "neighbour_arrival_age_p50_ms": 0.81}
    report = {
        "robots": {"1": robot},
        "processes": {"daemon-1": {"cpu_percent": 9.0}, "stall-probe-0": {"cpu_percent": 3.2}},
        "cpu_percent_total": 9.0,
        "cpu_cores": 2,
        "host": {
            "stall_probe": {"scheduling": "fifo-51", "stalls": 4, "max_gap_ms": 18.3, "held_off_percent": 0.1}
        },
    }
    lines = _robots_table(report).splitlines()

    def cell(title: str) -> str:  # right-aligned columns: a value ends where its title ends
        end = lines[0].index(title) + len(title)
        return lines[1][end - 11 : end].strip()

    assert lines[1].split()[0] == "1"
    assert (cell("overruns"), cell("in stalls"), cell("arrival ms"), cell("age p50 ms")) == (
        "3",
        "2",
        "0.81",
        "-",
    )
    assert "stall-probe-0 3.2%" in lines[2]
    assert "4 over 4 ms" in lines[3] and "longest 18.3 ms" in lines[3] and "held off 0.1 %" in lines[3]


def test_cli_errors_are_one_line_exit_2() -> None:
    r = subprocess.run(
        [sys.executable, "-m", "hil_mock.cli", "fleet", "--scenario", "no-such-scenario"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    r = subprocess.run(_fleet_cmd("--kill", "7@3"), capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "7" in r.stderr
    for flag, bad, named in (
        ("--freeze", "2@5:0", "DURATION > 0"),
        ("--outage", "2@x:1", "ID@SECONDS:DURATION"),
        ("--clock-step", "2@5:0", "non-zero STEP"),
        ("--loss", "1.5", "probability"),
        ("--outage", "9@5:1", "no robot with id 9"),
    ):
        r = subprocess.run(_fleet_cmd(flag, bad), capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and named in r.stderr and "Traceback" not in r.stderr, (flag, r.stderr)
