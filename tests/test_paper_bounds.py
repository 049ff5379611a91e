"""tests/paper_bounds.py: a pair's final distance error is bounded per edge of the path between the two."""

from __future__ import annotations

import pytest
from paper_bounds import final_error_bound_m, graph_hops

from onboard.fleetfile import load_scenario

RHOMBUS = load_scenario("paper-experiment").shape.edges  # (0, 1), (0, 2), (1, 3), (2, 3)


def test_edges_are_one_hop_and_the_diagonals_two() -> None:
    assert [graph_hops(RHOMBUS, a, b) for a, b in ((0, 1), (1, 0), (2, 3), (1, 2), (0, 3))] == [1, 1, 1, 2, 2]
    assert final_error_bound_m(RHOMBUS, "0-1", 0.9) == pytest.approx(0.027)
    assert final_error_bound_m(RHOMBUS, "1-2", 0.9) == pytest.approx(0.054)
    assert graph_hops([(0, 1), (1, 2), (2, 3)], 3, 0) == 3  # a chain, read against the edges' direction


def test_robots_the_edges_do_not_join_are_an_error() -> None:
    with pytest.raises(ValueError, match="robots 0 and 2 are not connected"):
        graph_hops([(0, 1)], 0, 2)
