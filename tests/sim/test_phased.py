"""Phase-locked variants: the default motion's time and path, with the gesture on top."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from planner.catalogue import load_catalogue
from sim.execute import Executor
from sim.execution import Execution
from sim.kinematics import INDEX, arm_slice
from sim.motions import MotionData, MotionDataError, load_motion_data
from sim.trajectory import MotionPlanningError

CATALOGUE = load_catalogue()
DATA = load_motion_data()
#: Turning the box over needs regrasps on the way, so it stays a longer motion of its own.
OWN_TIME = {"turn_over_while_move"}
WHILE_MOVE = [pytest.param(m.id, h, id=f"{m.id}-{h}") for m in CATALOGUE.motions
              if m.stage == "transport" and m.id != "move" and m.id not in OWN_TIME
              for h in m.hold_in]
GRASPS = [m.id for m in CATALOGUE.motions if m.stage == "grasp" and not m.default]
PHASED = [pytest.param(m.id, h, id=f"{m.id}-{h}") for m in CATALOGUE.motions
          if DATA.phased(m.id) is not None for h in m.hold_in]

pytestmark = [pytest.mark.slow]


def _hand(ex: Executor, run: Execution, i: int, side: str) -> np.ndarray:
    """Return a hand's world pose at sample i."""
    ex.kin.set_state(run.sample(i)[0])
    return ex.kin.hand_pose(side)


def _at_face(ex: Executor, run: Execution, i: int, side: str) -> bool:
    """Return whether a hand is in front of the face at sample i."""
    rel = _hand(ex, run, i, side)[:3, 3] - ex.kin.link_pose("head_2_link")[:3, 3]
    return bool(0.15 < rel[0] < 0.35 and abs(rel[1]) < 0.15 and -0.05 < rel[2] < 0.1)


def _reversals(values: np.ndarray, step: float) -> int:
    """Return how often a signal turns back after moving at least `step` one way."""
    turns, anchor, direction = 0, values[0], 0
    for v in values[1:]:
        if direction >= 0 and v < anchor - step:
            turns, direction, anchor = turns + (direction > 0), -1, v
        elif direction <= 0 and v > anchor + step:
            turns, direction, anchor = turns + (direction < 0), 1, v
        elif (direction > 0 and v > anchor) or (direction < 0 and v < anchor):
            anchor = v
    return turns


@pytest.mark.parametrize(("motion", "hold"), WHILE_MOVE)
def test_while_move_runs_in_moves_time_along_moves_path(executor: Executor, motion: str,
                                                        hold: str) -> None:
    """A '... while move' variant lasts as long as move from its hold and ends where it does."""
    run = executor.run_motion(motion, 1, hold_in=hold)
    move = executor.run_motion("move", 1, hold_in=hold)
    assert abs(run.duration_s - move.duration_s) <= run.trajectory.dt
    np.testing.assert_allclose(run.object_poses[-1][:3, 3], move.object_poses[-1][:3, 3],
                               atol=1e-3)
    # Gestures may lift the box or shake it vertically, never take it elsewhere.
    horizontal = np.abs(run.object_poses[:, :2, 3] - move.object_poses[:, :2, 3]).max()
    assert horizontal < 1e-3, f"{motion} leaves move's path by {horizontal:.3f} m"


@pytest.mark.parametrize("hold", CATALOGUE.motion("move").hold_in)
def test_move_takes_the_same_time_from_every_hold(executor: Executor, hold: str) -> None:
    """Move is timed once: from every hold it runs on the same clock."""
    assert executor.run_motion("move", 1, hold_in=hold).duration_s == pytest.approx(
        executor.run_motion("move", 1, hold_in="both_middle").duration_s, abs=1e-9)


@pytest.mark.parametrize("motion", GRASPS)
def test_grasp_elements_are_no_slower_than_grasp_from_middle(executor: Executor,
                                                             motion: str) -> None:
    """Every grasp-stage element grasps at least as quickly as the default grasp."""
    assert (executor.run_motion(motion).duration_s
            <= executor.run_motion("grasp from middle").duration_s + 1e-9)


def test_move_carries_with_one_hand_from_left(executor: Executor) -> None:
    """From the one-hand hold, move carries with the left hand while the right stays put."""
    run = executor.run_motion("move", 1, hold_in="left")
    start = executor.canonical("left")
    right = arm_slice("right")
    assert all(run.gripping_at(i) == {"left"} for i in range(len(run.trajectory.times)))
    np.testing.assert_allclose(run.trajectory.positions[:, right],
                               np.repeat(start.q[None, right], len(run.trajectory.times), 0))
    grip = np.linalg.inv(start.grips["left"])
    for i in range(len(run.trajectory.times)):
        target = run.object_poses[i] @ grip
        assert np.linalg.norm(_hand(executor, run, i, "left")[:3, 3] - target[:3, 3]) < 0.015


@pytest.mark.parametrize(("motion", "hold"), PHASED)
def test_phased_motion_keeps_the_limits(executor: Executor, motion: str, hold: str) -> None:
    """Velocities stay within the robot model's limits, accelerations and jerks the scene's."""
    run = executor.run_motion(motion, 1, hold_in=hold)
    traj = run.trajectory
    pos = traj.positions[: len(traj.times) - 1]
    vel = np.diff(pos, axis=0) / traj.dt
    acc = np.diff(vel, axis=0) / traj.dt
    jerk = np.diff(acc, axis=0) / traj.dt
    assert np.all(np.abs(vel) <= executor.limits.velocity + 1e-6)
    assert np.all(np.abs(acc) <= executor.limits.acceleration + 1e-6)
    assert np.all(np.abs(jerk) <= executor.limits.jerk + 1e-6)
    velocity = executor.kin.robot.velocity
    arm = arm_slice("left")
    names = [n for n in velocity if n.startswith("arm_left_")]
    assert np.all(np.abs(vel[:, arm]) <= np.array([velocity[n] for n in sorted(names)]) + 1e-6)


@pytest.mark.parametrize("hold", CATALOGUE.motion("cover_while_move").hold_in)
def test_cover_while_move_covers_the_nose_during_the_carry(executor: Executor,
                                                           hold: str) -> None:
    """The free hand is in front of the face for at least a second while the left carries."""
    run = executor.run_motion("cover while move", 1, hold_in=hold)
    covering = [i for i in range(len(run.trajectory.times)) if _at_face(executor, run, i, "right")]
    assert len(covering) * run.trajectory.dt >= 1.0
    assert all("left" in run.gripping_at(i) for i in range(len(run.trajectory.times)))


def test_cover_while_grasp_covers_the_nose_while_grasping(executor: Executor) -> None:
    """The right hand reaches the face while the left hand goes for the box."""
    run = executor.run_motion("cover while grasp")
    close = run.subgoals.index("left_close")
    samples = [i for i, k in enumerate(run.trajectory.subgoal_index) if k <= close]
    assert any(_at_face(executor, run, i, "right") for i in samples)


@pytest.mark.parametrize("hold", CATALOGUE.motion("jitter_while_move").hold_in)
def test_jitter_shakes_the_box_vertically(executor: Executor, hold: str) -> None:
    """Against move's path the box bobs up and down several times, by at least 5 mm."""
    run = executor.run_motion("jitter while move", 1, hold_in=hold)
    move = executor.run_motion("move", 1, hold_in=hold)
    dz = run.object_poses[:, 2, 3] - move.object_poses[:, 2, 3]
    assert np.abs(dz).max() >= 0.005
    assert _reversals(dz, 0.004) >= 6


@pytest.mark.parametrize("hold", CATALOGUE.motion("lift_and_lower_while_move").hold_in)
def test_lift_and_lower_raises_then_lowers_the_box(executor: Executor, hold: str) -> None:
    """The box rises at least 10 cm above move's path, then dips at least 4 cm below it."""
    run = executor.run_motion("lift and lower while move", 1, hold_in=hold)
    move = executor.run_motion("move", 1, hold_in=hold)
    dz = run.object_poses[:, 2, 3] - move.object_poses[:, 2, 3]
    top, bottom = int(np.argmax(dz)), int(np.argmin(dz))
    assert dz[top] >= 0.1 and dz[bottom] <= -0.04 and top < bottom


@pytest.mark.parametrize("hold", CATALOGUE.motion("slip_while_move").hold_in)
def test_slip_while_move_slides_the_free_hand_along_the_side(executor: Executor,
                                                             hold: str) -> None:
    """During the carry the right hand slides up and down the box's side, not gripping it."""
    run = executor.run_motion("slip while move", 1, hold_in=hold)
    k = run.subgoals.index("carry_slipping")
    samples = [i for i, s in enumerate(run.trajectory.subgoal_index) if s == k]
    local = np.array([(np.linalg.inv(run.object_poses[i]) @ _hand(executor, run, i, "right"))
                      [:3, 3] for i in samples])
    half = executor.kin.scene.object_size / 2
    assert np.all(np.abs(local[:, 1]) > half[1]) and np.all(np.abs(local[:, 1]) < half[1] + 0.06)
    assert np.ptp(local[:, 2]) >= 0.06 and _reversals(local[:, 2], 0.03) >= 1
    assert all("right" not in run.gripping_at(i) for i in samples)


@pytest.mark.parametrize(("motion", "hold"), [("fan while move", h) for h in
                                              CATALOGUE.motion("fan_while_move").hold_in]
                         + [("fan while grasp", "none")])
def test_fan_waves_the_free_hand_out_and_in(executor: Executor, motion: str, hold: str) -> None:
    """The right hand swings sideways out and back at least twice, by at least 5 cm."""
    run = executor.run_motion(motion, 1, hold_in=hold)
    y = np.array([_hand(executor, run, i, "right")[1, 3] for i in range(len(run.trajectory.times))])
    assert _reversals(y, 0.05) >= 2


@pytest.mark.parametrize("hold", CATALOGUE.motion("switch_while_move").hold_in)
def test_switch_passes_the_box_between_the_hands(executor: Executor, hold: str) -> None:
    """At some moment only the right hand holds the box, at another only the left."""
    run = executor.run_motion("switch while move", 1, hold_in=hold)
    holds = {run.gripping_at(i) for i in range(len(run.trajectory.times))}
    assert frozenset({"right"}) in holds and frozenset({"left"}) in holds


@pytest.mark.parametrize("hold", CATALOGUE.motion("open_and_close_while_move").hold_in)
def test_open_and_close_opens_then_closes_more_slowly(executor: Executor, hold: str) -> None:
    """The free palm opens, then closes further than it opened, and closing takes longer."""
    # A smooth full open and close takes a Hey5 hand over 5 s, longer than move: the palm
    # opens by part of its range only.
    run = executor.run_motion("open and close while move", 1, hold_in=hold)
    closure = run.trajectory.positions[:, INDEX["hand_right"]]
    opened = int(np.argmin(closure))
    assert closure[:opened + 1].max() - closure[opened] >= 0.15
    assert closure[opened:].max() - closure[opened] >= 0.35
    step = np.diff(closure)
    opening, closing = int(np.sum(step[:opened] < -1e-4)), int(np.sum(step[opened:] > 1e-4))
    assert closing > opening


def _with_phased(executor: Executor, motion: str, **changes: object) -> Executor:
    """Return an Executor whose motion data changes one phase-locked motion's spec."""
    raw = copy.deepcopy(executor.data.data)
    raw["phased"]["motions"][motion].update(changes)
    return Executor(executor.kin, MotionData(raw, executor.data.path), CATALOGUE)


def test_unknown_phased_field_is_named(executor: Executor) -> None:
    """A misspelt field of a phase-locked spec fails naming the field and the valid ones."""
    bad = _with_phased(executor, "cover_while_move", rigth=[])
    with pytest.raises(MotionDataError, match="rigth"):
        bad.run_motion("cover while move", 1)


def test_phases_must_be_the_catalogue_subgoals(executor: Executor) -> None:
    """Phase names that differ from the catalogue's sub-goals are refused, naming both."""
    bad = _with_phased(executor, "jitter_while_move",
                       phases=[["shake", 0.5], ["at_goal", 1.0]])
    with pytest.raises(MotionDataError, match="carry_jitter"):
        bad.run_motion("jitter while move", 1)


def test_a_gesture_longer_than_the_default_fails(executor: Executor) -> None:
    """Keys that need more time than the default motion fail naming the key."""
    keys = executor.data.data["phased"]["motions"]["fan_while_move"]["right"]
    many = keys + [dict(k, name=f"again_{i}") for i, k in enumerate(keys[1:] * 3)]
    bad = _with_phased(executor, "fan_while_move", right=many)
    with pytest.raises(MotionPlanningError, match="default's duration"):
        bad.run_motion("fan while move", 1)


def test_box_offset_must_return_to_the_goal(executor: Executor) -> None:
    """An offset that does not end at zero would leave the box off the goal: refused."""
    bad = _with_phased(executor, "lift_and_lower_while_move",
                       object={"keys": [[0.5, [0, 0, 0.1]], [1.0, [0, 0, 0.05]]]})
    with pytest.raises(MotionDataError, match="return to zero"):
        bad.run_motion("lift and lower while move", 1)
