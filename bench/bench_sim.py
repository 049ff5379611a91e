"""Benchmark of the lockstep simulator: simulated seconds per wall second, and where the time goes.

    .venv/bin/python bench/bench_sim.py [--scenario NAME] [--duration S] [--rate HZ]

Prints numbers; never part of the tests. The aim is >= 100 simulated s per wall s for the paper's 4 robots
at 1 kHz physics.
"""

from __future__ import annotations

import argparse
import os
import time

from hil_mock.plant import Plant
from hil_mock.sim import SimOptions, Simulator
from onboard.core.config import PlantConfig
from onboard.core.model import Pose, VehicleParams, WheelTorques
from onboard.fleetfile import load_scenario


def bench_plant(n: int = 200_000, friction: bool = False) -> float:
    """µs per physics sub-step of one plant (recording the head point, as the simulator does); frictionless,
    or with the fleet file's default friction (rolling and turning)."""
    pc = (
        PlantConfig()
        if friction
        else PlantConfig(rolling_resistance=0.0, drag_n_per_mps=0.0, yaw_drag_nm_per_radps=0.0)
    )
    p = Plant(
        VehicleParams(),
        Pose(0.0, 0.0, 0.0),
        0.1,
        0.0,
        rolling_resistance=pc.rolling_resistance,
        drag_n_per_mps=pc.drag_n_per_mps,
        yaw_drag_nm_per_radps=pc.yaw_drag_nm_per_radps,
    )
    p.set_torques(WheelTorques(0.06, 0.06, 0.07, 0.07))
    t0 = time.perf_counter()
    for _ in range(n // 10):
        p.advance_n(10, 1e-3, record=True)
    return (time.perf_counter() - t0) / n * 1e6


def bench_sim(scenario: str, duration: float | None, rate: float | None) -> None:
    cfg = load_scenario(scenario)
    sim = Simulator(cfg, SimOptions(duration_s=duration, rate_hz=rate))
    n_ticks = round(sim.cfg.duration_s / sim.dt_s)
    t_tick = t_phys = 0.0
    cpu0 = time.process_time()
    wall0 = time.perf_counter()
    for _ in range(n_ticks):
        a = time.perf_counter()
        sim.tick()
        b = time.perf_counter()
        sim.advance_physics()
        c = time.perf_counter()
        t_tick += b - a
        t_phys += c - b
    wall = time.perf_counter() - wall0
    cpu = time.process_time() - cpu0
    sim_s = n_ticks * sim.dt_s
    robots = len(sim.plants)
    print(
        f"{scenario}: {sim_s:.0f} simulated s in {wall:.2f} wall s = {sim_s / wall:.0f}x real time "
        f"({sim_s / cpu:.0f}x per CPU second of this process; {robots} robots, "
        f"control {sim.cfg.rates.control_hz:g} Hz, physics {1 / sim.h_s:g} Hz)"
    )
    print(
        f"  per control tick: decisions + publish + record {t_tick / n_ticks * 1e6:.0f} µs, "
        f"physics ({sim.n_sub} steps x {robots} plants + funnel check) {t_phys / n_ticks * 1e6:.0f} µs"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", action="append", help="default: both paper scenarios")
    ap.add_argument("--duration", type=float, help="simulated seconds (default: the scenario's)")
    ap.add_argument("--rate", type=float, help="control rate, Hz (default: the scenario's)")
    args = ap.parse_args()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"load average {load:.2f} on {os.cpu_count()} CPUs")
    print(
        f"plant: {bench_plant():.2f} µs per physics sub-step "
        f"({bench_plant(friction=True):.2f} µs with the default friction)"
    )
    for name in args.scenario or ["paper-experiment", "paper-simulation"]:
        bench_sim(name, args.duration, args.rate)


if __name__ == "__main__":
    main()
