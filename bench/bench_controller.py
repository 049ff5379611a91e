"""µs per follower control step: formation_error + the controller step (FT-PPC and FT), 2 in-neighbours.

Timed as CPU time of this process (time.process_time), best of --repeat. A trivial float function call is
timed in the same run as a baseline, so the ratio says how much Python
work a step is on this machine whatever its speed (a Jetson Nano's A57 is roughly 3-5x slower per call than
a desktop core). Prints one line per case; never part of the tests.

    .venv/bin/python bench/bench_controller.py [--n 20000] [--repeat 5]
"""

from __future__ import annotations

import argparse
import time
import timeit
from dataclasses import replace

from onboard.core.formation import Formation, formation_error, formation_frame, initial_states
from onboard.core.ftppc import FtppcParams
from onboard.core.laws import follower_law
from onboard.fleetfile import load_scenario


def _trivial(x: float) -> float:
    return x * 1.0000001 + 1e-9


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=20000, help="steps per timing")
    ap.add_argument("--repeat", type=int, default=5, help="timings; the best is reported")
    args = ap.parse_args()

    cfg = load_scenario("paper-experiment")
    f = Formation.from_config(cfg)
    sts = initial_states(cfg, f)
    i = 3  # two in-neighbours (1, 2): the costliest follower of the paper's graph
    # a moving, turning scene so that no branch is trivially skipped (η̇ ≠ 0, ω ≠ 0)
    moving = {"frame_omega_radps": 0.03}
    sts = {k: replace(s, v_mps=0.1 + 0.01 * k, omega_radps=0.02 * k, **moving) for k, s in sts.items()}
    own = sts[i]

    def us_per_call(fn) -> float:  # type: ignore[no-untyped-def]
        # CPU time of this process: other processes on a busy machine do not count (their cache effects do)
        best = min(timeit.repeat(fn, number=args.n, repeat=args.repeat, timer=time.process_time))
        return best / args.n * 1e6

    base = us_per_call(lambda: _trivial(0.5))
    print(f"baseline trivial float call: {base:.3f} us")
    frame_us = us_per_call(lambda: formation_frame(f, i, own, sts))
    err_us = us_per_call(lambda: formation_error(f, i, own, sts))
    print(f"formation_frame: {frame_us:.2f} us ({frame_us / base:.0f}x baseline)")
    print(f"formation_error: {err_us:.2f} us ({err_us / base:.0f}x baseline)")
    for kind in ("ftppc", "ft"):
        for mode in ("paper", "robust"):
            p = replace(FtppcParams.from_config(cfg), kind=kind, mode=mode)
            law = follower_law(kind)
            init, step = law.init, law.step
            e0 = formation_error(f, i, own, sts)
            st = init(p, 0.0, e0)

            def tick(p=p, step=step, st=st) -> None:  # type: ignore[no-untyped-def]
                e = formation_error(f, i, own, sts)
                step(p, st, 1.0, 0.01, e)

            us = us_per_call(tick)
            ok = "ok" if us < 50.0 else "OVER the 50 us budget"
            print(
                f"follower step {kind:5s} {mode:6s} (formation_error + step): {us:.2f} us "
                f"({us / base:.0f}x baseline, {100 * us / 10_000:.2f}% of a 100 Hz tick) {ok}"
            )


if __name__ == "__main__":
    main()
