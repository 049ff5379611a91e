"""Leader reference shaping: the leader only asks for what the whole formation can follow
(docs/design.md §4.10).

A rigid formation turns about the leader: slot i, at s_i = slot_i - slot_L in the leader frame, has the
velocity and acceleration (leader frame, head points, h the head offset, c_i = h + s_x,i)

    V_i = [v - ω s_y,  ω c_i]
    A_i = [v̇ - h ω² - α s_y - ω² s_x,  v ω + h α + α s_x - ω² s_y]

and its follower's heading is an internal state that converges to the direction ψ_i of V_i with the rate
|V_i|/h. A step in ω makes ψ_i jump (the far slots must swing at once), a step in v̇ or α a jump of the
slots' accelerations by v̇ + α|s|: the paper's ramps (43), (45) hide this; a user's step-wise profile does not.

Limits (:func:`derive_limits`), from the shape, the graph (only robots reachable through edges have slots
that move with the leader, i.e. all of them), the vehicle and the torque limit τ_max:

- turn rate: a minimum turning radius R_min = max(2 L_y, L_c / tan 60°, 2 h), |ω| ≤ v / R_min, with
  L_y = max |s_y|, L_c = max |c_i|: the inner slots keep at least half the leader's forward speed and no
  follower's heading is more than 60° off the leader's;
- speed: v ≥ v_floor (a quarter of the profile's largest speed): the formation always moves forward;
- turn acceleration α_max and speed change a_v,max: the largest scale s (α = s/R_ref, a_v = s, R_ref =
  max(R_min, max |s_i|)) for which :func:`torque_bound` (a bound of every slot's and the leader's wheel torque
  for exact rigid tracking, worst over the speed range) stays within ``shaping_budget`` · τ_max; a_v is also
  kept ≤ α_max R_min so that slowing down never outruns the turn-rate limit;
- turn jerk: α_max / 0.25 s (smoothness for the leader's tracker, not needed for feasibility).

:class:`ReferenceShaper` applies them to any profile (steps included): v through a rate limiter, ω through a
jerk-limited second-order filter (time-optimal braking curve), both exact where the profile already obeys
the limits. It reports each interval during which it had to change the profile and why.

:func:`ideal_follower_torques` computes the exact requirement (the followers' heading dynamics integrated),
used by the tests to check that the shaped reference never needs more than τ_max. Pure, :mod:`math`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

from onboard.core.config import FleetConfig, LeaderConfig
from onboard.core.leader import LeaderReference, leader_reference
from onboard.core.model import VehicleParams

MAX_FOLLOWER_HEADING_RAD = math.radians(60.0)
JERK_TIME_S = 0.25
V_FLOOR_FRACTION = 0.25
MERGE_S = 0.5  # s: limited intervals closer than this are reported as one
_TOL_V = 1e-3  # m/s: shaped and raw references count as equal within this (the report's threshold)
_TOL_W = 1e-3  # rad/s (a ramp's lag in the jerk-limited filter, a²/2j, stays below it)


@dataclass(frozen=True)
class ShapingLimits:
    """What the shaped reference obeys. r_min_m: minimum turning radius (|ω| ≤ v / r_min_m)."""

    r_min_m: float
    v_floor_mps: float
    v_max_mps: float
    alpha_max_radps2: float
    jerk_max_radps3: float
    dv_max_mps2: float
    torque_budget_nm: float
    l_y_m: float
    l_c_m: float

    def omega_max(self, v_mps: float) -> float:
        return max(v_mps, 0.0) / self.r_min_m


def _levers(slots: dict[int, tuple[float, float]], leader_id: int) -> list[tuple[float, float]]:
    lx, ly = slots[leader_id]
    return [(sx - lx, sy - ly) for k, (sx, sy) in slots.items() if k != leader_id]


def profile_speed_range(lead: LeaderConfig, duration_s: float) -> tuple[float, float]:
    """(smallest, largest) speed the user's profile asks for over [0, duration_s]."""
    if lead.profile != "piecewise":
        return lead.v_mps, lead.v_mps
    vals: list[float] = []
    segs = lead.segments
    for k, s in enumerate(segs):
        t_end = segs[k + 1].t_start_s if k + 1 < len(segs) else max(duration_s, s.t_start_s)
        vals += [s.v_mps, s.v_mps + s.dv_mps2 * (t_end - s.t_start_s)]
    return min(vals), max(vals)


def torque_bound(vehicle: VehicleParams, lim: ShapingLimits, v_mps: float, alpha: float, dv: float) -> float:
    """An upper bound of the wheel torque (N·m) any slot's follower, or the leader, needs to track the rigid
    formation exactly at speed v with |α| ≤ alpha, |v̇| ≤ dv and |ω| ≤ v / r_min (docs/robustness.md).

    Follower i: |v̇_i| ≤ |V̇| + |V| Ė, |ω̇_i| ≤ (|V̇| sin e + |V| Ė) / h, with Ė the bound of the heading
    error's rate (ψ̇ plus the drift of the equilibrium e* = asin(h ω / |V|)); wheel = (r/4)(m |v̇| + (I/l) |ω̇|).
    """
    m, iz, lt, h, r = (
        vehicle.mass_kg,
        vehicle.inertia_kgm2,
        vehicle.half_track_m,
        vehicle.head_offset_m,
        vehicle.wheel_radius_m,
    )
    v = max(v_mps, 1e-6)
    w = v / lim.r_min_m
    ly, lc = lim.l_y_m, lim.l_c_m
    v_min = v - w * ly
    v_max = v + w * (ly + lc)
    vdot = dv + alpha * (ly + lc)
    psi_dot = lc * (v * alpha + w * dv) / (v_min * v_min)
    sin_e = min(1.0, h * w / v_min)
    cos_e = math.sqrt(max(1.0 - sin_e * sin_e, 1e-6))
    estar_dot = h * (alpha * v_max + w * vdot) / (v_min * v_min * cos_e)
    e_dot = 2.0 * (psi_dot + estar_dot)  # factor 2: the heading error's transient may overshoot once
    sin_tr = min(1.0, sin_e + e_dot * h / v_min)
    acc = vdot + v_max * e_dot
    yaw_acc = (vdot * sin_tr + v_max * e_dot) / h
    follower = 0.25 * r * (m * acc + iz / lt * yaw_acc)
    leader = 0.25 * r * (m * dv + iz / lt * alpha)
    return max(follower, leader)


def derive_limits(cfg: FleetConfig) -> ShapingLimits:
    """The admissible turn rate, turn acceleration, jerk and speed change of the leader (module docstring)."""
    veh = cfg.vehicle
    h = veh.head_offset_m
    levers = _levers(cfg.shape.slots, cfg.leader_id)
    l_y = max((abs(sy) for _, sy in levers), default=0.0)
    l_c = max((abs(h + sx) for sx, _ in levers), default=h)
    r_min = max(2.0 * l_y, l_c / math.tan(MAX_FOLLOWER_HEADING_RAD), 2.0 * h)
    r_ref = max(r_min, max((math.hypot(sx, sy) for sx, sy in levers), default=0.0))
    v_lo, v_hi = profile_speed_range(cfg.leader, cfg.duration_s)
    v_hi = max(v_hi, 1e-3)
    v_floor = max(V_FLOOR_FRACTION * v_hi, 0.0)
    v_lo = max(v_lo, v_floor)
    budget = cfg.leader.shaping_budget * cfg.controller.torque_limit_nm
    proto = ShapingLimits(r_min, v_floor, v_hi, 0.0, 0.0, 0.0, budget, l_y, l_c)

    def worst(scale: float) -> float:
        a_v = min(scale, scale / r_ref * r_min)
        return max(torque_bound(veh, proto, v, scale / r_ref, a_v) for v in (v_lo, v_hi))

    lo, hi = 0.0, 1.0
    while worst(hi) < budget and hi < 1e6:
        lo, hi = hi, hi * 2.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if worst(mid) <= budget:
            lo = mid
        else:
            hi = mid
    alpha_max = lo / r_ref
    return ShapingLimits(
        r_min_m=r_min,
        v_floor_mps=v_floor,
        v_max_mps=v_hi,
        alpha_max_radps2=alpha_max,
        jerk_max_radps3=alpha_max / JERK_TIME_S,
        dv_max_mps2=min(lo, alpha_max * r_min),
        torque_budget_nm=budget,
        l_y_m=l_y,
        l_c_m=l_c,
    )


@dataclass
class _Event:
    t_start_s: float
    t_end_s: float
    max_dv_mps: float = 0.0
    max_dw_radps: float = 0.0
    causes: set[str] = field(default_factory=set)


class ReferenceShaper:
    """Applies :class:`ShapingLimits` to the user's reference, tick by tick (module docstring).

    :meth:`step` takes the raw reference at t_s and returns the shaped one (its v̇, ω̇ are the shaped
    derivatives). :meth:`report` says when and why it had to change the profile.
    """

    def __init__(self, limits: ShapingLimits) -> None:
        self.limits = limits
        self._t: float | None = None
        self.v = 0.0
        self.w = 0.0
        self.a = 0.0
        self.dv = 0.0
        self._events: list[_Event] = []
        self._open: _Event | None = None
        self.limited_ticks = 0
        self.ticks = 0

    @staticmethod
    def from_config(cfg: FleetConfig) -> ReferenceShaper:
        return ReferenceShaper(derive_limits(cfg))

    def step(self, t_s: float, raw: LeaderReference) -> LeaderReference:
        L = self.limits
        causes: set[str] = set()
        v_t = raw.v_mps
        if v_t < L.v_floor_mps:
            v_t = L.v_floor_mps
            causes.add("speed below the floor")
        if self._t is None:  # start on the (clamped) reference, at rest in α
            self._t = t_s
            self.v = v_t
            w_cap = L.omega_max(self.v)
            self.w = min(max(raw.omega_radps, -w_cap), w_cap)
            if self.w != raw.omega_radps:
                causes.add("turn rate")
            self._note(t_s, raw, causes)
            return LeaderReference(self.v, self.w, 0.0, 0.0)
        dt = t_s - self._t
        self._t = t_s
        if dt <= 0.0:
            return LeaderReference(self.v, self.w, self.dv, self.a)
        # speed: rate limiter (exact on ramps slower than dv_max)
        step_v = v_t - self.v
        cap_v = L.dv_max_mps2 * dt
        if abs(step_v) > cap_v:
            step_v = math.copysign(cap_v, step_v)
            causes.add("speed change")
        self.v += step_v
        self.dv = step_v / dt
        # turn rate: jerk-limited second-order filter towards the clamped target
        w_cap = L.omega_max(self.v)
        w_t = raw.omega_radps
        if abs(w_t) > w_cap:
            w_t = math.copysign(w_cap, w_t)
            causes.add("turn rate")
        e = w_t - self.w
        # braking curve of the discrete jerk-limited filter: from α, braking at j in steps of dt turns
        # α² / (2 j) + α dt / 2 more, so α ≤ sqrt((j dt / 2)² + 2 j |e|) - j dt / 2 lands on w_t
        jd = 0.5 * L.jerk_max_radps3 * dt
        brake = math.sqrt(jd * jd + 2.0 * L.jerk_max_radps3 * abs(e)) - jd
        a_des = math.copysign(min(L.alpha_max_radps2, brake, abs(e) / dt), e)
        da = a_des - self.a
        cap_a = L.jerk_max_radps3 * dt
        if abs(da) > cap_a:
            da = math.copysign(cap_a, da)
        self.a += da
        if abs(self.a) >= L.alpha_max_radps2 * (1.0 - 1e-9):
            causes.add("turn acceleration")
        self.w += self.a * dt
        out = LeaderReference(self.v, self.w, self.dv, self.a)
        self._note(t_s, raw, causes)
        return out

    def _note(self, t_s: float, raw: LeaderReference, causes: set[str]) -> None:
        self.ticks += 1
        dv = abs(self.v - raw.v_mps)
        dw = abs(self.w - raw.omega_radps)
        limited = dv > _TOL_V or dw > _TOL_W
        if not limited:
            self._open = None
            return
        self.limited_ticks += 1
        ev = self._open
        if ev is None and self._events and t_s - self._events[-1].t_end_s < MERGE_S:
            ev = self._open = self._events[-1]  # the tail of the same manoeuvre
        if ev is None:
            ev = _Event(t_s, t_s)
            self._events.append(ev)
            self._open = ev
        ev.t_end_s = t_s
        ev.max_dv_mps = max(ev.max_dv_mps, dv)
        ev.max_dw_radps = max(ev.max_dw_radps, dw)
        ev.causes |= causes or {"filter lag"}

    @property
    def events(self) -> list[str]:
        """One line per interval during which the shaped reference differed from the user's."""
        return [
            f"t {e.t_start_s:.2f}-{e.t_end_s:.2f} s: reference shaped (max |dv| {e.max_dv_mps:.4f} m/s, "
            f"max |dω| {e.max_dw_radps:.4f} rad/s; {', '.join(sorted(e.causes))})"
            for e in self._events
        ]

    def report(self) -> dict[str, object]:
        L = self.limits
        return {
            "limits": {
                "r_min_m": L.r_min_m,
                "v_floor_mps": L.v_floor_mps,
                "alpha_max_radps2": L.alpha_max_radps2,
                "jerk_max_radps3": L.jerk_max_radps3,
                "dv_max_mps2": L.dv_max_mps2,
                "torque_budget_nm": L.torque_budget_nm,
            },
            "limited_ticks": self.limited_ticks,
            "ticks": self.ticks,
            "events": self.events,
        }


def shaped_profile(
    cfg: FleetConfig, dt_s: float, duration_s: float | None = None
) -> list[tuple[float, LeaderReference]]:
    """The shaped reference of a fleet file sampled every dt_s over its duration (for tests and plots)."""
    shaper = ReferenceShaper.from_config(cfg)
    n = round((cfg.duration_s if duration_s is None else duration_s) / dt_s)
    return [(k * dt_s, shaper.step(k * dt_s, leader_reference(cfg.leader, k * dt_s))) for k in range(n + 1)]


def ideal_follower_torques(
    vehicle: VehicleParams,
    levers: Iterable[tuple[float, float]],
    refs: Sequence[tuple[float, LeaderReference]],
) -> list[float]:
    """Per slot (s_x, s_y relative to the leader's head point), the peak wheel torque its follower needs to
    track the rigid formation *exactly* along the reference samples ``refs`` (t, reference), and last the
    leader's own peak. The follower's heading dynamics φ̇ = ω_i - ω are integrated (explicit midpoint at the
    samples' spacing) from their equilibrium at the first sample. Module docstring for V_i, A_i.
    """
    m, iz, lt, h, r = (
        vehicle.mass_kg,
        vehicle.inertia_kgm2,
        vehicle.half_track_m,
        vehicle.head_offset_m,
        vehicle.wheel_radius_m,
    )

    def body(phi: float, sx: float, sy: float, ref: LeaderReference) -> tuple[float, float, float]:
        v, w, dv, a = ref.v_mps, ref.omega_radps, ref.dv_mps2, ref.domega_radps2
        vx, vy = v - w * sy, w * (h + sx)
        ax = dv - h * w * w - a * sy - w * w * sx
        ay = v * w + h * a + a * sx - w * w * sy
        c, s = math.cos(phi), math.sin(phi)
        vi = c * vx + s * vy
        wi = (-s * vx + c * vy) / h
        abx = c * ax + s * ay
        aby = -s * ax + c * ay
        dvi = abx + h * wi * wi
        dwi = (aby - vi * wi) / h
        tq = 0.25 * r * (m * abs(dvi) + iz / lt * abs(dwi))
        return wi - w, tq, vi

    out: list[float] = []
    for sx, sy in levers:
        r0 = refs[0][1]
        vx, vy = r0.v_mps - r0.omega_radps * sy, r0.omega_radps * (h + sx)
        speed = math.hypot(vx, vy)
        phi = math.atan2(vy, vx) - math.asin(max(-1.0, min(1.0, h * r0.omega_radps / speed)))
        peak = 0.0
        for k in range(len(refs) - 1):
            t0, ra = refs[k]
            t1, rb = refs[k + 1]
            dt = t1 - t0
            dphi, tq, _ = body(phi, sx, sy, ra)
            peak = max(peak, tq)
            mid = phi + 0.5 * dt * dphi
            r_mid = LeaderReference(
                0.5 * (ra.v_mps + rb.v_mps),
                0.5 * (ra.omega_radps + rb.omega_radps),
                ra.dv_mps2,
                ra.domega_radps2,
            )
            dphi_mid, _, _ = body(mid, sx, sy, r_mid)
            phi += dt * dphi_mid
        out.append(peak)
    lead = max(0.25 * r * (m * abs(ref.dv_mps2) + iz / lt * abs(ref.domega_radps2)) for _, ref in refs)
    out.append(lead)
    return out
