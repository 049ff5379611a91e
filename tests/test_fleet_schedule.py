from hil_mock.fleet.options import ROUTER, FleetOptions
from hil_mock.fleet.schedule import Action, actions, due


def test_every_flag_becomes_one_action_in_time_order_with_a_thaw_after_each_freeze() -> None:
    opts = FleetOptions(
        kill=((1, 9.0),),
        freeze=((2, 5.0, 3.0),),
        faults=((3, 5.0, {"unplug": 1}),),
        router_restart=(12.0,),
        start_again=(8.0,),
        clock_step=((2, 9.0, -5.0),),
    )
    got = [(a.at_s, a.kind, a.robot) for a in actions(opts)]
    assert got == [
        (5.0, "freeze", 2),
        (5.0, "fault", 3),
        (8.0, "thaw", 2),
        (8.0, "start", None),  # the operator's start comes after whatever else falls on that instant
        (9.0, "kill", 1),
        (9.0, "clock_step", 2),
        (12.0, "router_restart", ROUTER),
    ]
    assert actions(opts)[1].command == {"unplug": 1} and actions(opts)[5].command == {"step_s": -5.0}


def test_due_pops_what_is_due_and_leaves_the_rest() -> None:
    pending = [Action(1.0, "kill", 1), Action(2.0, "start"), Action(3.0, "kill", 2)]
    assert due(pending, 0.5) == []
    assert [a.at_s for a in due(pending, 2.0)] == [1.0, 2.0]
    assert [a.at_s for a in pending] == [3.0]
