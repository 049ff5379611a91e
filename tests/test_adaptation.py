"""The adaptive law of the follower laws (onboard.core.adaptation, docs/robustness.md): Lemma 3's sat, (20)'s
robust modification (dead-zone, leakage, projection, anti-windup), and the paper's guarantees kept by the
robust mode in the noise-free case."""

from __future__ import annotations

import math
import random
import sys
from dataclasses import replace
from pathlib import Path

import pytest

from hil_mock.matrix import Case, run_case
from hil_mock.sim import SimOptions, run_sim
from onboard.core.adaptation import adapt, adapt_paper, adapt_robust, dead_zone_weight, sat
from onboard.core.ftppc import FtppcParams, FtppcState, ftppc_step
from onboard.fleetfile import load_scenario

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_ftppc import err_of, realised  # the double-integrator helpers of the law's tests


def params(mode: str = "robust", **kw: object) -> FtppcParams:
    p = FtppcParams.from_config(load_scenario("paper-experiment"))
    return replace(p, mode=mode, **kw)  # type: ignore[arg-type]


def test_sat_lemma3() -> None:
    p = params(k_sat=2.0)
    assert sat(p, 0.1) == pytest.approx(0.2)
    assert sat(p, -0.4) == pytest.approx(-0.8)
    assert sat(p, 0.5) == 1.0
    assert sat(p, -3.0) == -1.0
    for z in (-2.0, -0.3, 0.0, 0.2, 0.49, 7.0):
        assert 0.0 <= z * (math.copysign(1.0, z) - sat(p, z)) <= 1.0 / p.k_sat + 1e-15


def test_adapt_paper_is_eq20_with_the_exact_cubic_decay_and_the_cap() -> None:
    p = params("paper", kappa2=0.05)
    dt = 0.01
    x = 0.2 + dt * p.kappa1 * 0.5 * sat(p, 0.5)
    assert adapt_paper(p, 0.2, 0.5, dt) == pytest.approx(x / math.sqrt(1 + 2 * 0.05 * x * x * dt), rel=1e-15)
    assert adapt_paper(p, 0.2, -0.5, dt) == adapt_paper(p, 0.2, 0.5, dt)  # ζ sat(ζ) ≥ 0: noise only adds
    assert adapt_paper(replace(p, kappa2=0.0), 2e6, 0.0, dt) == p.delta_hat_cap


def test_adapt_dispatches_on_the_mode() -> None:
    for mode in ("paper", "robust"):
        p = params(mode)
        for dhat, zeta, xi, frozen in (
            (0.05, 0.4, 0.7, False),
            (0.05, 0.4, 0.7, True),
            (0.0, -2.0, 0.1, False),
        ):
            want = (
                adapt_robust(p, dhat, zeta, xi, 0.01, frozen)
                if mode == "robust"
                else adapt_paper(p, dhat, zeta, 0.01)
            )
            assert adapt(p, dhat, zeta, 0.01, frozen, xi) == want


def test_dead_zone_weight() -> None:
    assert dead_zone_weight(0.5, 0.0) == 1.0
    assert dead_zone_weight(0.1, 0.2) == 0.0 and dead_zone_weight(-0.2, 0.2) == 0.0
    assert dead_zone_weight(0.3, 0.2) == pytest.approx(0.5) and dead_zone_weight(-0.3, 0.2) == pytest.approx(
        0.5
    )
    assert dead_zone_weight(0.4, 0.2) == 1.0 and dead_zone_weight(-0.9, 0.2) == 1.0


def test_adapt_robust_dead_zone_leakage_projection_freeze() -> None:
    p = params(kappa2=0.0, leakage_per_s=0.5, delta_hat_max=0.4, dead_zone_xi=0.2)
    dt = 0.01
    # inside the dead-zone: only the leakage acts
    assert adapt_robust(p, 0.3, 5.0, 0.1, dt, False) == pytest.approx(0.3 * math.exp(-0.5 * dt))
    # outside: the drive κ1 ζ sat(ζ) acts, then leakage
    got = adapt_robust(p, 0.1, 0.5, 0.5, dt, False)
    assert got == pytest.approx((0.1 + dt * p.kappa1 * 0.5 * 0.5) * math.exp(-0.5 * dt))
    # projection onto [0, δ̂_max]
    assert adapt_robust(replace(p, kappa1=1e6), 0.1, 1.0, 0.9, dt, False) == 0.4
    # saturated torques: no drive (anti-windup)
    assert adapt_robust(p, 0.1, 1.0, 0.9, dt, True) == pytest.approx(0.1 * math.exp(-0.5 * dt))


def _noisy_double_integrator(p: FtppcParams, sd: float, seed: int = 1) -> tuple[FtppcState, float, float]:
    """η̈ = g + J τ (exact, 100 Hz ZOH) measured with white noise (η: sd/2, η̇: sd) for 80 s, then 40 s
    without. Returns the final state, the peak δ̂ and the final |η|."""
    rng = random.Random(seed)
    x = [0.05, -0.03, 0.0, 0.0]
    dt = 0.01
    s = FtppcState.fresh(p)
    peak = 0.0
    for n in range(int(120 / dt)):
        e = sd if n * dt < 80.0 else 0.0
        meas = (
            x[0] + rng.gauss(0, e / 2),
            x[1] + rng.gauss(0, e / 2),
            x[2] + rng.gauss(0, e),
            x[3] + rng.gauss(0, e),
        )
        s, o = ftppc_step(p, s, n * dt, dt, err_of(meas))
        peak = max(peak, s.delta_hat_x, s.delta_hat_y)
        ax, ay = realised(o)
        x = [
            x[0] + dt * x[2] + dt * dt / 2 * ax,
            x[1] + dt * x[3] + dt * dt / 2 * ay,
            x[2] + dt * ax,
            x[3] + dt * ay,
        ]
    return s, peak, math.hypot(x[0], x[1])


def test_noise_drives_the_printed_law_but_not_the_robust_one() -> None:
    """1 mm/s of velocity noise: the printed (20) integrates it into δ̂ ≫ 1 and chatters into the funnel's
    barrier; leakage + projection alone only cap it (δ̂ at its bound while the noise lasts); with the
    dead-zone δ̂ stays 0 and η converges once the noise stops."""
    paper, paper_peak, _ = _noisy_double_integrator(params("paper"), 0.001)
    capped, capped_peak, _ = _noisy_double_integrator(params(dead_zone_xi=0.0), 0.001)
    robust, robust_peak, robust_eta = _noisy_double_integrator(params(), 0.001)
    assert paper_peak > 10.0 and paper.xi_clips > 100
    assert capped_peak == params().delta_hat_max and capped.xi_clips == 0
    assert robust_peak < 0.01 and robust.xi_clips == 0 and robust_eta < 1e-5


@pytest.mark.parametrize("scenario", ["paper-experiment", "paper-simulation"])
def test_dead_zone_keeps_the_funnel_under_a_constant_disturbance(scenario: str) -> None:
    """The price of the dead-zone: a constant δ is compensated only down to the dead-zone, so the steady error
    is larger than without it (tests/test_ftppc.py), but η stays inside its funnel, S never reaches the
    barrier, and the error stays a fraction of ρ∞."""
    p = FtppcParams.from_config(load_scenario(scenario))
    assert p.mode == "robust" and p.dead_zone_xi == 0.3
    x = [0.3 * p.rho0_m, -0.2 * p.rho0_m, 0.0, 0.0]
    dt = 0.01
    s = FtppcState.fresh(p)
    for n in range(int(200 / dt)):
        s, o = ftppc_step(p, s, n * dt, dt, err_of(tuple(x)))  # type: ignore[arg-type]
        assert -p.k_eta * o.rho < x[0] < o.rho and -p.k_eta * o.rho < x[1] < o.rho
        ax, ay = realised(o)
        ax, ay = ax + 0.05, ay - 0.05
        x = [
            x[0] + dt * x[2] + dt * dt / 2 * ax,
            x[1] + dt * x[3] + dt * dt / 2 * ay,
            x[2] + dt * ax,
            x[3] + dt * ay,
        ]
    assert s.xi_clips == 0
    assert abs(x[0]) < 0.5 * p.rho_inf_m and abs(x[1]) < 0.5 * p.rho_inf_m


# --- the paper's guarantees in the noise-free case, robust mode ------------------------------------------


@pytest.mark.slow
def test_paper_experiment_robust_ideal_keeps_the_paper_claims() -> None:
    cfg = load_scenario("paper-experiment")
    assert cfg.controller.mode == "robust"
    rep = run_sim(cfg, SimOptions()).report
    assert rep["funnel_held"] and rep["leader_in_front"]
    assert max(e["final_error_m"] for e in rep["edges"].values()) < 0.01 * 0.9
    assert max(a["final_error_deg"] for a in rep["angles"].values()) < 1.0


@pytest.mark.slow
def test_paper_simulation_robust_ideal_keeps_the_funnel() -> None:
    """The first 150 s of the 470 s simulation: the funnel's whole transient and the start of the turn."""
    rep = run_sim(load_scenario("paper-simulation"), SimOptions(duration_s=150.0)).report
    assert rep["funnel_held"] and rep["leader_in_front"]


@pytest.mark.slow
def test_the_dead_zone_is_what_stops_the_chatter_in_the_loop() -> None:
    """chain-4 with sensors, 30 ± 10 ms and 2 % loss, 30 s: without the dead-zone δ̂ drifts to its bound and
    the wheels chatter at the torque limit; with it the torques stay small."""
    base = Case("chain-4", "robust", "delay+loss", duration_s=30.0)
    without = run_case(replace(base, overrides=(("dead_zone_xi", 0.0),)))
    with_dz = run_case(base)
    assert without.max_torque_nm > 1.5
    assert with_dz.max_torque_nm < 0.5 and with_dz.funnel_held
