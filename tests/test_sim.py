"""The lockstep simulator: the paper's claims on both scenarios, ZOH, the true-η check, impairment, seeds."""

from __future__ import annotations

import importlib.resources
import math
from dataclasses import replace
from typing import Any

import pytest
import yaml

from hil_mock.fleetgen import grid_fleet_data
from hil_mock.report import Trace
from hil_mock.sim import VECTORISE_MIN_ROBOTS, SimOptions, Simulator, run_sim
from onboard.core.config import FleetConfig, Outage, parse_fleet
from onboard.core.formation import build_formation, formation_error
from onboard.core.model import VehicleParams
from onboard.fleetfile import load_scenario

EXPERIMENT = load_scenario("paper-experiment")


def assert_paper_claims(report: dict, side_m: float) -> None:
    assert report["funnel_held"], report["axes"]
    assert report["funnel_checked_at"] == "physics steps"
    assert report["s_funnel_held"]  # S inside its funnel (17) at every tick, as in Figs. 6(a), 6(b)
    for key, axis in report["axes"].items():
        assert axis["min_funnel_margin"] > 0.0, key
        assert axis["settling_time_s"] is not None, key
        assert axis["max_abs_eta_last10s_m"] < 0.01 * side_m, key
    for key, edge in report["edges"].items():
        assert edge["final_error_m"] < 0.01 * side_m, key
        assert edge["max_error_rotation_m"] is not None, key
        assert edge["max_error_rotation_m"] < 0.02 * side_m, key  # "well under 2% of the side"
    assert report["turning_samples"] > 0
    assert report["leader_in_front"]
    assert report["leader_front_margin_m"] > 0.0
    assert 0.0 < report["max_wheel_torque_nm"] <= report["torque_limit_nm"]
    for angle in report["angles"].values():
        assert angle["final_error_deg"] < 1.0
    assert report["claims"] == {
        "eta_inside_funnel": True,
        "s_inside_funnel": True,
        "shape_converged": True,
        "rigid_while_turning": True,
        "leader_in_front": True,
    }


def test_paper_experiment_shows_the_papers_claims() -> None:
    result = run_sim(EXPERIMENT)
    r = result.report
    assert r["sim_s"] == pytest.approx(70.0)
    assert set(r["axes"]) == {"1x", "1y", "2x", "2y", "3x", "3y"}
    assert set(r["edges"]) == {"0-1", "0-2", "1-3", "2-3", "0-3", "1-2"}
    assert_paper_claims(r, 0.9)
    # the rotation window is a real part of the turn (eq. 45 turns from 5 s to 45 s)
    assert r["turning_samples"] > 2000
    assert r["edges"]["0-1"]["max_error_rotation_m"] < 0.01


@pytest.mark.slow
def test_paper_simulation_470s_shows_the_papers_claims() -> None:
    cfg = load_scenario("paper-simulation")
    result = run_sim(cfg)
    r = result.report
    assert r["sim_s"] == pytest.approx(470.0)
    assert_paper_claims(r, 10.0)
    # the leader turns by about 2π in total (eq. 43): the formation turned with it and stayed behind it
    yaw = result.trace[f"{cfg.leader_id}.yaw_rad"]
    assert yaw[len(yaw) - 1] - yaw[0] == pytest.approx(2 * math.pi, abs=0.1)


@pytest.mark.parametrize("frame", ["formation", "literal"])
def test_true_eta_matches_the_controllers_eta_without_delay(frame: str) -> None:
    cfg = replace(EXPERIMENT, controller=replace(EXPERIMENT.controller, frame=frame))
    sim = Simulator(cfg, SimOptions(duration_s=3.0))
    formation = build_formation(cfg.shape, cfg.leader_id, cfg.vehicle)
    for _ in range(150):
        sim.tick()
        true = sim.true_eta()
        for i in sim.followers:
            nbs = {j: sim.published[j] for j in formation.in_neighbours(i)}
            err = formation_error(formation, i, sim.published[i], nbs, frame)  # type: ignore[arg-type]
            assert true[i] == pytest.approx((err.eta_x, err.eta_y), abs=1e-12)
            k = len(sim.trace) - 1
            assert sim.trace[f"{i}.eta_x_m"][k] == pytest.approx(err.eta_x, abs=1e-12)
        sim.advance_physics()


# robot 3 reading three robots: the fold's general case besides the written-out one and two in-neighbours
THREE_IN = replace(EXPERIMENT, shape=replace(EXPERIMENT.shape, edges=((*EXPERIMENT.shape.edges, (0, 3)))))


@pytest.mark.parametrize("fleet", [EXPERIMENT, THREE_IN], ids=["experiment", "three-in-neighbours"])
@pytest.mark.parametrize("vectorised", [False, True])
def test_the_unrolled_funnel_fold_is_eta_from_positions_at_every_physics_step(
    fleet: FleetConfig, vectorised: bool
) -> None:
    """advance_physics folds the funnel margins of eta_from_positions over its physics steps by hand (the hot
    path); with one physics step per control period, the fold's margins equal those of true_eta() then."""
    sim = Simulator(fleet, SimOptions(duration_s=0.3, rate_hz=1000.0, physics_hz=1000.0))
    sim.vectorised = vectorised
    assert len(sim.formation.in_edges[3]) == (3 if fleet is THREE_IN else 2)
    assert sim.n_sub == 1
    f = EXPERIMENT.funnel
    for _ in range(250):
        sim.tick()
        for key in sim._margin_since_row:
            sim._margin_since_row[key] = math.inf
        sim.advance_physics()
        rho = (f.rho0_m - f.rho_inf_m) * math.exp(-f.k_rho_per_s * sim.t_s) + f.rho_inf_m
        for i, (ex, ey) in sim.true_eta().items():
            for axis, e in (("x", ex), ("y", ey)):
                expected = min(1.0 - e / rho, 1.0 + e / (f.k_eta * rho))
                assert sim._margin_since_row[f"{i}{axis}"] == pytest.approx(expected, abs=1e-12)


def test_zero_order_hold_and_physics_substeps() -> None:
    sim = Simulator(EXPERIMENT, SimOptions(duration_s=0.1, rate_hz=50.0))
    assert sim.n_sub == 20 and sim.h_s == pytest.approx(1e-3)
    sim.tick()
    plant = sim.plants[1]
    held = plant.applied_torques
    sim.advance_physics()
    assert plant.applied_torques == held  # nothing changes the torques between ticks
    assert plant.t_s == pytest.approx(0.02)
    with pytest.raises(ValueError):
        Simulator(EXPERIMENT, SimOptions(rate_hz=100.0, physics_hz=500.0))


def test_robots_decide_in_topological_order() -> None:
    sim = Simulator(EXPERIMENT, SimOptions(duration_s=1.0))
    assert sim.order[0] == EXPERIMENT.leader_id
    for i in sim.order:
        assert all(sim.order.index(j) < sim.order.index(i) for j in sim.formation.in_neighbours(i))
    # with an ideal network a follower sees its in-neighbours' states of the same tick
    sim.tick()
    for i in sim.followers:
        for j in sim.formation.in_neighbours(i):
            got = sim.network.latest(i, j)
            assert got is not None and got.seq == 1 and got.message == sim.published[j]


def test_runs_are_seeded_and_impairment_changes_the_run() -> None:
    opts = SimOptions(duration_s=8.0, delay_s=0.03, jitter_s=0.02, loss=0.2, seed=4)
    a = run_sim(EXPERIMENT, opts)
    b = run_sim(EXPERIMENT, opts)
    c = run_sim(EXPERIMENT, replace(opts, seed=5))
    ideal = run_sim(EXPERIMENT, SimOptions(duration_s=8.0))
    col = "3.x_m"
    assert list(a.trace[col]) == list(b.trace[col])
    assert list(a.trace[col]) != list(c.trace[col])
    assert list(a.trace[col]) != list(ideal.trace[col])
    assert a.report["network"] == {"delay_s": 0.03, "jitter_s": 0.02, "loss": 0.2, "seed": 4}
    stats = Simulator(EXPERIMENT, opts).network.stats
    assert set(stats) == set(EXPERIMENT.shape.edges)


def test_an_outage_of_the_fleet_file_cuts_the_robot_off_in_the_simulator() -> None:
    # robot 1 cut off in [0.5, 1.0) s: its states reach nobody, it hears nobody; the other links are untouched
    net = replace(EXPERIMENT.network, outages=(Outage(robot_id=1, at_s=0.5, duration_s=0.5),))
    sim = Simulator(replace(EXPERIMENT, network=net), SimOptions(duration_s=1.2))
    for _ in range(120):
        sim.tick(record=False)
        sim.advance_physics()
    for link, st in sim.network.stats.items():
        assert st.outage_lost == (50 if 1 in link else 0), link
    held = sim.network.latest(3, 1)
    assert held is not None and held.sent_s == pytest.approx(1.19)  # and after the outage the newest again


def test_funnel_holds_with_delay_loss_and_model_mismatch() -> None:
    heavy = VehicleParams(mass_kg=13.0, inertia_kgm2=0.18)
    opts = SimOptions(
        duration_s=30.0, delay_s=0.02, loss=0.05, seed=1, plant_vehicle=heavy, disturbance_nm=0.05
    )
    r = run_sim(EXPERIMENT, opts).report
    assert r["funnel_held"]
    assert r["leader_in_front"]
    # inside the funnel's steady-state bound ρ∞ by the end (the residual set the paper guarantees)
    assert all(a["max_abs_eta_last10s_m"] < EXPERIMENT.funnel.rho_inf_m for a in r["axes"].values())


def test_funnel_breach_is_detected_at_physics_steps() -> None:
    # A funnel far too tight for the initial errors: the check must say so.
    tight = replace(
        EXPERIMENT, funnel=replace(EXPERIMENT.funnel, rho0_m=0.5, rho_inf_m=0.001, k_rho_per_s=2.0)
    )
    r = run_sim(tight, SimOptions(duration_s=3.0)).report
    assert r["funnel_held"] is False
    assert r["min_funnel_margin"] < 0.0


def test_comparison_controller_runs() -> None:
    r = run_sim(EXPERIMENT, SimOptions(duration_s=20.0, controller="ft")).report
    assert r["controller"] == "ft"
    assert r["leader_in_front"]


def test_trace_round_trips_through_json_lines(tmp_path) -> None:  # type: ignore[no-untyped-def]
    result = run_sim(EXPERIMENT, SimOptions(duration_s=2.0))
    path = tmp_path / "trace.jsonl"
    result.trace.write_jsonl(path)
    back = Trace.read_jsonl(path)
    assert len(back) == len(result.trace) == 201
    assert back.meta["scenario"] == "paper-experiment"
    for name in ("t_s", "0.x_m", "3.eta_y_m", "1.tau_fl_nm", "2.margin_x"):
        assert list(back[name]) == pytest.approx(list(result.trace[name]))


def test_the_leader_follows_its_reference_on_the_plant() -> None:
    result = run_sim(EXPERIMENT, SimOptions(duration_s=60.0))
    tr = result.trace
    lid = EXPERIMENT.leader_id
    t, w_ref, v_ref = tr["t_s"], tr["ref.omega_radps"], tr["ref.v_mps"]
    w, v, yaw = tr[f"{lid}.omega_radps"], tr[f"{lid}.v_mps"], tr[f"{lid}.yaw_rad"]
    n = len(t)
    assert max(abs(w[k] - w_ref[k]) for k in range(n)) < 0.002  # rad/s, ramps followed without lag
    assert max(abs(v[k] - v_ref[k]) for k in range(n)) < 1e-3
    turned = sum(0.5 * (w_ref[k] + w_ref[k + 1]) * (t[k + 1] - t[k]) for k in range(n - 1))
    assert turned > 1.5  # eq. (45) turns by about 93 degrees
    assert yaw[n - 1] - yaw[0] == pytest.approx(turned, rel=0.01)


def test_the_trace_records_what_the_law_names(monkeypatch: pytest.MonkeyPatch) -> None:
    """The follower columns are the registered law's recorded quantities (onboard.core.laws), in its order."""
    from onboard.core import laws
    from onboard.core.ftppc import ftppc_step, init_ftppc

    full = Simulator(EXPERIMENT, SimOptions(duration_s=0.1)).trace.names
    assert full[-12:] == [
        *("3.eta_x_m", "3.eta_y_m", "3.S_x", "3.S_y", "3.xi_x", "3.xi_y"),
        *("3.delta_hat_x", "3.delta_hat_y", "3.u_x", "3.u_y", "3.margin_x", "3.margin_y"),
    ]
    monkeypatch.setattr(laws, "_LAWS", dict(laws._LAWS))
    laws.register(laws.Law("mine", init_ftppc, ftppc_step, recorded=("u", "eta")))
    cfg = replace(EXPERIMENT, controller=replace(EXPERIMENT.controller, kind="mine"))  # type: ignore[arg-type]
    sim = Simulator(cfg, SimOptions(duration_s=0.1))
    sim.tick()
    names = [n for n in sim.trace.names if n.startswith("3.") and "tau" not in n]
    assert names[-6:] == ["3.u_x", "3.u_y", "3.eta_x_m", "3.eta_y_m", "3.margin_x", "3.margin_y"]
    row = sim.trace.row(0)
    assert math.isfinite(row["3.eta_x_m"]) and math.isfinite(row["3.u_y"])


@pytest.mark.parametrize(
    ("fleet", "options"),
    [
        (EXPERIMENT, SimOptions(duration_s=3.0)),
        (EXPERIMENT, SimOptions(duration_s=2.0, controller="ft", delay_s=0.02, jitter_s=0.01, loss=0.1)),
        (EXPERIMENT, SimOptions(duration_s=2.0, disturbance_nm=0.2)),  # advance_n's own path in the batch
        (load_scenario("wedge-5"), SimOptions(duration_s=2.0)),
    ],
)
def test_the_vectorised_physics_gives_the_same_trace(fleet: FleetConfig, options: SimOptions) -> None:
    """advance_physics vectorised over the robots (used from VECTORISE_MIN_ROBOTS on) and the scalar one
    give the same trace, every column to the last bit (the margins of the funnel check included)."""
    traces = []
    for vectorised in (False, True):
        sim = Simulator(fleet, options)
        sim.vectorised = vectorised
        traces.append(sim.run().trace)
    a, b = traces
    assert a.names == b.names
    for name in a.names:
        assert _same(a[name].tolist(), b[name].tolist()), name


def _same(a: list[float], b: list[float]) -> bool:
    if len(a) != len(b):
        return False
    return all(x == y or (math.isnan(x) and math.isnan(y)) for x, y in zip(a, b, strict=True))


def test_large_fleets_take_the_vectorised_path() -> None:
    small = Simulator(EXPERIMENT, SimOptions(duration_s=0.1))
    assert not small.vectorised
    data = grid_fleet_data(_scenario_data("paper-experiment"), VECTORISE_MIN_ROBOTS)
    big = Simulator(parse_fleet(data, "grid"), SimOptions(duration_s=0.1))
    assert big.vectorised
    assert not Simulator(parse_fleet(data, "grid"), SimOptions(duration_s=0.1, sensors=True)).vectorised


def _scenario_data(name: str) -> dict[str, Any]:
    data: dict[str, Any] = yaml.safe_load(
        (importlib.resources.files("onboard") / "scenarios" / f"{name}.yaml").read_text()
    )
    return data


def test_an_ideal_network_passes_no_ages_and_decides_the_same() -> None:
    """With no delay, jitter, loss or outage every age is 0 and the tick passes none; passing them (as an
    impaired network does) gives the same trace to the last bit."""
    traces = []
    for ages_vary in (False, True):
        sim = Simulator(EXPERIMENT, SimOptions(duration_s=3.0))
        assert not sim._ages_vary
        sim._ages_vary = ages_vary
        traces.append(sim.run().trace)
    a, b = traces
    for name in a.names:
        assert _same(a[name].tolist(), b[name].tolist()), name
    assert Simulator(EXPERIMENT, SimOptions(duration_s=0.1, delay_s=0.01))._ages_vary
