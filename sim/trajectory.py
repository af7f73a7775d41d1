"""Turn a motion's sub-goal poses into a jerk-limited joint trajectory.

The planner knows nothing about the robot: it is handed an inverse-kinematics function,
a collision check and (optionally) a detour function, so it never imports a simulator.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol, TypeAlias

import numpy as np
from ruckig import InputParameter, Result, Ruckig
from ruckig import Trajectory as RuckigTrajectory
from scipy.interpolate import CubicSpline, PchipInterpolator, PPoly


class Subgoal(Protocol):
    """What the planner needs from a sub-goal; the rest is for ik/collision."""

    @property
    def name(self) -> str:
        """The sub-goal's name, for error messages."""

    @property
    def speed(self) -> float:
        """The fraction of the robot's top speed to move at."""

    @property
    def pause_s(self) -> float:
        """Seconds to hold still at the sub-goal."""


class MotionPlanningError(RuntimeError):
    """A motion could not be planned; names the motion and the sub-goal."""

    def __init__(self, motion: str, subgoal: str, reason: str) -> None:
        super().__init__(f"motion {motion!r}, sub-goal {subgoal!r}: {reason}")
        self.motion, self.subgoal, self.reason = motion, subgoal, reason


class UnreachableSubgoal(MotionPlanningError):
    """Inverse kinematics found no configuration reaching the sub-goal."""


class CollisionDetected(MotionPlanningError):
    """The trajectory towards a sub-goal collides with the robot itself or the scene."""


@dataclass(frozen=True)
class Limits:
    """Per-joint velocity, acceleration and jerk limits (all positive)."""

    velocity: np.ndarray
    acceleration: np.ndarray
    jerk: np.ndarray
    #: Joints a sub-goal's speed share leaves at their full limits (slow actuators such as
    #: a hand, whose own limit already sets its pace); None: every joint is scaled.
    unscaled: np.ndarray | None = None
    #: Per-joint position range a path between waypoints must stay inside (the soft
    #: limits); None, or infinite entries: unbounded.
    lower: np.ndarray | None = None
    upper: np.ndarray | None = None

    def scaled(self, speed: float) -> Limits:
        """Return the limits a sub-goal moving at this share of them uses."""
        share = np.full(len(self.velocity), float(speed))
        if self.unscaled is not None:
            share[self.unscaled] = 1.0
        return Limits(self.velocity * share, self.acceleration * share, self.jerk * share,
                      lower=self.lower, upper=self.upper)


@dataclass(frozen=True)
class JointTrajectory:
    """A planned motion sampled every dt seconds, plus when each sub-goal was reached."""

    motion: str
    dt: float
    times: np.ndarray
    positions: np.ndarray
    subgoal_index: np.ndarray
    reached_at: tuple[float, ...]
    duration_s: float


#: Returns the sub-goal's configuration, or waypoints (one per row) ending there, or None.
IkFunction = Callable[[Subgoal, np.ndarray], "np.ndarray | None"]
CollisionFunction = Callable[[np.ndarray, Subgoal], "str | None"]
#: Given a sub-goal and the start and goal configurations of a colliding segment, return
#: candidate via configurations to try, best first.
DetourFunction = Callable[[Subgoal, np.ndarray, np.ndarray], "Sequence[np.ndarray]"]


def _segment(start: np.ndarray, goal: np.ndarray, limits: Limits, speed: float,
             motion: str, name: str) -> RuckigTrajectory:
    """Plan one rest-to-rest jerk-limited segment with ruckig."""
    dof = len(start)
    inp = InputParameter(dof)
    inp.current_position = start.tolist()
    inp.target_position = goal.tolist()
    scaled = limits.scaled(speed)
    inp.max_velocity = scaled.velocity.tolist()
    inp.max_acceleration = scaled.acceleration.tolist()
    inp.max_jerk = scaled.jerk.tolist()
    traj = RuckigTrajectory(dof)
    result = Ruckig(dof).calculate(inp, traj)
    if result not in (Result.Working, Result.Finished):
        raise UnreachableSubgoal(motion, name, f"ruckig could not plan the segment ({result})")
    return traj


class PathSegment:
    """A jerk-limited traversal of a joint path through waypoints (a Cartesian line, say).

    A cubic spline through the waypoints, parametrised by s in [0, 1], is followed with a
    one-dimensional ruckig profile for s whose limits keep every joint inside its own.
    Where the spline would swing past a position limit (waypoints solved on a joint's
    limit), a shape-preserving cubic is used instead: between two waypoints it stays
    within their values, so waypoints inside the limits keep the whole path inside.
    """

    def __init__(self, waypoints: np.ndarray, limits: Limits, speed: float, motion: str,
                 name: str) -> None:
        steps = np.linalg.norm(np.diff(waypoints, axis=0), axis=1)
        knots = np.concatenate([[0.0], np.cumsum(steps)])
        if knots[-1] <= 1e-9:
            raise UnreachableSubgoal(motion, name, "the path has no length")
        knots /= knots[-1]
        keep = np.concatenate([[True], np.diff(knots) > 1e-9])
        s = np.linspace(0.0, 1.0, 400)
        self.spline = _path_spline(knots[keep], waypoints[keep], s, limits)
        d1 = np.abs(self.spline(s, 1)).max(axis=0) + 1e-9
        d2 = np.abs(self.spline(s, 2)).max(axis=0) + 1e-9
        scaled = limits.scaled(speed)
        vel, acc, jerk = scaled.velocity, scaled.acceleration, scaled.jerk
        # |q'| s' <= v and |q''| s'^2 + |q'| |s''| <= a, half of a for each term.
        sd = float(min((vel / d1).min(), np.sqrt(0.5 * acc / d2).min()))
        sdd = float((0.5 * acc / d1).min())
        sddd = float((0.3 * jerk / d1).min())
        one = Limits(np.array([sd]), np.array([sdd]), np.array([sddd]))
        self.profile = _segment(np.zeros(1), np.ones(1), one, 1.0, motion, name)
        self.duration = float(self.profile.duration)

    def at_time(self, t: float) -> tuple[np.ndarray]:
        """Return the joint configuration at time t (as a 1-tuple, like ruckig)."""
        s = float(np.clip(self.profile.at_time(t)[0][0], 0.0, 1.0))
        return (np.asarray(self.spline(s)),)


#: A spline this far (rad, m) past a position limit overshoots it (not rounding).
LIMIT_MARGIN = 1e-6


def _path_spline(knots: np.ndarray, waypoints: np.ndarray, s: np.ndarray,
                 limits: Limits) -> PPoly:
    """Return a cubic through the waypoints, shape-preserving for joints it would push out.

    Joints the natural spline keeps inside their position limits keep it (smoothest); the
    others take the shape-preserving cubic, which cannot pass a limit the waypoints respect.
    """
    spline = CubicSpline(knots, waypoints, bc_type="natural")
    if limits.lower is None or limits.upper is None:
        return spline
    points = spline(s)
    out = np.any((points < limits.lower - LIMIT_MARGIN)
                 | (points > limits.upper + LIMIT_MARGIN), axis=0)
    if not out.any():
        return spline
    coeffs = spline.c.copy()
    coeffs[:, :, out] = PchipInterpolator(knots, waypoints).c[:, :, out]
    return PPoly(coeffs, spline.x)


Segment: TypeAlias = "RuckigTrajectory | PathSegment"
#: A stretch of a trajectory: duration, segment (None: a pause), held configuration, sub-goal.
Piece: TypeAlias = "tuple[float, Segment | None, np.ndarray, int]"


def _first_hit(seg: Segment, sg: Subgoal, collision: CollisionFunction,
               step: float) -> tuple[float, str] | None:
    """Return the time and description of the first collision sampled along a segment."""
    n = max(1, int(np.ceil(seg.duration / step)))
    for ti in np.linspace(0.0, seg.duration, n + 1):
        hit = collision(np.asarray(seg.at_time(float(ti))[0]), sg)
        if hit:
            return float(ti), hit
    return None


def _free_segments(q: np.ndarray, goal: np.ndarray, sg: Subgoal, limits: Limits,
                   collision: CollisionFunction, detour: DetourFunction | None,
                   step: float, motion: str) -> list[Segment]:
    """Return collision-free segments q → goal, through one detour via if the direct one hits.

    A goal with one row per waypoint is a path to follow through them; if that path
    collides, the direct joint-space segment and the detours are tried instead.
    """
    seg: Segment
    if goal.ndim == 2:
        seg = PathSegment(np.vstack([q, goal]), limits, sg.speed, motion, sg.name)
    else:
        seg = _segment(q, goal, limits, sg.speed, motion, sg.name)
    hit = _first_hit(seg, sg, collision, step)
    if hit is None:
        return [seg]
    if goal.ndim == 2:
        # The straight path hits something: fall back to joint space and its detours.
        goal = goal[-1]
        direct = _segment(q, goal, limits, sg.speed, motion, sg.name)
        if _first_hit(direct, sg, collision, step) is None:
            return [direct]
    for via in (detour(sg, q, goal) if detour else []):
        via = np.asarray(via, dtype=float)
        first = _segment(q, via, limits, sg.speed, motion, sg.name)
        second = _segment(via, goal, limits, sg.speed, motion, sg.name)
        if _first_hit(first, sg, collision, step) is None and _first_hit(
                second, sg, collision, step) is None:
            return [first, second]
    share = hit[0] / max(seg.duration, 1e-9)
    raise CollisionDetected(motion, sg.name, f"{hit[1]} ({share:.0%} of the way)")


def plan_motion(
    motion: str,
    subgoals: Sequence[Subgoal],
    start: np.ndarray,
    ik: IkFunction,
    collision: CollisionFunction,
    limits: Limits,
    dt: float,
    check_every: int = 3,
    detour: DetourFunction | None = None,
) -> JointTrajectory:
    """Plan start → each sub-goal in turn, stopping at each; raise naming a failing sub-goal.

    Each segment is checked for collisions every check_every samples as soon as it is
    planned; a colliding one is retried through the detour function's via configurations.
    """
    if not subgoals:
        raise ValueError(f"motion {motion!r} has no sub-goals")
    q = np.asarray(start, dtype=float)
    # (duration, segment or None for a pause, held configuration, sub-goal index)
    pieces: list[Piece] = []
    reached: list[float] = []
    t = 0.0
    for k, sg in enumerate(subgoals):
        goal = ik(sg, q)
        if goal is None:
            raise UnreachableSubgoal(motion, sg.name, "no inverse-kinematics solution")
        path = np.asarray(goal, dtype=float)
        # The sub-goal may come as waypoints (one row each) ending at its configuration.
        goal = path[-1] if path.ndim == 2 else path
        if not 0 < sg.speed <= 1:
            raise ValueError(f"motion {motion!r}, sub-goal {sg.name!r}: speed must be in (0, 1]")
        for seg in _free_segments(q, path, sg, limits, collision, detour,
                                  dt * max(1, check_every), motion):
            pieces.append((seg.duration, seg, goal, k))
            t += seg.duration
        if sg.pause_s > 0:
            pieces.append((sg.pause_s, None, goal, k))
            t += sg.pause_s
        reached.append(t)
        q = goal
    positions, index, times = _sample(pieces, t, dt, len(start))
    positions[-1] = q
    return JointTrajectory(motion, dt, times, positions, index, tuple(reached), t)


def _sample(pieces: list[Piece], duration: float, dt: float,
            dof: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return positions, owning sub-goal indices and times every dt over the pieces."""
    # The last sample sits exactly at the end, so segments join at their canonical states.
    n = int(np.ceil(duration / dt - 1e-9)) + 1
    times = np.minimum(np.arange(n) * dt, duration)
    positions = np.empty((n, dof))
    index = np.empty(n, dtype=int)
    starts = np.cumsum([0.0] + [p[0] for p in pieces[:-1]])
    piece = 0
    for i, ti in enumerate(times):
        while piece < len(pieces) - 1 and ti >= starts[piece] + pieces[piece][0]:
            piece += 1
        dur, seg, goal, owner = pieces[piece]
        if seg is None:
            positions[i] = goal
        else:
            local = min(max(ti - starts[piece], 0.0), dur)
            positions[i] = seg.at_time(local)[0]
        index[i] = owner
    return positions, index, times
