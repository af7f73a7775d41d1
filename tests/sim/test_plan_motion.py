"""sim.trajectory on a toy world: a point robot in the plane, a wall, and a way around it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from sim.trajectory import (
    CollisionDetected,
    Limits,
    UnreachableSubgoal,
    plan_motion,
)

LIMITS = Limits(np.array([1.0, 1.0]), np.array([2.0, 2.0]), np.array([10.0, 10.0]))
DT = 0.02
#: A wall across the straight way from the origin to (1, 0), open above y = 0.6.
WALL = ((0.45, 0.55), (-1.0, 0.6))


@dataclass(frozen=True)
class Goal:
    """A sub-goal of the point robot: a point to reach, or None for one out of reach."""

    name: str
    point: tuple[float, float] | None
    speed: float = 1.0
    pause_s: float = 0.0


def ik(sg: Goal, q: np.ndarray) -> np.ndarray | None:
    """Return the point itself: the robot is its own configuration."""
    return None if sg.point is None else np.array(sg.point, float)


def hits_wall(q: np.ndarray, sg: Goal) -> str | None:
    """Return a description when the point is inside the wall."""
    (x0, x1), (y0, y1) = WALL
    return "inside the wall" if x0 <= q[0] <= x1 and y0 <= q[1] <= y1 else None


def over_the_wall(sg: Goal, q0: np.ndarray, q1: np.ndarray) -> list[np.ndarray]:
    """Offer a via point through a blocked gap first, then one above the wall."""
    return [np.array([0.5, 0.0]), np.array([0.5, 0.9])]


def test_free_motion_reaches_each_subgoal_in_turn() -> None:
    """Without obstacles in the way the trajectory stops at every sub-goal and ends at the last."""
    goals = [Goal("up", (0.0, 0.3)), Goal("left", (-0.4, 0.3), pause_s=0.5)]
    traj = plan_motion("toy", goals, np.zeros(2), ik, hits_wall, LIMITS, DT)
    np.testing.assert_allclose(traj.positions[-1], [-0.4, 0.3])
    for k, sg in enumerate(goals):
        i = int(np.argmin(np.abs(traj.times - traj.reached_at[k])))
        np.testing.assert_allclose(traj.positions[i], sg.point, atol=1e-6)
    # The pause holds the last point for its whole length.
    held = traj.times >= traj.reached_at[1] - 0.5 + 1e-9
    assert np.allclose(traj.positions[held], [-0.4, 0.3])
    vel = np.diff(traj.positions, axis=0) / DT
    assert np.all(np.abs(vel) <= LIMITS.velocity + 1e-6)


def test_a_wall_in_the_way_is_named_without_a_detour() -> None:
    """The straight segment through the wall fails naming the motion, sub-goal and obstacle."""
    with pytest.raises(CollisionDetected) as info:
        plan_motion("toy", [Goal("across", (1.0, 0.0))], np.zeros(2), ik, hits_wall,
                    LIMITS, DT, check_every=1)
    assert info.value.subgoal == "across" and "inside the wall" in str(info.value)


def test_the_detour_goes_around_the_wall() -> None:
    """With detours offered, the first collision-free via is taken and no sample hits."""
    traj = plan_motion("toy", [Goal("across", (1.0, 0.0))], np.zeros(2), ik, hits_wall,
                       LIMITS, DT, check_every=1, detour=over_the_wall)
    assert all(hits_wall(q, Goal("x", None)) is None for q in traj.positions)
    assert traj.positions[:, 1].max() == pytest.approx(0.9, abs=1e-6)
    np.testing.assert_allclose(traj.positions[-1], [1.0, 0.0])


def test_waypoints_are_followed_in_order() -> None:
    """An IK answer with one row per waypoint is a path through them, not a straight jump."""
    corner = np.array([[0.0, 0.9], [1.0, 0.9], [1.0, 0.0]])

    def path_ik(sg: Goal, q: np.ndarray) -> np.ndarray:
        return corner

    traj = plan_motion("toy", [Goal("around", (1.0, 0.0))], np.zeros(2), path_ik, hits_wall,
                       LIMITS, DT, check_every=1)
    assert all(hits_wall(q, Goal("x", None)) is None for q in traj.positions)
    np.testing.assert_allclose(traj.positions[-1], [1.0, 0.0])


def test_out_of_reach_and_bad_speed_are_refused() -> None:
    """No IK answer names the sub-goal; a speed outside (0, 1] is a ValueError."""
    with pytest.raises(UnreachableSubgoal, match="'nowhere'"):
        plan_motion("toy", [Goal("nowhere", None)], np.zeros(2), ik, hits_wall, LIMITS, DT)
    with pytest.raises(ValueError, match="speed"):
        plan_motion("toy", [Goal("fast", (0.1, 0.0), speed=1.5)], np.zeros(2), ik, hits_wall,
                    LIMITS, DT)
