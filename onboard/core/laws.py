"""The follower laws by name: what a follower law provides, and the registry ``controller.kind`` picks from.

A follower law turns the formation error of one follower (η, η̇, g, J of eq. 6-7, :mod:`.formation`) into
its wheel torques, tick by tick, with a state of its own. Registered:

- ``ftppc``: the paper's FT-PPC, eq. (10), (15)-(20) with Remark 5 at the start (:mod:`.ftppc`);
- ``ft``: the comparison law of Section V-B, eq. (47) (:mod:`.ft`).

Both adapt δ̂ by :mod:`.adaptation` (eq. 20 with Lemma 3's sat, or its robust modification in mode
``robust``). Adding a law is its module (an ``init`` and a ``step`` with the signatures of
:class:`FollowerLaw`) plus one :func:`register` line at the end of this module; ``controller.kind`` then
selects it (:class:`onboard.core.robot.FollowerController` looks it up with :func:`follower_law`).

The registry is filled once, at import, by the :func:`register` lines below; nothing changes it afterwards.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from onboard.core.formation import FormationError
from onboard.core.ft import ft_step, init_ft
from onboard.core.ftppc import ControlOutput, FtppcParams, FtppcState, ftppc_step, init_ftppc

Init = Callable[[FtppcParams, float, FormationError], FtppcState]
Step = Callable[[FtppcParams, FtppcState, float, float, FormationError], tuple[FtppcState, ControlOutput]]

RECORDED_COLUMNS: dict[str, str] = {
    "eta": "eta_{a}_m",
    "s": "S_{a}",
    "xi": "xi_{a}",
    "delta_hat": "delta_hat_{a}",
    "u": "u_{a}",
}
"""Per-axis quantities a law can record: the :class:`onboard.core.robot.StepOutput` field (a pair (x, y))
and its trace column, ``<i>.`` + the template with ``a`` ∈ :data:`onboard.core.formation.AXES`
(hil_mock/report.py and onboard/recording.py document the columns)."""

FOLLOWER_RECORDED: tuple[str, ...] = tuple(RECORDED_COLUMNS)
"""What both registered laws record: η, S, ξ, δ̂ and u per axis (ρ and the margin: for every law)."""


class FollowerLaw(Protocol):
    """What a follower law provides. The state is an :class:`~onboard.core.ftppc.FtppcState` (δ̂ and the
    effective k_s per axis, the start time t0, the barrier clips and the notes of the start, which the
    daemon logs and the simulator reports); the output a :class:`~onboard.core.ftppc.ControlOutput`."""

    @property
    def name(self) -> str:
        """The ``controller.kind`` that selects it."""
        ...

    @property
    def recorded(self) -> tuple[str, ...]:
        """The per-axis quantities its trace records, keys of :data:`RECORDED_COLUMNS`, in column order."""
        ...

    def init(self, params: FtppcParams, t_s: float, err: FormationError, /) -> FtppcState:
        """The state at the start t_s from the initial formation error (for the FT-PPC: Remark 5)."""
        ...

    def step(
        self, params: FtppcParams, state: FtppcState, t_s: float, dt_s: float, err: FormationError, /
    ) -> tuple[FtppcState, ControlOutput]:
        """One tick at t_s: the new state (δ̂ advanced over dt_s, the time until the next tick) and the
        output (torques, the commanded head-point acceleration for feed-forward, what to record). An
        uninitialised state is initialised first (t0 = t_s)."""
        ...


@dataclass(frozen=True)
class Law:
    """A follower law made of its module's two functions (satisfies :class:`FollowerLaw`)."""

    name: str
    init: Init
    step: Step
    recorded: tuple[str, ...] = FOLLOWER_RECORDED


_LAWS: dict[str, FollowerLaw] = {}


def register(law: FollowerLaw) -> FollowerLaw:
    """Add ``law`` under ``law.name`` (ValueError if the name is taken or a recorded quantity unknown)."""
    if law.name in _LAWS:
        raise ValueError(f"follower law {law.name!r} is already registered")
    unknown = [q for q in law.recorded if q not in RECORDED_COLUMNS]
    if unknown:
        raise ValueError(f"follower law {law.name!r}: unknown recorded quantities {unknown}")
    _LAWS[law.name] = law
    return law


def registered() -> tuple[str, ...]:
    """The names of the registered laws, in registration order."""
    return tuple(_LAWS)


def follower_law(kind: str) -> FollowerLaw:
    """The law registered as ``kind``; ValueError naming the registered ones if there is none."""
    law = _LAWS.get(kind)
    if law is None:
        names = ", ".join(registered())
        raise ValueError(f"controller.kind: unknown follower law {kind!r}; registered: {names}")
    return law


register(Law("ftppc", init_ftppc, ftppc_step))
register(Law("ft", init_ft, ft_step))
