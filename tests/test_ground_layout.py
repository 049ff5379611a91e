"""The live view's Foxglove layout (onboard/ground/layout.py): the shipped file is the paper fleet's, and
every plotted path is a field that the live view publishes on a topic it advertises."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from onboard.fleetfile import load_scenario
from onboard.ground.live import health_plot

pytest.importorskip("foxglove")

from onboard.ground.layout import layout_json, shipped_layout


def _panels(node: Any) -> Iterator[dict[str, Any]]:
    if isinstance(node, dict):
        if node.get("type") == "panel":
            yield node
        for v in node.values():
            yield from _panels(v)
    elif isinstance(node, list):
        for v in node:
            yield from _panels(v)


def test_the_shipped_layout_is_the_paper_fleets() -> None:
    assert shipped_layout() == layout_json(load_scenario("paper-experiment"))


@pytest.mark.parametrize("scenario", ["paper-experiment", "wedge-5"])
def test_every_plotted_path_is_a_published_field(scenario: str) -> None:
    cfg = load_scenario(scenario)
    doc = json.loads(layout_json(cfg))
    panels = list(_panels(doc["content"]))
    kinds = [p["panelType"] for p in panels]
    assert kinds.count("ThreeDee") == 1 and kinds.count("Log") == 1
    followers = [r.id for r in cfg.robots if r.id != cfg.leader_id]
    assert kinds.count("Plot") == len(followers) + 2  # η per follower, ages, lateness
    fields_by_robot = {
        r.id: set(
            health_plot(
                {"eta_m": [0, 0], "rho_m": 1, "ages_ms": {str(j): 1 for j in cfg.in_neighbours(r.id)}}, 1.2
            )
        )
        for r in cfg.robots
    }
    paths = [s["value"] for p in panels if p["panelType"] == "Plot" for s in p["config"]["paths"]]
    assert len(paths) == 4 * len(followers) + sum(len(cfg.in_neighbours(i)) for i in followers) + len(
        cfg.robots
    )
    for path in paths:
        topic, field = path.split(".", 1)
        _, robot, rid, channel = topic.split("/")
        assert (robot, channel) == ("robot", "health") and field in fields_by_robot[int(rid)], path
    log = next(p for p in panels if p["panelType"] == "Log")
    assert log["config"]["topicToRender"] == "/log"


def test_onboard_ctl_writes_a_fleets_layout(tmp_path: Path) -> None:
    out = tmp_path / "layout.json"
    r = subprocess.run(
        [sys.executable, "-m", "onboard.ctl", "--fleet", "wedge-5", "foxglove", "--layout", str(out)],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert out.read_text(encoding="utf-8") == layout_json(load_scenario("wedge-5"))
    r = subprocess.run(
        [sys.executable, "-m", "onboard.ctl", "foxglove", "--layout", str(tmp_path / "no" / "x.json")],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "--layout" in r.stderr
