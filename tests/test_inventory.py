"""The inventory (deploy/inventory.py): the example inventory of the paper's fleet, and errors that name the
field. Its helpers (the example, the fleet, :func:`inventory`) are shared by the other deploy tests."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from deploy.inventory import Inventory, InventoryError, load_inventory, parse_inventory
from onboard.fleetfile import load_scenario

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "deploy" / "inventory.example.yaml"
FLEET_FILE = REPO / "onboard" / "scenarios" / "paper-experiment.yaml"
FLEET = load_scenario("paper-experiment")


def inventory(**overrides: object) -> Inventory:
    """The example inventory, with top-level keys replaced by ``overrides``."""
    data = yaml.safe_load(EXAMPLE.read_text())
    data.update(overrides)
    return parse_inventory(data, FLEET)


def test_inventory_errors_name_the_field() -> None:
    with pytest.raises(InventoryError, match=r"robots: .*missing \[3\]"):
        inventory(robots={0: "a", 1: "b", 2: "c"})
    with pytest.raises(InventoryError, match=r"not in the fleet \[7\]"):
        inventory(robots={0: "a", 1: "b", 2: "c", 3: "d", 7: "e"})
    with pytest.raises(InventoryError, match=r"robots\.1\.bridge\.vendor: expected 4 hex digits"):
        inventory(robots={0: "a", 1: {"host": "b", "bridge": {"vendor": "xyz"}}, 2: "c", 3: "d"})
    with pytest.raises(InventoryError, match=r"router\.address"):
        inventory(router={"port": 7447})
    with pytest.raises(InventoryError, match=r"unknown key\(s\) \['robts'\]"):
        inventory(robts={})
    inv = inventory(robots={0: "a", 1: "b", 2: "c", 3: {"host": "d", "user": "root"}})
    assert inv.robots[0].host == "a" and inv.robots[0].user == "jetson" and inv.robots[3].user == "root"
    assert inv.time_source == "192.0.2.1"


def test_load_inventory_reports_yaml_errors(tmp_path: Path) -> None:
    p = tmp_path / "inv.yaml"
    p.write_text("robots: [unclosed\n")
    with pytest.raises(InventoryError, match="YAML error"):
        load_inventory(p, FLEET)
