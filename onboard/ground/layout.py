"""The live view's Foxglove layout for a fleet (docs/live-view.md), built with ``foxglove.layouts`` (the
foxglove-sdk's layout types, serialised as the Foxglove app imports them).

Left, a 3D panel on ``/scene`` (robots, slots, edges) in the ``world`` frame, seen from above. Right, tabs of
plots over the last 30 s: one per follower, its η (x and y) against the funnel's bounds ρ and -k_η ρ; the
in-neighbour ages; every robot's loop lateness (the largest per health message); under them, the ``/log``
panel. The shipped file (``onboard/ground/foxglove-layout.json``, the paper's four robots) is
:func:`layout_json` of the paper-experiment fleet; ``onboard-ctl foxglove --layout FILE`` writes the one of
any fleet.
"""

from __future__ import annotations

import json
import sys
from importlib import resources

from onboard.core.config import FleetConfig

SHIPPED = "foxglove-layout.json"
WINDOW_S = 30.0
_COLOURS = ("#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf")


def layout_json(fleet: FleetConfig) -> str:
    """The layout for ``fleet``'s robots, as JSON text."""
    import foxglove.layouts as fl

    def plot(title: str, series: list[fl.PlotSeries], y_label: str) -> fl.PlotPanel:
        return fl.PlotPanel(
            title=title,
            config=fl.PlotConfig(
                paths=series,
                show_legend=True,
                legend_display="top",
                following_view_width=WINDOW_S,
                y_axis_label=y_label,
            ),
        )

    def s(value: str, label: str, colour: str, style: str = "solid") -> fl.PlotSeries:
        return fl.PlotSeries(
            value=value,
            label=label,
            color=colour,
            enabled=True,
            timestamp_method="receiveTime",
            line_style=style,  # type: ignore[arg-type]
        )

    followers = [r.id for r in fleet.robots if r.id != fleet.leader_id]
    funnel_tabs = [
        fl.TabItem(
            title=f"η {i}",
            content=plot(
                f"robot {i}: η against its funnel",
                [
                    s(f"/robot/{i}/health.eta_x_m", "η x", _COLOURS[0]),
                    s(f"/robot/{i}/health.eta_y_m", "η y", _COLOURS[1]),
                    s(f"/robot/{i}/health.rho_m", "ρ", "#7f7f7f", "dashed"),
                    s(f"/robot/{i}/health.rho_lower_m", "-k_η ρ", "#7f7f7f", "dashed"),
                ],
                "m",
            ),
        )
        for i in followers
    ]
    ages = [
        s(f"/robot/{i}/health.age_from_{j}_ms", f"{j} → {i}", _COLOURS[n % len(_COLOURS)])
        for n, (i, j) in enumerate((i, j) for i in followers for j in fleet.in_neighbours(i))
    ]
    lateness = [
        s(f"/robot/{r.id}/health.late_max_ms", f"robot {r.id}", _COLOURS[n % len(_COLOURS)])
        for n, r in enumerate(fleet.robots)
    ]
    tabs = fl.TabContainer(
        tabs=[
            *funnel_tabs,
            fl.TabItem(title="ages", content=plot("in-neighbour ages", ages, "ms")),
            fl.TabItem(title="lateness", content=plot("loop lateness (max per 0.1 s)", lateness, "ms")),
        ]
    )
    three_d = fl.ThreeDeePanel(
        title=f"fleet {fleet.name}",
        config=fl.ThreeDeeConfig(
            follow_tf="world",
            camera_state=fl.ThreeDeeCameraState(
                distance=8.0, perspective=False, phi=0.0, target=(0.0, 0.0, 0.0)
            ),
        ),
    )
    log = fl.LogPanel(title="state and warnings", config=fl.LogConfig(topic_to_render="/log", show_name=True))
    layout = fl.Layout(
        content=fl.SplitContainer(
            direction="row",
            items=[
                fl.SplitItem(proportion=1, content=three_d),
                fl.SplitItem(
                    proportion=1,
                    content=fl.SplitContainer(
                        direction="column",
                        items=[
                            fl.SplitItem(proportion=2, content=tabs),
                            fl.SplitItem(proportion=1, content=log),
                        ],
                    ),
                ),
            ],
        )
    )
    return json.dumps(json.loads(layout.to_json()), indent=1, ensure_ascii=False) + "\n"


def write_layout(fleet: FleetConfig, path: str) -> int:
    """``onboard-ctl foxglove --layout FILE``: write the fleet's layout; 0, or 2 with one line on stderr."""
    try:
        text = layout_json(fleet)
    except ImportError:
        print("onboard-ctl: error: --layout needs the ground extra (foxglove-sdk)", file=sys.stderr)
        return 2
    try:
        with open(path, "w", encoding="utf-8") as f:
            f.write(text)
    except OSError as e:
        print(f"onboard-ctl: error: --layout {path}: {e.strerror}", file=sys.stderr)
        return 2
    print(f"layout for fleet {fleet.name} written to {path}")
    return 0


def shipped_layout() -> str:
    """The layout shipped with the package (the paper's four robots)."""
    return resources.files("onboard.ground").joinpath(SHIPPED).read_text(encoding="utf-8")
