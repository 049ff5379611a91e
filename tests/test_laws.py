"""The follower-law registry (onboard.core.laws): the registered laws, lookup by name, registration."""

from __future__ import annotations

import pytest

from onboard.core import laws
from onboard.core.ft import ft_step, init_ft
from onboard.core.ftppc import ftppc_step, init_ftppc
from onboard.core.laws import RECORDED_COLUMNS, FollowerLaw, Law, follower_law, register, registered


@pytest.fixture
def scratch_registry(monkeypatch: pytest.MonkeyPatch) -> None:
    """A copy of the registry for one test, so that what the test registers is gone afterwards."""
    monkeypatch.setattr(laws, "_LAWS", dict(laws._LAWS))


def test_the_papers_two_laws_are_registered_by_name() -> None:
    assert registered() == ("ftppc", "ft")
    ppc, ft = follower_law("ftppc"), follower_law("ft")
    assert (ppc.name, ppc.init, ppc.step) == ("ftppc", init_ftppc, ftppc_step)
    assert (ft.name, ft.init, ft.step) == ("ft", init_ft, ft_step)
    # both record η, S, ξ, δ̂, u per axis, in the trace's column order
    assert ppc.recorded == ft.recorded == ("eta", "s", "xi", "delta_hat", "u")
    assert [RECORDED_COLUMNS[q] for q in ppc.recorded] == [
        "eta_{a}_m",
        "S_{a}",
        "xi_{a}",
        "delta_hat_{a}",
        "u_{a}",
    ]


def test_an_unknown_kind_names_the_registered_ones() -> None:
    with pytest.raises(ValueError, match=r"unknown follower law 'pid'; registered: ftppc, ft"):
        follower_law("pid")


@pytest.mark.usefixtures("scratch_registry")
def test_register_adds_a_law_and_refuses_a_taken_name_or_an_unknown_quantity() -> None:
    mine: FollowerLaw = Law("mine", init_ftppc, ftppc_step, recorded=("eta", "u"))
    assert register(mine) is mine
    assert follower_law("mine") is mine and registered() == ("ftppc", "ft", "mine")
    with pytest.raises(ValueError, match="already registered"):
        register(Law("ft", init_ft, ft_step))
    with pytest.raises(ValueError, match="unknown recorded quantities"):
        register(Law("other", init_ft, ft_step, recorded=("eta", "zeta")))
    assert registered() == ("ftppc", "ft", "mine")


def test_the_scratch_registry_is_gone_after_its_test() -> None:
    assert registered() == ("ftppc", "ft")
