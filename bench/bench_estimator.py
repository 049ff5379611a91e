"""Estimator benchmark: update cost per telemetry frame, the accuracy of each heading fusion, and δ̂.

    .venv/bin/python bench/bench_estimator.py             # cost, µs per frame, vs a bare baseline
    .venv/bin/python bench/bench_estimator.py --accuracy  # errors after the experiment's 70 s leader motion
    .venv/bin/python bench/bench_estimator.py --accuracy --long --seeds 3  # the simulation's 470 s motion
    .venv/bin/python bench/bench_estimator.py --delta-hat [--duration S]  # δ̂ with sensors off/on (§4.8)

Cost: the same 14 000 recorded frames (70 s at 200 Hz) through each estimator; the baseline is the least an
odometry can do per frame (modular deltas, mean and difference of the wheels, one cos/sin), in plain Python,
timed in the same run. Accuracy: seeds 0-4, default sensors, skid-steer slip 0 and 0.1, and a gyro whose
bias wanders 10x the datasheet's (warm-up); final and worst errors of heading and centroid position.
δ̂ (docs/design.md §4.8): paper-experiment in the simulator, controller mode paper and robust, ideal sensing
and --sensors, seeds 0-2: the largest δ̂ of any follower axis over time and at the end, when it first exceeds
0.5, whether the funnel held, and the worst |η| of the last 10 s.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from dataclasses import replace

from hil_mock.sensors import SensorSuite, kinematic_states
from onboard.core.config import LeaderConfig, RatesConfig, SensorsConfig
from onboard.core.estimator import Calibrator, Estimator, EstimatorParams
from onboard.core.leader import leader_reference
from onboard.core.model import Pose, RawSensorFrame, VehicleParams

VEH = VehicleParams()
POSE0 = Pose(0.52, -0.3, 0.0)
RATE = 200.0


EXPERIMENT_LEADER = LeaderConfig(profile="paper-experiment")
SIMULATION_LEADER = LeaderConfig(profile="paper-simulation")


def omega_eq45(t: float) -> float:
    """ω_L of the experiment, eq. (45) (onboard.core.leader)."""
    return leader_reference(EXPERIMENT_LEADER, t).omega_radps


def omega_eq43(t: float) -> float:
    """ω_L of the simulation, eq. (43) (onboard.core.leader)."""
    return leader_reference(SIMULATION_LEADER, t).omega_radps


# Leader motions: (label, v, ω(t), duration)
EXPERIMENT = ("the experiment's 70 s leader motion (eq. 45, 0.1 m/s)", 0.1, omega_eq45, 70.0)
SIMULATION = ("the simulation's 470 s leader motion (eq. 43, 1 m/s)", 1.0, omega_eq43, 470.0)


def params(cfg: SensorsConfig, fusion: str) -> EstimatorParams:
    return replace(EstimatorParams.from_sections(VEH, cfg, RatesConfig()), fusion=fusion)


def record(cfg: SensorsConfig, seed: int, motion=EXPERIMENT):  # type: ignore[no-untyped-def]
    """Calibration frames (2 s standstill), then (truth, frame) pairs of the leader's motion."""
    _, v, omega, duration_s = motion
    suite = SensorSuite(cfg, VEH, seed)
    cal = [
        suite.sample(st.t_s, st)
        for st in kinematic_states(lambda t: 0.0, lambda t: 0.0, 2.0, RATE, VEH, POSE0, substeps=1)
    ]
    run = [
        (st, suite.sample(2.0 + 1.0 / RATE + st.t_s, st))
        for st in kinematic_states(lambda t: v, omega, duration_s, RATE, VEH, POSE0, substeps=2)
    ]
    return cal, run


def calibrated(cfg: SensorsConfig, fusion: str, cal: list[RawSensorFrame], v0: float = 0.1) -> Estimator:
    par = params(cfg, fusion)
    c = Calibrator(par)
    for s in cal:
        c.add(s)
    return Estimator(par, POSE0, c.result(), initial_v_mps=v0)


class BareOdometry:
    """Baseline: encoder dead reckoning with no validation, no fusion, no speed filter."""

    def __init__(self) -> None:
        self.x = self.y = self.th = 0.0
        self.t: int | None = None
        self.c: tuple[int, ...] = ()
        k = 2 * math.pi * VEH.wheel_radius_m / 1440
        self.kd, self.kth = k / 4, k / (4 * VEH.half_track_m)

    def update(self, f: RawSensorFrame) -> None:
        t, c = f.mcu_time_us, f.encoder_counts
        if self.t is None:
            self.t, self.c = t, c
            return
        d = [((ci - cl + (1 << 31)) % (1 << 32)) - (1 << 31) for ci, cl in zip(c, self.c, strict=True)]
        self.t, self.c = t, c
        ds = (d[0] + d[1] + d[2] + d[3]) * self.kd
        dth = (d[2] + d[3] - d[0] - d[1]) * self.kth
        thm = self.th + 0.5 * dth
        self.x += ds * math.cos(thm)
        self.y += ds * math.sin(thm)
        self.th += dth


def bench_cost(repeats: int) -> None:
    cfg = replace(SensorsConfig(), wheel_slip=0.1)
    cal, run = record(cfg, 0)
    frames = [s for _, s in run]  # the RawSensorFrames the daemon hands its estimator
    n = len(frames)
    print(
        f"estimator update cost, {n} frames (70 s at 200 Hz), best of {repeats}; "
        f"Python {sys.version.split()[0]}"
    )
    print(f"{'what':34s} {'µs/frame':>9s} {'x baseline':>10s} {'core at 200 Hz':>15s}")
    rows: list[tuple[str, float]] = []

    def timed(name: str, make) -> None:
        best = math.inf
        for _ in range(repeats):
            obj = make()
            up = obj.update
            t0 = time.perf_counter()
            for f in frames:
                up(f)
            best = min(best, time.perf_counter() - t0)
        rows.append((name, best / n * 1e6))

    timed("baseline: bare encoder odometry", BareOdometry)
    for fusion in ("encoders", "gyro", "complementary", "kalman"):
        timed(f"Estimator fusion={fusion}", lambda fusion=fusion: calibrated(cfg, fusion, cal))
    base = rows[0][1]
    for name, us in rows:
        print(f"{name:34s} {us:9.2f} {us / base:10.1f} {us * 200 / 1e4:14.2f}%")
    c = Calibrator(params(cfg, "kalman"))
    t0 = time.perf_counter()
    for s in cal:
        c.add(s)
    print(f"{'Calibrator.add':34s} {(time.perf_counter() - t0) / len(cal) * 1e6:9.2f}")


def bench_accuracy(seeds: int, motion=EXPERIMENT) -> None:  # type: ignore[no-untyped-def]
    cases = [
        ("no slip", replace(SensorsConfig(), wheel_slip=0.0)),
        ("slip 0.1", replace(SensorsConfig(), wheel_slip=0.1)),
        (
            "slip 0.1, bias walk x10",
            replace(SensorsConfig(), wheel_slip=0.1, gyro_bias_walk_dps_per_sqrt_s=0.005),
        ),
    ]
    print(f"accuracy after {motion[0]}, seeds 0-{seeds - 1}: mean (max) over seeds")
    print(
        f"{'case':25s} {'fusion':14s} {'final |Δθ| mrad':>18s} {'worst |Δθ| mrad':>18s} "
        f"{'final |Δp| mm':>16s}"
    )
    for label, cfg in cases:
        recs = [record(cfg, seed, motion) for seed in range(seeds)]
        for fusion in ("kalman", "complementary", "gyro", "encoders"):
            fin_th, worst_th, fin_p = [], [], []
            for cal, run in recs:
                est = calibrated(cfg, fusion, cal, motion[1])
                w = 0.0
                for st, s in run:
                    o = est.update(s)
                    w = max(w, abs(o.yaw_rad - st.yaw_rad))
                fin_th.append(abs(o.yaw_rad - st.yaw_rad) * 1e3)
                worst_th.append(w * 1e3)
                fin_p.append(math.hypot(o.pose.x_m - st.x_m, o.pose.y_m - st.y_m) * 1e3)

            def fmt(xs: list[float]) -> str:
                return f"{statistics.fmean(xs):7.2f} ({max(xs):7.2f})"

            print(f"{label:25s} {fusion:14s} {fmt(fin_th):>18s} {fmt(worst_th):>18s} {fmt(fin_p):>16s}")


def bench_delta_hat(duration_s: float, seeds: int) -> None:
    from hil_mock.sim import SimOptions, run_sim
    from onboard.fleetfile import load_scenario

    base = load_scenario("paper-experiment")
    print(f"δ̂ in paper-experiment, {duration_s:g} s, seeds 0-{seeds - 1} (max over follower axes)")
    print(
        f"{'mode':7s} {'sensing':8s} {'seed':>4s} {'max δ̂':>8s} {'final δ̂':>9s} {'δ̂ > 0.5 at':>11s} "
        f"{'funnel':>6s} {'max |η| last 10 s':>18s}"
    )
    for mode in ("paper", "robust"):
        cfg = replace(base, controller=replace(base.controller, mode=mode))
        for sensors in (False, True):
            for seed in range(seeds):
                res = run_sim(cfg, SimOptions(seed=seed, sensors=sensors, duration_s=duration_s))
                tr = res.trace
                cols = [tr[c] for c in tr.columns if ".delta_hat_" in c]
                t = tr["t_s"]
                top = [max(c[k] for c in cols) for k in range(len(t))]
                over = next((f"{t[k]:.1f} s" for k in range(len(t)) if top[k] > 0.5), "never")
                rep = res.report
                eta = max(a["max_abs_eta_last10s_m"] for a in rep["axes"].values())
                print(
                    f"{mode:7s} {'sensors' if sensors else 'ideal':8s} {seed:4d} "
                    f"{max(top):8.3f} {top[-1]:9.3f} "
                    f"{over:>11s} {rep['funnel_held']!s:>6s} {eta * 1e3:15.2f} mm",
                    flush=True,
                )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--accuracy", action="store_true", help="fusion accuracy table instead of the cost")
    ap.add_argument("--long", action="store_true", help="--accuracy on the simulation's 470 s leader motion")
    ap.add_argument("--delta-hat", action="store_true", help="δ̂ drift with sensors off/on, both modes")
    ap.add_argument("--duration", type=float, default=70.0, help="simulated seconds for --delta-hat")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--seeds", type=int, default=5)
    a = ap.parse_args()
    if a.accuracy:
        bench_accuracy(a.seeds, SIMULATION if a.long else EXPERIMENT)
    elif a.delta_hat:
        bench_delta_hat(a.duration, min(a.seeds, 3))
    else:
        bench_cost(a.repeats)


if __name__ == "__main__":
    main()
