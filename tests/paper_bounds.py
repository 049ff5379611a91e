"""How far the fleet tests let a pair of robots' distance end from the shape's (a helper of
tests/test_fleet.py and tests/test_qemu_stm32.py; not a test file).

Each follower's formation error η_i is against its in-neighbours (eq. (6)): the paper's claim bounds the
distance error of a pair joined by a graph edge. A pair that is not an edge (the rhombus's diagonals, 1-2
through the leader and 0-3 through robot 1 or 2) is bounded by the edges of a path between them: its error
is at most the sum of theirs (for 1-2, p_1 - p_2 - d_12 = η_1 - η_2 when both read only the leader). In the
clean-clone CI of 18 December the diagonal 1-2 ended 28.5 mm off while robots 1 and 2 kept their |η_x| at
most 11.2 and 17.7 mm over the last 10 s, in opposite directions (the formation had turned 93°: world x is
its lateral axis), every edge at most 14.6 mm.
"""

from __future__ import annotations

from collections.abc import Iterable

FINAL_EDGE_REL = 0.03
"""A graph edge's final distance error, as a share of the side (the experiment's d = 0.9 m: 27 mm)."""


def graph_hops(edges: Iterable[Iterable[int]], a: int, b: int) -> int:
    """The fewest edges between robots ``a`` and ``b``, the edges' directions ignored."""
    near: dict[int, set[int]] = {}
    for j, i in edges:
        near.setdefault(j, set()).add(i)
        near.setdefault(i, set()).add(j)
    seen, frontier, hops = {a}, {a}, 0
    while b not in frontier:
        frontier = {k for f in frontier for k in near.get(f, ())} - seen
        if not frontier:
            raise ValueError(f"robots {a} and {b} are not connected by the shape's edges")
        seen |= frontier
        hops += 1
    return hops


def final_error_bound_m(edges: Iterable[Iterable[int]], pair: str, side_m: float) -> float:
    """The bound on the final distance error of ``pair`` (a report key, ``"1-2"``): the edge bound once per
    edge of the shortest path between the two."""
    a, b = (int(x) for x in pair.split("-"))
    return FINAL_EDGE_REL * side_m * graph_hops(edges, a, b)
