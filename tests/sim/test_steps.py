"""Typed sub-goal steps: parsed once from motions.json, defaults applied, data left alone."""

from __future__ import annotations

import copy

import pytest

from sim.execute import Executor
from sim.motions import HandTarget, ObjectTarget, StepSpec, load_motion_data


def test_both_hands_are_mirrored_into_typed_targets() -> None:
    """A 'both' sub-goal becomes a left and a mirrored right hand target."""
    (step,) = load_motion_data().steps("touch_and_withdraw", "touch_top")
    left, right = step.hands["left"], step.hands["right"]
    assert left.frame == right.frame == "object"
    assert left.xyz[1] == -right.xyz[1] != 0 and left.xyz[0] == right.xyz[0]
    assert step.speed == 0.5 and step.pause_s == 0.0 and step.returns_to is None


def test_defaults_fill_what_a_sub_goal_leaves_out() -> None:
    """Missing fields get their defaults: no grip, no release, the scene's speed (0)."""
    (step,) = load_motion_data().steps("grasp_from_middle", "lift")
    assert step == StepSpec("lift", object=ObjectTarget("lifted"), speed=0.5)
    assert step.hands == {} and step.grip == {} and step.release == frozenset()


def test_home_is_a_set_of_sides_not_a_target() -> None:
    """Hands going home are listed apart, so every hand target is a real pose."""
    (step,) = load_motion_data().steps("fan", "hands_home")
    assert step.home == {"left", "right"} and step.hands == {}
    assert step.closure == {"left": 0.2, "right": 0.2}


def test_regrasp_steps_let_go_and_grip_again(executor: Executor) -> None:
    """Both hands to one: the right hand lets go and goes home; one to both: it re-grips."""
    *moves, back = executor.transition_steps("both_middle", "left")
    assert back.returns_to == "left"
    assert [s.name for s in moves] == ["right_release"]
    assert moves[0].release == {"right"} and moves[0].home == {"right"}
    approach, grip, back = executor.transition_steps("left", "both_middle")
    assert approach.hands["right"].site == "middle" and approach.release == frozenset()
    assert isinstance(approach.hands["right"], HandTarget) and approach.touch == {"right"}
    assert grip.grip == {"right": "middle"} and back.returns_to == "both_middle"


@pytest.mark.slow
def test_running_motions_does_not_change_the_motion_data(executor: Executor) -> None:
    """Executing plain and phase-locked motions leaves the loaded motion data as it was."""
    before = copy.deepcopy(executor.data.data)
    executor.run_motion("fan", 2)
    executor.run_motion("cover while move", 1, hold_in="both_middle")
    executor.run_transition("left", "both_middle")
    assert executor.data.data == before
