"""The per-robot controllers (onboard.core.robot): the follower's law comes from the registry by kind."""

from __future__ import annotations

from dataclasses import replace

import pytest

from onboard.core import laws
from onboard.core.config import FleetConfig
from onboard.core.formation import Formation, FormationError, initial_states
from onboard.core.ftppc import ControlOutput, FtppcParams, FtppcState, ftppc_step, init_ftppc
from onboard.core.laws import Law, register
from onboard.core.robot import FollowerController
from onboard.fleetfile import load_scenario

EXPERIMENT = load_scenario("paper-experiment")


def with_kind(cfg: FleetConfig, kind: str) -> FleetConfig:
    return replace(cfg, controller=replace(cfg.controller, kind=kind))  # type: ignore[arg-type]


def test_the_follower_takes_the_law_registered_under_its_kind(monkeypatch: pytest.MonkeyPatch) -> None:
    """A law registered under a new name is what FollowerController runs when controller.kind names it."""
    monkeypatch.setattr(laws, "_LAWS", dict(laws._LAWS))  # registered for this test only
    calls: list[str] = []

    def init(p: FtppcParams, t_s: float, err: FormationError) -> FtppcState:
        calls.append("init")
        return init_ftppc(p, t_s, err)

    def step(
        p: FtppcParams, st: FtppcState, t_s: float, dt_s: float, err: FormationError
    ) -> tuple[FtppcState, ControlOutput]:
        calls.append("step")
        return ftppc_step(p, st, t_s, dt_s, err)

    mine = register(Law("mine", init, step))
    f = Formation.from_config(EXPERIMENT)
    sts = initial_states(EXPERIMENT, f)
    nbs = {j: sts[j] for j in f.in_neighbours(3)}
    ctl = FollowerController(with_kind(EXPERIMENT, "mine"), f, 3)
    ref = FollowerController(EXPERIMENT, f, 3)
    assert ctl.law is mine and ref.law is laws.follower_law("ftppc")
    assert ctl.start(0.0, sts[3], nbs) == ref.start(0.0, sts[3], nbs)
    assert ctl.step(0.5, 0.01, sts[3], nbs) == ref.step(0.5, 0.01, sts[3], nbs)
    assert calls == ["init", "step"] and ctl.state == ref.state


def test_an_unknown_kind_is_refused_with_the_registered_names() -> None:
    f = Formation.from_config(EXPERIMENT)
    with pytest.raises(
        ValueError, match=r"controller.kind: unknown follower law 'pid'; registered: ftppc, ft"
    ):
        FollowerController(with_kind(EXPERIMENT, "pid"), f, 3)


def test_kind_ft_runs_the_comparison_law() -> None:
    f = Formation.from_config(EXPERIMENT)
    assert FollowerController(with_kind(EXPERIMENT, "ft"), f, 1).law is laws.follower_law("ft")
