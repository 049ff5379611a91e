"""Benchmark/measurement of the robust mode: the scenario matrix, the ablations behind its choices, the
residual δ that the feed-forward removes, and the cost of the robust pieces per tick.

    .venv/bin/python bench/bench_matrix.py [--seeds 0,1,2] [--workers 2] [--quick]

Prints numbers; never part of the tests. Sections:

1. the matrix (the table of ``hil-mock matrix``): scenario x {paper, robust} x {ideal, noise, delay+loss};
2. ablations of the robust adaptive law on the library under delay+loss (sensors on, 30 ± 10 ms, 2 % loss):
   no dead-zone, no projection bound (δ̂_max 1 m/s²), the defaults;
3. the residual δ_i of eq. (7) at the chain's turn step, with and without the feed-forward;
4. µs per call of the robust pieces (extrapolation, shaping step, robust adaptation).
"""

from __future__ import annotations

import argparse
import time

from hil_mock.matrix import DEFAULT_SCENARIOS, cases, format_matrix, measure_residual, run_matrix
from onboard.core.adaptation import adapt_robust
from onboard.core.extrapolate import extrapolate_state
from onboard.core.ftppc import FtppcParams
from onboard.core.leader import leader_reference
from onboard.core.model import RobotState
from onboard.core.shaping import ReferenceShaper
from onboard.fleetfile import load_scenario

LIBRARY = ("wedge-5", "chain-4", "rhombus-steps")


def per_call_us(fn: object, n: int = 20_000) -> float:
    f = fn  # a zero-argument callable
    t0 = time.perf_counter()
    for _ in range(n):
        f()  # type: ignore[operator]
    return (time.perf_counter() - t0) / n * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help="one seed, no ablations")
    args = ap.parse_args()
    seeds = [0] if args.quick else [int(s) for s in args.seeds.split(",")]

    print("== 1. matrix (worst over seeds", seeds, ")")
    t0 = time.perf_counter()
    res = run_matrix(cases(DEFAULT_SCENARIOS, seeds=seeds), workers=args.workers)
    print(format_matrix(res))
    print(f"({len(res)} runs, {time.perf_counter() - t0:.0f} s wall)\n")

    if not args.quick:
        print("== 2. ablations of the robust adaptive law, delay+loss, seeds", seeds)
        for label, over in (
            ("no dead-zone (dead_zone_xi 0)", (("dead_zone_xi", 0.0),)),
            ("no tight projection (delta_hat_max 1)", (("delta_hat_max", 1.0),)),
            ("projection 0.2 (delta_hat_max 0.2)", (("delta_hat_max", 0.2),)),
            ("defaults (dead_zone_xi 0.3, delta_hat_max 0.1)", ()),
        ):
            rs = run_matrix(
                cases(LIBRARY, ["robust"], ["delay+loss"], seeds, overrides=over), workers=args.workers
            )
            print(label)
            print(format_matrix(rs))
        print()

    print("== 3. residual δ_i = η̈ - g - J τ at chain-4's turn step (13.5-16 s), peak m/s²")
    for i, r in measure_residual("chain-4", 13.5, 16.0).items():
        print(
            f"  follower {i}: without feed-forward {r['peak_without_ff']:.4f}, with {r['peak_with_ff']:.5f}"
        )
    print()

    print("== 4. µs per call")
    st = RobotState(1.0, 2.0, 0.3, 0.15, 0.05, 0.3, 0.05, 0.01, 0.02, 0.001)
    print(f"  extrapolate_state          {per_call_us(lambda: extrapolate_state(st, 0.03, 0.15)):.2f}")
    cfg = load_scenario("chain-4")
    sh = ReferenceShaper.from_config(cfg)
    ref = leader_reference(cfg.leader, 14.0)
    clock = [0.0]

    def shape() -> None:
        clock[0] += 0.01
        sh.step(clock[0], ref)

    print(f"  ReferenceShaper.step       {per_call_us(shape):.2f}")
    p = FtppcParams.from_config(cfg)
    us = per_call_us(lambda: adapt_robust(p, 0.05, 0.2, 0.5, 0.01, False))
    print(f"  adapt_robust               {us:.2f}")


if __name__ == "__main__":
    main()
