"""hil_mock.fleetgen: generated fleets of any size, valid fleet files with an acyclic graph."""

from __future__ import annotations

import importlib.resources
from pathlib import Path
from typing import Any

import pytest
import yaml

from hil_mock.fleetgen import grid_fleet_data, grid_shape, main
from onboard.core.config import parse_fleet
from onboard.core.formation import build_formation
from onboard.fleetfile import load_scenario


def _base() -> dict[str, Any]:
    text = (importlib.resources.files("onboard") / "scenarios" / "paper-experiment.yaml").read_text()
    data: dict[str, Any] = yaml.safe_load(text)
    return data


@pytest.mark.parametrize("n", [2, 5, 17, 200])
def test_grid_is_a_valid_fleet_rooted_at_the_leader(n: int) -> None:
    cfg = parse_fleet(grid_fleet_data(_base(), n), "grid")
    assert len(cfg.robots) == n
    f = build_formation(cfg.shape, cfg.leader_id, cfg.vehicle)
    assert f.topo_order[0] == cfg.leader_id and len(f.topo_order) == n
    assert all(1 <= len(f.in_edges[k]) <= 2 for k in f.ids if k != cfg.leader_id)
    base = load_scenario("paper-experiment")
    assert cfg.controller == base.controller and cfg.funnel == base.funnel and cfg.rates == base.rates


def test_slots_are_rows_behind_the_leader_spacing_apart() -> None:
    slots, edges = grid_shape(7, width=3, spacing_m=1.0)
    assert slots[0] == (0.0, 0.0)
    assert [slots[k] for k in (1, 2, 3)] == [(-1.0, 1.0), (-1.0, 0.0), (-1.0, -1.0)]
    assert [slots[k] for k in (4, 5, 6)] == [(-2.0, 1.0), (-2.0, 0.0), (-2.0, -1.0)]
    assert {(0, 1), (0, 2), (0, 3)} <= set(edges)
    assert {(1, 4), (2, 4), (2, 5), (3, 6), (2, 6)} <= set(edges)


def test_user_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--robots", "1", "--out", str(tmp_path / "x.yaml")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("fleetgen: robots:") and err.count("\n") == 1


def test_writes_a_fleet_file_load_scenario_reads(tmp_path: Path) -> None:
    out = tmp_path / "grid.yaml"
    assert main(["--robots", "12", "--out", str(out), "--duration", "3"]) == 0
    cfg = load_scenario(str(out))
    assert len(cfg.robots) == 12 and cfg.duration_s == 3.0
