"""Every catalogue motion and transition executes, reaches its sub-goals and stays clear."""

from __future__ import annotations

import copy
import subprocess
import sys

import numpy as np
import pytest

from planner.catalogue import load_catalogue
from planner.motion import UnreachableSubgoal
from sim.execute import Execution, Executor
from sim.motions import MotionData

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
            # The box ends at its final sub-goal target; a held box may tilt up to
            # HELD_ROT_TOLERANCE about the hand, which moves its centre a few cm.
            last = executor.data.subgoal(m.id, m.subgoals.expand(1)[-1][0])[-1]["object"]
            goal = executor._object_target(last, obj1, q1)[:3, 3]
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
    """planner.motion takes IK and collision as functions and never loads a simulator."""
    code = "import sys, planner.motion; print('pybullet' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "False"
