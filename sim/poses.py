"""Hand and box targets, arm inverse kinematics and canonical hold states on one robot."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from sim.kinematics import DOF, INDEX, Kinematics, arm_slice, pose
from sim.motions import HandTarget, MotionData, ObjectTarget, mirror
from sim.robot import ARMS, hand_closure_rate
from sim.trajectory import Limits

#: A hand target is reached within this distance (m) ...
POS_TOLERANCE = 0.006
#: ... and this orientation error (rad); a hand spec may allow more with "slack_rad".
ROT_TOLERANCE = 0.12
#: Gesture targets (not grasp sites) only need to look right: 1 cm and about 17 degrees.
GESTURE_POS_TOLERANCE = 0.01
GESTURE_ROT_TOLERANCE = 0.3
#: A held box may tilt this much (rad) from its target where the wrists cannot follow ...
HELD_ROT_TOLERANCE = 0.45
#: ... and miss its target position by this much (m).
HELD_POS_TOLERANCE = 0.015
IK_SEEDS = 6
#: Hand closure of a grip: a fully closed hand around the sides or top, and a half-closed
#: one under the box (the fingers would dig into the table).
GRIP_CLOSURE = 1.0
BOTTOM_GRIP_CLOSURE = 0.6
#: Hand closure at the home pose.
HOME_CLOSURE = 0.2


def frame_rotation(fingers: Sequence[float], palm: Sequence[float]) -> np.ndarray:
    """Return the hand rotation whose x axis follows the fingers and y axis the palm normal."""
    x = np.asarray(fingers, float)
    x /= np.linalg.norm(x)
    y = np.asarray(palm, float)
    y = y - y.dot(x) * x
    y /= np.linalg.norm(y)
    return np.column_stack([x, y, np.cross(x, y)])


def joint_limits(kin: Kinematics) -> Limits:
    """Return per-joint limits: ranges and speeds from the description, the rest from the scene.

    A hand's closure moves no faster than its slowest Hey5 actuator allows, whatever share
    of the limits a sub-goal moves at.
    """
    lim = kin.scene.limits
    vel, acc, jerk = [], [], []
    for name in DOF:
        if name.startswith("hand_"):
            vel.append(hand_closure_rate(kin.robot.description, name.split("_")[1]))
            acc.append(lim["hand_acceleration"])
            jerk.append(lim["hand_jerk"])
            continue
        group = "torso" if name.startswith("torso") else "head" if name.startswith(
            "head") else "arm"
        vel.append(kin.robot.velocity[name])
        acc.append(lim[f"{group}_acceleration"])
        jerk.append(lim[f"{group}_jerk"])
    hands = np.array([n.startswith("hand_") for n in DOF])
    soft = kin.robot.description
    lower = np.array([soft[n].soft_lower if n in soft else -np.inf for n in DOF])
    upper = np.array([soft[n].soft_upper if n in soft else np.inf for n in DOF])
    return Limits(np.array(vel), np.array(acc), np.array(jerk), hands, lower, upper)


def vec3(values: Any) -> tuple[float, float, float]:
    """Return three floats."""
    x, y, z = (float(v) for v in values)
    return (x, y, z)


@dataclass
class Canonical:
    """A hold's canonical state: configuration, each gripping hand's grip and the box pose."""

    q: np.ndarray
    grips: dict[str, np.ndarray]
    obj: np.ndarray
    #: Closure each gripping hand holds the box at.
    closures: dict[str, float] = field(default_factory=dict)


class Poses:
    """Targets, inverse kinematics and canonical hold states on one Kinematics instance."""

    def __init__(self, kin: Kinematics, data: MotionData) -> None:
        self.kin, self.data = kin, data
        self.limits = joint_limits(kin)
        self.default_speed = float(kin.scene.limits["default_speed"])
        self.dt = 1.0 / float(kin.scene.render["fps"])
        rest_left = np.array(data.data["rest"]["left"], float)
        self.rest = {"left": rest_left, "right": rest_left.copy()}
        self._ik_cache: dict[tuple[Any, ...], tuple[np.ndarray, bool, float, float]] = {}
        self.home = self._home_pose()
        self._canonical: dict[str, Canonical] = {}

    def _home_pose(self) -> np.ndarray:
        """Return the configuration with both hands at the home pose (from the rest pose)."""
        q = self.kin.neutral()
        for side in ARMS:
            q[arm_slice(side)] = self.rest[side]
        home = q.copy()
        for side in ARMS:
            spec = self.data.data["home"]["left"]
            spec = spec if side == "left" else mirror(spec)
            target = self.hand_target(HandTarget.from_dict(spec), side, np.eye(4), home)
            solved, ok, pos, rot = self.solve(side, target, home)
            if not ok:
                raise RuntimeError(f"home pose of the {side} arm is unreachable "
                                   f"({pos:.3f} m, {rot:.2f} rad off)")
            home = solved
        for side in ARMS:
            home[INDEX[f"hand_{side}"]] = HOME_CLOSURE
        return home

    def frame(self, name: str, obj: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Return the world pose of a named reference frame at configuration q."""
        if name == "object":
            return obj
        if name == "world":
            return np.eye(4)
        self.kin.set_state(q)
        if name == "torso":
            return self.kin.link_pose("torso_lift_link")
        if name == "head":
            return pose(self.kin.link_pose("head_2_link")[:3, 3])
        if name in ("hand_left", "hand_right"):
            return pose(self.kin.hand_pose(name.split("_")[1])[:3, 3])
        raise ValueError(f"unknown frame {name!r}; valid: object, torso, head, hand_left, "
                         f"hand_right, world")

    def hand_target(self, spec: HandTarget, side: str, obj: np.ndarray,
                    q: np.ndarray) -> np.ndarray:
        """Return a hand's world target pose from a pose or grasp-site target."""
        if spec.site is not None:
            site = self.data.data["sites"][spec.site]
            site = site if side == "left" else mirror(site)
            local = pose(np.asarray(site["xyz"], float) + np.asarray(spec.offset, float),
                         frame_rotation(site["fingers"], site["palm"]))
            return obj @ local
        if spec.frame is None:
            raise ValueError("a hand target needs a site or a frame")
        base = self.frame(spec.frame, obj, q)
        return base @ pose(list(spec.xyz), frame_rotation(spec.fingers, spec.palm))

    def object_target(self, spec: ObjectTarget, obj: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Return the box's world target pose from an object target."""
        frame = spec.frame
        if frame in ("initial", "lifted", "goal"):
            origin = self.kin.scene.object_xyz(frame)
        elif frame == "object":
            origin = obj[:3, 3]
        else:
            origin = self.frame(frame, obj, q)[:3, 3]
        rot = Rotation.from_euler("xyz", list(spec.rpy)).as_matrix()
        return pose(origin + np.asarray(spec.xyz, float), rot)

    def approach_offset(self, side: str, site: str) -> tuple[float, float, float]:
        """Return where an open hand waits beside a grasp site (written for the left hand)."""
        off = self.data.data["approach"][site]
        return vec3(off if side == "left" else mirror({"offset": off})["offset"])

    def solve(self, side: str, target: np.ndarray, q: np.ndarray, slack: float = ROT_TOLERANCE,
              reach: float = POS_TOLERANCE) -> tuple[np.ndarray, bool, float, float]:
        """Solve one arm's IK; return the configuration, whether it is reached and its errors.

        Seeds: the current pose, the rest pose, then fixed random ones; a second pass weights
        orientation less, so a wrist at its limit does not drag the hand off position.
        """
        key = (side, tuple(np.round(target[:3].ravel(), 4)), tuple(np.round(q, 3)), slack, reach)
        if key in self._ik_cache:
            sol, ok, pos, rot = self._ik_cache[key]
            return sol.copy(), ok, pos, rot
        sl = arm_slice(side)
        lo, hi = self.kin.limits(side)
        rng = np.random.default_rng(7)
        seeds = [q[sl].copy(), self.rest[side]]
        seeds += [lo + (hi - lo) * rng.random(7) for _ in range(IK_SEEDS)]
        best, best_score, best_err = q.copy(), np.inf, (np.inf, np.inf)
        for rot_weight in (0.6, 0.15):
            for seed in seeds:
                start = q.copy()
                start[sl] = seed
                sol, _ = self.kin.solve_arm(side, target, start, self.rest[side],
                                            rot_weight=rot_weight)
                pos, rot = self.kin.pose_errors(side, target, sol)
                score = max(pos / reach, rot / slack)
                if score < best_score:
                    best, best_score, best_err = sol, score, (pos, rot)
                if score <= 1:
                    break
            if best_score <= 1:
                break
        out = (best.copy(), bool(best_score <= 1), *best_err)
        self._ik_cache[key] = out
        return best, out[1], out[2], out[3]

    def object_pose(self, q: np.ndarray, grips: dict[str, np.ndarray],
                    static: np.ndarray) -> np.ndarray:
        """Return the box pose: following the first gripping hand, else where it rests."""
        if not grips:
            return static
        side = "left" if "left" in grips else "right"
        self.kin.set_state(q)
        return self.kin.hand_pose(side) @ grips[side]

    def grip_closure(self, site: str) -> float:
        """Return the hand closure a grip at a grasp site holds the box with."""
        return BOTTOM_GRIP_CLOSURE if site == "bottom" else GRIP_CLOSURE

    def site_of(self, side: str, hold: str) -> str:
        """Return the grasp site a hand takes in this hold (the other hand's, if it is free)."""
        sites = self.data.hold_sites(hold)
        return sites.get(side) or next(iter(sites.values()), "middle")

    def canonical(self, hold: str) -> Canonical:
        """Return (and cache) the canonical configuration, grips and box pose of a hold."""
        if hold in self._canonical:
            return self._canonical[hold]
        sites = self.data.hold_sites(hold)
        obj = pose(self.kin.scene.object_xyz("lifted" if sites else "initial"))
        q = self.home.copy()
        for side, site in sites.items():
            target = self.hand_target(HandTarget(site=site), side, obj, q)
            q, ok, _, _ = self.solve(side, target, q)
            if not ok:
                raise RuntimeError(f"canonical pose of hold {hold!r} unreachable ({side} arm)")
            q[INDEX[f"hand_{side}"]] = self.grip_closure(site)
        grips = {}
        for side in sites:
            self.kin.set_state(q)
            grips[side] = np.linalg.inv(self.kin.hand_pose(side)) @ obj
        closures = {side: float(q[INDEX[f"hand_{side}"]]) for side in sites}
        self._canonical[hold] = Canonical(q, grips, obj, closures)
        return self._canonical[hold]
