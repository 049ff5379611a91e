"""The inventory (deploy/inventory.py): the example inventory of the paper's fleet, and errors that name the
field. Its helpers (the example, the fleet, :func:`inventory`) are shared by the other deploy tests."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from deploy.inventory import Inventory, InventoryError, load_inventory, parse_inventory, with_systemd_versions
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


def test_architecture_and_systemd_version_per_host() -> None:
    """Robots default to aarch64, the router to x86_64; ``systemd`` at the top is every robot's, a host's own
    wins; both are validated with the field named."""
    inv = inventory()
    assert {r.arch for r in inv.robots.values()} == {"aarch64"} and inv.router.arch == "x86_64"
    assert {r.systemd for r in inv.robots.values()} == {237} and inv.router.systemd == 249
    inv = inventory(robots={0: "a", 1: {"host": "b", "systemd": 249, "arch": "x86_64"}, 2: "c", 3: "d"})
    assert inv.robots[1].systemd == 249 and inv.robots[1].arch == "x86_64" and inv.robots[2].systemd == 237
    assert inventory(systemd=None).robots[0].systemd is None  # to be asked of the host
    for bad, match in (
        ({"systemd": "237"}, r"^<inventory>: systemd: expected the host.s systemd version, an integer >= 2"),
        ({"systemd": 232}, r"systemd: .*>= 237 .*got 232"),
        ({"robots": {0: "a", 1: {"host": "b", "systemd": True}, 2: "c", 3: "d"}}, r"robots\.1\.systemd: "),
        ({"robots": {0: {"host": "a", "arch": "arm64"}, 1: "b", 2: "c", 3: "d"}},
         r"robots\.0\.arch: expected one of aarch64, x86_64 \(uname -m\), got 'arm64'"),
        ({"router": {"address": "r", "arch": "amd64"}}, r"router\.arch: expected one of aarch64, x86_64"),
        ({"router": {"address": "r", "systemd": 9999.5}}, r"router\.systemd: "),
    ):  # fmt: skip
        with pytest.raises(InventoryError, match=match):
            inventory(**bad)


def test_unknown_systemd_versions_are_asked_of_the_hosts() -> None:
    asked: list[tuple[str, str]] = []

    def probe(target: str, where: str) -> int:
        asked.append((target, where))
        return 245

    inv = inventory(systemd=None, robots={0: "a", 1: {"host": "b", "systemd": 249}, 2: "c", 3: "d"})
    done = with_systemd_versions(inv, probe)
    assert asked == [("jetson@a", "robots.0.systemd"), ("jetson@c", "robots.2.systemd"),
                     ("jetson@d", "robots.3.systemd")]  # fmt: skip
    assert [r.systemd for r in done.robots.values()] == [245, 249, 245, 245] and done.router.systemd == 249
    asked.clear()
    unmanaged = inventory(router={"address": "192.0.2.1"})  # no host: not installed over ssh
    assert with_systemd_versions(unmanaged, probe).router.systemd == 237 and asked == []
    assert with_systemd_versions(inventory(router={"host": "e", "user": "u"}), probe).router.systemd == 245
    assert asked == [("u@e", "router.systemd")]
