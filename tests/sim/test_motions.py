"""Every catalogue motion and transition executes, reaches its sub-goals and stays clear."""

from __future__ import annotations

import copy
import subprocess
import sys

import numpy as np
import pytest

from planner.catalogue import load_catalogue
from sim.execute import Executor
from sim.execution import Execution
from sim.motions import MotionData
from sim.trajectory import UnreachableSubgoal

CATALOGUE = load_catalogue()
RUNS = [pytest.param(m.id, r, id=f"{m.id}-r{r}") for m in CATALOGUE.motions
        for r in range(1, m.max_repetitions + 1)]
TRANSITIONS = [pytest.param(t.from_hold, t.to_hold, id=t.id) for t in CATALOGUE.transitions]

pytestmark = [pytest.mark.slow]


def _check_subgoals(ex: Executor, run: Execution) -> None:
    """Assert the hand is on every sub-goal target at the moment it is reported reached."""
    traj = run.trajectory
    for k, targets in enumerate(run.targets):
        i = int(np.argmin(np.abs(traj.times - traj.reached_at[k])))
        ex.kin.set_state(traj.positions[i])
        for side, (target, tolerance) in targets.items():
            miss = np.linalg.norm(ex.kin.hand_pose(side)[:3, 3] - target[:3, 3])
            assert miss <= tolerance + 1e-6, f"{run.motion}: {run.subgoals[k]} {side} {miss}"


def _check_clear(ex: Executor, run: Execution) -> None:
    """Assert no sample collides (the planner samples sparsely; this checks every other one)."""
    for i in range(0, len(run.trajectory.times), 2):
        q, obj = run.sample(i)
        ex.kin.set_object(obj)
        hit = ex.kin.collision(q, set(run.holding_at(i)), run.contacts_at(i))
        assert hit is None, f"{run.motion} at t={run.trajectory.times[i]:.2f}: {hit}"


def _check_limits(ex: Executor, run: Execution) -> None:
    """Assert finite-difference velocities and accelerations stay within the limits."""
    pos, dt = run.trajectory.positions, run.trajectory.dt
    vel = np.diff(pos, axis=0) / dt
    acc = np.diff(vel, axis=0) / dt
    assert np.all(np.abs(vel) <= ex.limits.velocity * 1.02 + 1e-6)
    assert np.all(np.abs(acc) <= ex.limits.acceleration * 1.05 + 1e-6)


@pytest.mark.parametrize(("motion", "repetitions"), RUNS)
def test_motion_executes(executor: Executor, motion: str, repetitions: int) -> None:
    """The motion runs from its hold-in state to its hold-out state, on target, collision-free."""
    m = CATALOGUE.motion(motion)
    for hold in m.hold_in:
        run = executor.run_motion(m, repetitions, hold_in=hold)
        start = executor.canonical(hold)
        q0, obj0 = run.sample(0)
        np.testing.assert_allclose(q0, start.q, atol=1e-9)
        np.testing.assert_allclose(obj0, start.obj, atol=1e-6)
        q1, obj1 = run.sample(-1)
        if m.stage == "transport":
            # The box ends at the goal; a held box may tilt up to HELD_ROT_TOLERANCE about
            # the hand, which moves its centre a few cm.
            goal = executor.kin.scene.object_xyz("goal")
            assert np.linalg.norm(obj1[:3, 3] - goal) < 0.07
        else:
            end = executor.canonical(m.leaves(hold))
            np.testing.assert_allclose(q1, end.q, atol=1e-9)
            np.testing.assert_allclose(obj1, end.obj, atol=1e-6)
        assert run.duration_s > 0
        _check_subgoals(executor, run)
        _check_clear(executor, run)
        _check_limits(executor, run)


@pytest.mark.parametrize(("from_hold", "to_hold"), TRANSITIONS)
def test_transition_executes(executor: Executor, from_hold: str, to_hold: str) -> None:
    """A regrasp starts and ends exactly at the canonical states of its two holds."""
    run = executor.run_transition(from_hold, to_hold)
    for i, hold in ((0, from_hold), (-1, to_hold)):
        q, obj = run.sample(i)
        canon = executor.canonical(hold)
        np.testing.assert_allclose(q, canon.q, atol=1e-9)
        np.testing.assert_allclose(obj, canon.obj, atol=1e-6)
    _check_subgoals(executor, run)
    _check_clear(executor, run)


def test_unreachable_subgoal_names_motion_and_subgoal(executor: Executor) -> None:
    """A sub-goal out of reach fails with the motion's name and the sub-goal's."""
    raw = copy.deepcopy(executor.data.data)
    raw.setdefault("overrides", {})["fan"] = {"hands_beside_box": {
        "both": {"frame": "torso", "xyz": [2.5, 0.3, 0.0], "fingers": [1, 0, 0],
                 "palm": [0, -1, 0]}}}
    far = Executor(executor.kin, MotionData(raw, executor.data.path), CATALOGUE)
    with pytest.raises(UnreachableSubgoal) as info:
        far.run_motion("fan", 1)
    assert info.value.motion == "fan"
    assert info.value.subgoal == "hands_beside_box"
    assert "'fan'" in str(info.value) and "hands_beside_box" in str(info.value)


def test_bad_repetitions_and_hold_are_refused(executor: Executor) -> None:
    """Repetitions outside 1..4 and a hold the motion cannot start from are named."""
    with pytest.raises(ValueError, match="1..4"):
        executor.run_motion("fan", 5)
    with pytest.raises(ValueError, match="1..1"):
        executor.run_motion("move", 2)
    with pytest.raises(ValueError, match="cannot start from hold 'none'"):
        executor.run_motion("move", 1, hold_in="none")


def test_motion_planner_does_not_import_pybullet() -> None:
    """sim.trajectory takes IK and collision as functions and never loads a simulator."""
    code = "import sys, sim.trajectory; print('pybullet' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "False"


# -- looks: the geometry that makes a motion read as its description ----------------------
TRANSPORT = [pytest.param(m.id, h, id=f"{m.id}-{h}") for m in CATALOGUE.motions
             if m.stage == "transport" for h in m.hold_in]


def _hand_in_box(ex: Executor, run: Execution, i: int, side: str) -> np.ndarray:
    """Return a hand's position in the box frame at sample i."""
    q, obj = run.sample(i)
    ex.kin.set_state(q)
    return (np.linalg.inv(obj) @ ex.kin.hand_pose(side))[:3, 3]


def _at_face(ex: Executor, run: Execution, i: int, side: str, low: float = -0.05) -> bool:
    """Return whether a hand is in front of the face at sample i (at most `low` m below it)."""
    ex.kin.set_state(run.sample(i)[0])
    rel = ex.kin.hand_pose(side)[:3, 3] - ex.kin.link_pose("head_2_link")[:3, 3]
    return bool(0.15 < rel[0] < 0.35 and abs(rel[1]) < 0.15 and low < rel[2] < 0.1)


def _samples_in(run: Execution, name: str) -> list[int]:
    """Return the sample indices that belong to the sub-goals of a name."""
    steps = {k for k, n in enumerate(run.subgoals) if n == name}
    return [i for i, k in enumerate(run.trajectory.subgoal_index) if int(k) in steps]


@pytest.mark.parametrize(("motion", "hold"), TRANSPORT)
def test_transport_carries_the_box_a_visible_way(executor: Executor, motion: str,
                                                 hold: str) -> None:
    """Every transport element moves the box at least 30 cm on its way to the goal."""
    run = executor.run_motion(motion, 1, hold_in=hold)
    path = np.linalg.norm(np.diff(run.object_poses[:, :3, 3], axis=0), axis=1).sum()
    assert path >= 0.3, f"{motion} from {hold}: the box travels only {path:.2f} m"


@pytest.mark.parametrize("hold", CATALOGUE.motion("turn_over_while_move").hold_in)
def test_turn_over_ends_upside_down_in_both_hands(executor: Executor, hold: str) -> None:
    """Turn over while move never drops the box and ends with it upside down in both hands."""
    run = executor.run_motion("turn over while move", 1, hold_in=hold)
    assert all(run.holding_at(i) for i in range(len(run.trajectory.times)))
    assert run.holding_at(len(run.trajectory.times) - 1) == {"left", "right"}
    up = run.object_poses[-1][:3, 2]
    # Within about 30 degrees of upside down: from the bottom grip the wrists, kept inside
    # their soft limits, end with the box 27 degrees short of it.
    assert up[2] < -0.85, f"the box's top points {np.round(up, 2).tolist()} at the goal"


def test_touch_and_sniff_brings_both_hands_to_the_face(executor: Executor) -> None:
    """After touching the box, both hands are in front of the face together."""
    run = executor.run_motion("touch and sniff", 1)
    assert any(all(_at_face(executor, run, i, s, low=-0.08) for s in ("left", "right"))
               for i in _samples_in(run, "hands_to_nose")), "the hands never meet at the face"


def test_breathe_while_hold_brings_the_free_hand_to_the_face(executor: Executor) -> None:
    """The free hand comes up in front of the face while the other holds the box."""
    run = executor.run_motion("breathe while hold", 1)
    samples = _samples_in(run, "breathe_close")
    assert any(_at_face(executor, run, i, "right") for i in samples)
    assert all(run.holding_at(i) == {"left"} for i in samples)


def test_rub_while_hold_rubs_the_top_of_the_box(executor: Executor) -> None:
    """The free hand stays on the box's top face and strokes across it at least 6 cm."""
    run = executor.run_motion("rub while hold", 2)
    top = executor.kin.scene.object_size[2] / 2
    samples = _samples_in(run, "rub_forward") + _samples_in(run, "rub_back")
    local = np.array([_hand_in_box(executor, run, i, "right") for i in samples])
    half = executor.kin.scene.object_size[:2] / 2
    assert np.all(np.abs(local[:, :2]) <= half), "the hand leaves the top face"
    assert np.all((local[:, 2] > top) & (local[:, 2] < top + 0.06)), "the hand is off the top"
    assert np.ptp(local[:, 1]) >= 0.06


@pytest.mark.parametrize("hold", CATALOGUE.motion("support_while_move").hold_in)
def test_support_while_move_has_one_hand_under_the_box(executor: Executor, hold: str) -> None:
    """During the carry one hand is under the box's bottom face, within its outline."""
    run = executor.run_motion("support while move", 1, hold_in=hold)
    bottom = -executor.kin.scene.object_size[2] / 2
    half = executor.kin.scene.object_size[:2] / 2
    for i in _samples_in(run, "carry_supported"):
        local = _hand_in_box(executor, run, i, "right")
        assert local[2] < bottom and np.all(np.abs(local[:2]) < half), local
