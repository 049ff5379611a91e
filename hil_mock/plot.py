"""Paper-style figures from a trace (Figs. 5-7 / 10-12): trajectories with formation snapshots, distances,
interior angles, η and S inside their funnels, wheel torques.

matplotlib is the optional ``plot`` extra (``pip install 'formation-onboard[plot]'``); it is imported only
when a plot is drawn, never by the simulator or the report.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any

from hil_mock.report import (
    Trace,
    angles_at,
    axis_k_s,
    desired_angles,
    desired_distances,
    polygon_order,
    rho,
)
from onboard.core.config import FleetConfig
from onboard.core.formation import AXES
from onboard.core.model import WHEELS

__all__ = ["matplotlib_missing", "plot_trace", "require_matplotlib"]

_COLOURS = ("#d62728", "#1f77b4", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf")


def require_matplotlib() -> Any:
    """Import matplotlib with a non-interactive backend, or raise RuntimeError saying how to get it."""
    try:
        import matplotlib
    except ImportError:
        raise RuntimeError(
            "plotting needs matplotlib, the optional 'plot' extra: pip install 'formation-onboard[plot]'"
        ) from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def matplotlib_missing(prog: str) -> bool:
    """For a CLI before a long run: True, after one line on stderr naming the fix, if plots are impossible."""
    try:
        require_matplotlib()
    except RuntimeError as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return True
    return False


def _colour(cfg: FleetConfig, rid: int) -> str:
    ids = [r.id for r in cfg.robots]
    return _COLOURS[ids.index(rid) % len(_COLOURS)]


def _label(cfg: FleetConfig, rid: int) -> str:
    return "L" if rid == cfg.leader_id else str(rid)


def _snapshot_indices(t: list[float], count: int = 5) -> list[int]:
    """Sample indices at evenly spaced times including the first and the last."""
    n = len(t)
    if n <= count:
        return list(range(n))
    t0, t1 = t[0], t[-1]
    out: list[int] = []
    k = 0
    for m in range(count):
        target = t0 + (t1 - t0) * m / (count - 1)
        while k < n - 1 and t[k] < target:
            k += 1
        out.append(k)
    return sorted(set(out))


def _funnel_figure(plt: Any, cfg: FleetConfig, trace: Trace, followers: list[int], kz: int) -> Any:
    """S_x, S_y (top) and η_x, η_y (bottom) with their funnels over the first kz samples."""
    f = cfg.funnel
    t = list(trace["t_s"])[:kz]
    rh = [rho(cfg, tk) for tk in t]
    fig, axes = plt.subplots(2, 2, figsize=(11, 7.5), sharex=True)
    for col, a in enumerate(AXES):
        ax_s, ax_e = axes[0][col], axes[1][col]
        drawn_ks: set[float] = set()
        for i in followers:
            colour = _colour(cfg, i)
            s_name, e_name = f"{i}.S_{a}", f"{i}.eta_{a}_m"
            if s_name in trace:
                ax_s.plot(t, trace[s_name][:kz], color=colour, lw=1.1, label=f"S{i},{a}")
            if e_name in trace:
                ax_e.plot(t, trace[e_name][:kz], color=colour, lw=1.1, label=f"η{i},{a}")
            ks = axis_k_s(cfg, trace, i, a)
            if ks not in drawn_ks:
                drawn_ks.add(ks)
                style = ("--", ":", "-.")[(len(drawn_ks) - 1) % 3]
                ax_s.plot(t, [ks * r for r in rh], color="k", lw=0.9, ls=style)
                lower = [-ks * f.k_eta * r for r in rh]
                ax_s.plot(t, lower, color="k", lw=0.9, ls=style, label=f"funnel, k_s={ks:.3g}")
        ax_e.plot(t, rh, color="k", lw=0.9, ls="--")
        ax_e.plot(t, [-f.k_eta * r for r in rh], color="k", lw=0.9, ls="--", label="funnel ρ, -k_η ρ")
        ax_s.set_title(f"S_{a} in [-k_s k_η ρ, k_s ρ]")
        ax_e.set_title(f"η_{a} in [-k_η ρ, ρ]")
        ax_e.set_xlabel("t (s)")
        ax_s.set_ylabel("S")
        ax_e.set_ylabel("η (m)")
        for axx in (ax_s, ax_e):
            axx.grid(alpha=0.3)
            axx.legend(fontsize=7, ncol=2)
    return fig


def plot_trace(cfg: FleetConfig, trace: Trace, out_dir: str | Path, note: str | None = None) -> list[Path]:
    """Write the figures into ``out_dir`` (created); returns the paths written. ``note``: said in every
    title (e.g. that the states are the robots' estimates)."""
    plt = require_matplotlib()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t = list(trace["t_s"])
    ids = [r.id for r in cfg.robots]
    followers = [r.id for r in cfg.robots if r.role != "leader"]
    title = f"{cfg.name} ({trace.meta.get('controller', cfg.controller.kind)}{'; ' + note if note else ''})"
    written: list[Path] = []

    def save(fig: Any, name: str) -> None:
        path = out / name
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)

    # --- trajectories with formation snapshots (Fig. 5a / 10a)
    fig, ax = plt.subplots(figsize=(8, 7))
    for rid in ids:
        ax.plot(
            trace[f"{rid}.x_m"],
            trace[f"{rid}.y_m"],
            color=_colour(cfg, rid),
            lw=1.2,
            label=f"robot {_label(cfg, rid)}",
        )
    order = polygon_order(cfg)
    pairs = list(desired_distances(cfg))
    for k in _snapshot_indices(t):
        pts = {rid: (trace[f"{rid}.x_m"][k], trace[f"{rid}.y_m"][k]) for rid in ids}
        poly = [*order, order[0]]
        ax.plot([pts[r][0] for r in poly], [pts[r][1] for r in poly], color="0.35", lw=0.8, ls="--")
        for key in pairs:
            ra, rb = (int(s) for s in key.split("-"))
            ax.plot([pts[ra][0], pts[rb][0]], [pts[ra][1], pts[rb][1]], color="0.75", lw=0.5, zorder=1)
        for rid in ids:
            yaw = trace[f"{rid}.yaw_rad"][k]
            ax.plot(*pts[rid], marker=(3, 0, math.degrees(yaw) - 90), ms=9, color=_colour(cfg, rid), zorder=3)
        ax.annotate(
            f"t={t[k]:.0f} s", pts[cfg.leader_id], textcoords="offset points", xytext=(6, 6), fontsize=8
        )
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"{title}: head-point trajectories and formation snapshots")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    save(fig, "trajectories.png")

    # --- distances (Fig. 5b) and interior angles (Fig. 5c)
    want = desired_distances(cfg)
    fig, (ax_d, ax_a) = plt.subplots(2, 1, figsize=(9, 7.5), sharex=True)
    for n, (key, d_des) in enumerate(want.items()):
        ra, rb = (int(s) for s in key.split("-"))
        d = [
            math.hypot(
                trace[f"{ra}.x_m"][k] - trace[f"{rb}.x_m"][k], trace[f"{ra}.y_m"][k] - trace[f"{rb}.y_m"][k]
            )
            for k in range(len(t))
        ]
        colour = _COLOURS[n % len(_COLOURS)]
        name = f"d {_label(cfg, ra)}-{_label(cfg, rb)}"
        ax_d.plot(t, d, color=colour, lw=1.2, label=name)
        ax_d.axhline(d_des, color=colour, lw=0.8, ls=":")
    ax_d.set_ylabel("distance (m)")
    ax_d.set_title(f"{title}: distances between head points (dotted: desired)")
    ax_d.grid(alpha=0.3)
    ax_d.legend(fontsize=8, ncol=3)
    want_ang = desired_angles(cfg)
    series = {r: [0.0] * len(t) for r in sorted(want_ang)}
    for k in range(len(t)):
        for r, ang in angles_at(cfg, trace, k).items():
            series[r][k] = math.degrees(ang)
    for r, vals in series.items():
        ax_a.plot(t, vals, color=_colour(cfg, r), lw=1.2, label=f"Δ at {_label(cfg, r)}")
        ax_a.axhline(math.degrees(want_ang[r]), color=_colour(cfg, r), lw=0.8, ls=":")
    ax_a.set_ylabel("interior angle (deg)")
    ax_a.set_xlabel("t (s)")
    ax_a.set_title("interior angles of the formation polygon (dotted: desired)")
    ax_a.grid(alpha=0.3)
    ax_a.legend(fontsize=8, ncol=4)
    fig.tight_layout()
    save(fig, "distances_angles.png")

    # --- S and η inside their funnels (Fig. 6 / 11): the whole run, and the transient (3 / k_ρ)
    t_zoom = t[0] + 3.0 / cfg.funnel.k_rho_per_s
    kz = next((k for k, tk in enumerate(t) if tk > t_zoom), len(t))
    fig = _funnel_figure(plt, cfg, trace, followers, len(t))
    fig.suptitle(f"{title}: sliding manifolds and formation errors inside their funnels")
    fig.tight_layout()
    save(fig, "funnels.png")
    if kz < len(t):
        fig = _funnel_figure(plt, cfg, trace, followers, kz)
        fig.suptitle(f"{title}: the first {t[kz - 1] - t[0]:.0f} s (3 / k_ρ) of the funnels")
        fig.tight_layout()
        save(fig, "funnels_zoom.png")

    # --- wheel torques (Fig. 7 / 12)
    fig, (ax_l, ax_r) = plt.subplots(2, 1, figsize=(9, 6.5), sharex=True)
    for rid in ids:
        colour = _colour(cfg, rid)
        for ax_side, wheels in ((ax_l, WHEELS[:2]), (ax_r, WHEELS[2:])):
            for w, style in zip(wheels, ("-", "--"), strict=True):
                name = f"{rid}.tau_{w}_nm"
                if name in trace:
                    ax_side.plot(
                        t, trace[name], color=colour, lw=1.0, ls=style, label=f"{_label(cfg, rid)} {w}"
                    )
    lim = cfg.controller.torque_limit_nm
    # The first instants (the approach from the initial errors) can dwarf the rest: if so, scale the axes to
    # the torques after the first 5% of the run and say what was clipped.
    k5 = next((k for k, tk in enumerate(t) if tk >= t[0] + 0.05 * (t[-1] - t[0])), 0)
    peak_all = peak_late = 0.0
    for rid in ids:
        for w in WHEELS:
            name = f"{rid}.tau_{w}_nm"
            if name in trace:
                mags = [abs(v) for v in trace[name] if not math.isnan(v)]
                peak_all = max([peak_all, *mags])
                peak_late = max([peak_late, *mags[k5:]])
    clip = peak_late > 0.0 and 3.0 * peak_late < peak_all
    for ax_side, side in ((ax_l, "left"), (ax_r, "right")):
        ax_side.set_ylabel("torque (N·m)")
        note = (
            f"; y clipped to ±{1.3 * peak_late:.2g} (peak {peak_all:.2g} before {t[k5]:.0f} s)"
            if clip
            else ""
        )
        ax_side.set_title(f"{side} wheels (front solid, rear dashed; limit ±{lim:g} N·m){note}", fontsize=10)
        if clip:
            ax_side.set_ylim(-1.3 * peak_late, 1.3 * peak_late)
        ax_side.grid(alpha=0.3)
        if ax_side.get_legend_handles_labels()[0]:  # a recording without these torques draws no line
            ax_side.legend(fontsize=7, ncol=4)
    ax_r.set_xlabel("t (s)")
    fig.suptitle(f"{title}: wheel torques")
    fig.tight_layout()
    save(fig, "torques.png")
    return written
