"""Generated fleets of any size for the simulator's scaling runs: a leader and N - 1 followers in rows.

``python -m hil_mock.fleetgen --robots 200 --out grid-200.yaml`` writes a fleet file (then ``hil-mock sim
--fleet grid-200.yaml``); bench/bench_sim.py uses :func:`grid_fleet_data` the same way.

The shape: the leader's slot at the origin, the followers in rows of ``width`` behind it, ``spacing_m``
apart (row r at x = -r · spacing, columns centred on y = 0). Every follower of the first row reads the
leader; a follower of a later row reads the robot straight ahead of it and, where there is one, the next
one towards the centre line of the row ahead (two in-neighbours, like the paper's robot 3), so the graph
is acyclic and rooted at the leader. Each robot starts at its slot (the leader's heading 0) displaced by a
seeded offset of at most ``offset_m`` per axis, at the base scenario's initial speed. Everything else
(vehicle, controller, funnel, leader profile, rates, plant, network) is the base scenario's, unchanged.
"""

from __future__ import annotations

import argparse
import importlib.resources
import math
import random
import sys
from pathlib import Path
from typing import Any

import yaml

__all__ = ["grid_fleet_data", "grid_shape"]

DEFAULT_SPACING_M = 0.9
DEFAULT_OFFSET_M = 0.1


def grid_shape(
    n_robots: int, width: int | None = None, spacing_m: float = DEFAULT_SPACING_M
) -> tuple[dict[int, tuple[float, float]], list[tuple[int, int]]]:
    """(slots, edges (j, i): i reads j) of ``n_robots`` robots, robot 0 the leader (module docstring).

    ``width``: followers per row (default ceil(sqrt(n - 1))).
    """
    if n_robots < 2:
        raise ValueError(f"robots: expected at least 2 (a leader and a follower), got {n_robots}")
    if not (spacing_m > 0.0 and math.isfinite(spacing_m)):
        raise ValueError(f"spacing: expected a finite distance > 0 m, got {spacing_m}")
    n_f = n_robots - 1
    w = width if width is not None else math.ceil(math.sqrt(n_f))
    if w < 1:
        raise ValueError(f"width: expected at least 1 follower per row, got {w}")
    slots: dict[int, tuple[float, float]] = {0: (0.0, 0.0)}
    where: dict[tuple[int, int], int] = {}
    edges: list[tuple[int, int]] = []
    for k in range(1, n_robots):
        row, col = divmod(k - 1, w)
        n_row = min(w, n_f - row * w)  # robots in this row (the last one may be short)
        y = (0.5 * (n_row - 1) - col) * spacing_m
        slots[k] = (-(row + 1) * spacing_m, y)
        where[(row, col)] = k
        if row == 0:
            edges.append((0, k))
            continue
        ahead = where[(row - 1, col)]
        edges.append((ahead, k))
        inward = col + 1 if y > 0.0 else col - 1 if y < 0.0 else None
        if inward is not None and (row - 1, inward) in where:
            edges.append((where[(row - 1, inward)], k))
    return slots, edges


def grid_fleet_data(
    base: dict[str, Any],
    n_robots: int,
    *,
    width: int | None = None,
    spacing_m: float = DEFAULT_SPACING_M,
    offset_m: float = DEFAULT_OFFSET_M,
    seed: int = 0,
) -> dict[str, Any]:
    """A fleet file's data: ``base`` (a fleet file's data, e.g. a shipped scenario's YAML) with ``n_robots``
    robots on :func:`grid_shape` instead of its own robots and shape."""
    slots, edges = grid_shape(n_robots, width, spacing_m)
    lead: dict[str, Any] = next((r for r in base.get("robots", ()) if r.get("role") == "leader"), {})
    v0 = float(lead.get("initial_v_mps", 0.0))
    rng = random.Random(f"fleetgen:{seed}")
    robots = []
    for k, (x, y) in slots.items():
        dx, dy = (rng.uniform(-offset_m, offset_m) for _ in range(2))
        robots.append(
            {
                "id": k,
                "role": "leader" if k == 0 else "follower",
                "initial_pose": [x + dx, y + dy, 0.0],
                "initial_v_mps": v0,
                "initial_omega_radps": 0.0,
            }
        )
    out = {key: value for key, value in base.items() if key not in ("robots", "shape", "name")}
    return {
        "name": f"grid-{n_robots}",
        "robots": robots,
        "shape": {"slots": {k: list(p) for k, p in slots.items()}, "edges": [list(e) for e in edges]},
        **out,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m hil_mock.fleetgen", description=__doc__.split("\n")[0])
    ap.add_argument("--robots", type=int, required=True, metavar="N", help="robots, leader included (>= 2)")
    ap.add_argument("--out", type=Path, required=True, metavar="FILE", help="the fleet file to write")
    ap.add_argument("--base", default="paper-experiment", metavar="NAME|FILE", help="the base scenario")
    ap.add_argument("--width", type=int, metavar="W", help="followers per row (default ceil(sqrt(N - 1)))")
    ap.add_argument("--duration", type=float, metavar="S", help="duration_s (default: the base's)")
    args = ap.parse_args(argv)
    try:
        if Path(args.base).is_file():
            text = Path(args.base).read_text(encoding="utf-8")
        else:
            text = (importlib.resources.files("onboard") / "scenarios" / f"{args.base}.yaml").read_text(
                encoding="utf-8"
            )
        base = yaml.safe_load(text)
        data = grid_fleet_data(base, args.robots, width=args.width)
    except (OSError, ValueError, yaml.YAMLError) as e:
        print(f"fleetgen: {e}", file=sys.stderr)
        return 2
    if args.duration is not None:
        data["duration_s"] = args.duration
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
