"""The stepped engine: solve each sub-goal's inverse kinematics, then time the way through."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from sim.execution import Execution, Step
from sim.kinematics import INDEX, arm_slice, pose
from sim.motions import HandTarget, StepSpec
from sim.poses import (
    GESTURE_POS_TOLERANCE,
    GESTURE_ROT_TOLERANCE,
    HELD_POS_TOLERANCE,
    HELD_ROT_TOLERANCE,
    HOME_CLOSURE,
    POS_TOLERANCE,
    ROT_TOLERANCE,
    Canonical,
    Poses,
)
from sim.robot import ARMS
from sim.trajectory import JointTrajectory, Limits, UnreachableSubgoal, plan_motion

#: Straight-line hand moves get a waypoint every this many metres or radians.
LINE_STEP_M = 0.08
LINE_STEP_RAD = 0.5


@dataclass(frozen=True)
class Solved:
    """One step's inverse kinematics: where the arms go and what holds the box meanwhile."""

    #: The step's configuration, or waypoints (one per row) ending there.
    path: np.ndarray
    end: np.ndarray
    #: Grips carrying the box during the step, and where it rests if none does.
    grips_during: dict[str, np.ndarray]
    static: np.ndarray
    #: Grips and box pose the next step starts from.
    grips_after: dict[str, np.ndarray]
    obj_after: np.ndarray
    #: Hands that may press into the box (taking or leaving a grip, or touching it).
    touching: frozenset[str]
    targets: dict[str, tuple[np.ndarray, float]]
    #: Closure each carrying hand grips at, during the step and after it.
    closures_during: dict[str, float]
    closures_after: dict[str, float]


#: A hand's step target: pose, orientation and position tolerance, straight line (or None).
Goal = tuple[np.ndarray, float, float, "tuple[np.ndarray, np.ndarray] | None"]


class SteppedEngine:
    """Plans a list of sub-goal steps from a start state on one robot."""

    def __init__(self, poses: Poses) -> None:
        self.poses, self.kin = poses, poses.kin

    def run(self, name: str, specs: list[StepSpec], start: Canonical, hold: str,
            repetitions: int, limits: Limits | None = None) -> Execution:
        """Plan a list of steps from a start state.

        Every step's inverse kinematics is solved first, in order (each starts where the
        previous ended); the motion planner then times the configurations and checks the
        way between them against what each step says holds or touches the box. `limits`
        replaces the robot's joint limits (a slower motion).
        """
        q, grips, obj = start.q, dict(start.grips), start.obj.copy()
        closures = dict(start.closures)
        solved: list[Solved] = []
        for spec in specs:
            step = self.solve_step(name, spec, q, grips, obj, closures)
            solved.append(step)
            q, grips, obj = step.end, step.grips_after, step.obj_after
            closures = step.closures_after
        traj = self._plan(name, specs, solved, start.q, limits or self.poses.limits)
        objs = np.empty((len(traj.times), 4, 4))
        for i, qi in enumerate(traj.positions):
            s = solved[traj.subgoal_index[i]]
            objs[i] = self.poses.object_pose(qi, s.grips_during, s.static)
        carried = tuple(solved[k].closures_during for k in traj.subgoal_index)
        return Execution(name, repetitions, hold, traj, objs, tuple(sp.name for sp in specs),
                         tuple(s.targets for s in solved),
                         tuple(frozenset(s.grips_during) | s.touching for s in solved),
                         tuple(sp.contact for sp in specs), carried_by=carried)

    def _plan(self, name: str, specs: list[StepSpec], solved: list[Solved],
              start: np.ndarray, limits: Limits) -> JointTrajectory:
        """Time the solved steps into one trajectory, checked against the scene."""
        steps = [Step(sp.name, sp.speed or self.poses.default_speed, sp.pause_s, i)
                 for i, sp in enumerate(specs)]

        def ik(step: Any, q: np.ndarray) -> np.ndarray:
            return solved[step.index].path

        def collision(q: np.ndarray, step: Any) -> str | None:
            s = solved[step.index]
            self.kin.set_object(self.poses.object_pose(q, s.grips_during, s.static))
            return self.kin.collision(q, set(s.grips_during) | s.touching,
                                      specs[step.index].contact)

        def detour(step: Any, q0: np.ndarray, q1: np.ndarray) -> list[np.ndarray]:
            return self.detours(q0, q1, set(solved[step.index].grips_during))

        return plan_motion(name, steps, start, ik, collision, limits,
                           dt=self.poses.dt, detour=detour, check_every=2)

    def solve_step(self, motion: str, spec: StepSpec, q: np.ndarray,
                   grips: dict[str, np.ndarray], obj: np.ndarray,
                   closures: dict[str, float]) -> Solved:
        """Solve one step from configuration q with the box gripped as given."""
        during = {s: g for s, g in grips.items() if s not in spec.release}
        closing = {s: c for s, c in closures.items() if s in during}
        obj_now = self.poses.object_pose(q, grips, obj)
        touching = frozenset(grips) | frozenset(spec.grip) | spec.touch
        if spec.returns_to is not None:
            # The canonical grips (a few mm from the ones taken) make the box end exactly
            # where the hold state puts it, so concatenated segments join seamlessly.
            canon = self.poses.canonical(spec.returns_to)
            return Solved(canon.q.copy(), canon.q.copy(), dict(canon.grips), canon.obj.copy(),
                          dict(canon.grips), canon.obj.copy(), touching, {},
                          dict(canon.closures), dict(canon.closures))
        obj_target = (self.poses.object_target(spec.object, obj_now, q)
                      if spec.object is not None else obj_now)
        q_new = self._fixed_joints(spec, q)
        lines, targets, q_new = self._solve_hands(motion, spec, q, q_new, during, obj_now,
                                                  obj_target)
        # A held box ends where the hands took it, which may differ from a tilted target.
        obj_end = self.poses.object_pose(q_new, during, obj_target) if during else obj_target
        after, closing_after = dict(during), dict(closing)
        for side in spec.grip:
            self.kin.set_state(q_new)
            after[side] = np.linalg.inv(self.kin.hand_pose(side)) @ obj_end
            closing_after[side] = float(q_new[INDEX[f"hand_{side}"]])
        path = self.line_path(q, q_new, lines) if lines else q_new
        return Solved(path, q_new, during, obj_now, after, obj_end, touching, targets,
                      closing, closing_after)

    def _fixed_joints(self, spec: StepSpec, q: np.ndarray) -> np.ndarray:
        """Return q with the step's torso, head, hand closures and home arms applied."""
        q_new = q.copy()
        if spec.torso is not None:
            q_new[INDEX["torso_lift_joint"]] = spec.torso
        if spec.head is not None:
            q_new[INDEX["head_1_joint"]], q_new[INDEX["head_2_joint"]] = spec.head
        for side, closure in spec.closure.items():
            q_new[INDEX[f"hand_{side}"]] = closure
        for side in spec.home:
            q_new[arm_slice(side)] = self.poses.home[arm_slice(side)]
        return q_new

    def _solve_hands(self, motion: str, spec: StepSpec, q: np.ndarray, q_new: np.ndarray,
                     during: dict[str, np.ndarray], obj_now: np.ndarray,
                     obj_target: np.ndarray) -> tuple[dict[str, tuple[np.ndarray, np.ndarray]],
                                                      dict[str, tuple[np.ndarray, float]],
                                                      np.ndarray]:
        """Solve each moving hand's target; hands carrying or gripping move along lines."""
        lines: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        targets: dict[str, tuple[np.ndarray, float]] = {}
        for side in ARMS:
            if side in spec.home:
                continue
            goal = self.step_goal(spec, side, q, q_new, during, obj_now, obj_target)
            if goal is None:
                continue
            target, slack, reach, line = goal
            if line is not None:
                lines[side] = line
            q_new, ok, pos, rot = self.poses.solve(side, target, q_new, slack, reach)
            targets[side] = (target, reach)
            if not ok:
                raise UnreachableSubgoal(
                    motion, spec.name, f"the {side} hand misses its target by {pos:.3f} m "
                    f"and {rot:.2f} rad (target {np.round(target[:3, 3], 3).tolist()})")
        return lines, targets, q_new

    def step_goal(self, spec: StepSpec, side: str, q: np.ndarray, q_new: np.ndarray,
                  during: dict[str, np.ndarray], obj_now: np.ndarray,
                  obj_target: np.ndarray) -> Goal | None:
        """Return a hand's target, tolerances and straight line for a step (None: stays)."""
        hand = spec.hands.get(side)
        if hand is None:
            if side not in during or spec.object is None:
                return None
            # A hand carrying the box follows it; a held box may tilt where wrists cannot.
            inv = np.linalg.inv(during[side])
            slack = (spec.object.slack_rad if spec.object.slack_rad is not None
                     else HELD_ROT_TOLERANCE)
            return (obj_target @ inv, slack, HELD_POS_TOLERANCE,
                    (obj_now @ inv, obj_target @ inv))
        target = self.poses.hand_target(hand, side, obj_target, q_new)
        slack, reach = ROT_TOLERANCE, POS_TOLERANCE
        if hand.site is None:
            slack, reach = GESTURE_ROT_TOLERANCE, GESTURE_POS_TOLERANCE
        if hand.slack_rad is not None:
            slack = hand.slack_rad
        line = None
        if hand.site is not None or hand.line:
            self.kin.set_state(q)
            line = (self.kin.hand_pose(side), target)
        return target, slack, reach, line

    def line_path(self, q0: np.ndarray, q1: np.ndarray,
                  lines: dict[str, tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
        """Return waypoints q0 → q1 moving the given hands along straight Cartesian lines.

        Other joints move linearly; each waypoint's IK is seeded from the previous one so
        the arm stays on one branch. The last row is q1 exactly.
        """
        dist = max(np.linalg.norm(b[:3, 3] - a[:3, 3]) for a, b in lines.values())
        angle = max(Rotation.from_matrix(b[:3, :3] @ a[:3, :3].T).magnitude()
                    for a, b in lines.values())
        n = int(np.clip(np.ceil(max(dist / LINE_STEP_M, angle / LINE_STEP_RAD)), 1, 16))
        if n == 1:
            return q1
        rows, prev = [], q0.copy()
        for f in np.arange(1, n) / n:
            qf = q0 + (q1 - q0) * f
            for side, (a, b) in lines.items():
                sl = arm_slice(side)
                qf[sl] = prev[sl]
                rot = Slerp([0, 1], Rotation.from_matrix([a[:3, :3], b[:3, :3]]))(f)
                target = pose(a[:3, 3] + (b[:3, 3] - a[:3, 3]) * f, rot.as_matrix())
                qf, _ = self.kin.solve_arm(side, target, qf, self.poses.rest[side],
                                           iterations=60)
            rows.append(qf)
            prev = qf
        rows.append(q1)
        return np.array(rows)

    def detours(self, q0: np.ndarray, q1: np.ndarray, holding: set[str]) -> list[np.ndarray]:
        """Return via configurations that lift free hands over the way between q0 and q1."""
        mid = (q0 + q1) / 2
        free = [s for s in ARMS if s not in holding
                and np.abs(q1[arm_slice(s)] - q0[arm_slice(s)]).max() > 0.05]
        if not free:
            return []
        out = []
        for lift, back in ((0.12, 0.0), (0.2, -0.1), (0.05, -0.15), (0.3, -0.05),
                           (-0.1, 0.1), (0.0, 0.15), (-0.15, 0.0)):
            via = mid.copy()
            for side in free:
                self.kin.set_state(q0)
                a = self.kin.hand_pose(side)
                self.kin.set_state(q1)
                b = self.kin.hand_pose(side)
                target = b.copy()
                target[:3, 3] = (a[:3, 3] + b[:3, 3]) / 2 + [back, 0.0, lift]
                via, _, _, _ = self.poses.solve(side, target, via, slack=np.pi, reach=0.05)
            out.append(via)
        home = mid.copy()
        for side in free:
            home[arm_slice(side)] = self.poses.home[arm_slice(side)]
        out.append(home)
        return out


def transition_steps(poses: Poses, from_hold: str, to_hold: str) -> list[StepSpec]:
    """Return the regrasp sub-goals: each hand whose site changes lets go and re-grips."""
    src, dst = poses.data.hold_sites(from_hold), poses.data.hold_sites(to_hold)
    steps: list[StepSpec] = []
    for side in ARMS:
        if side in dst and src.get(side) != dst[side]:
            site = dst[side]
            steps.append(StepSpec(
                f"{side}_to_{site}_approach",
                hands={side: HandTarget(site=site, offset=poses.approach_offset(side, site),
                                        slack_rad=0.4)},
                closure={side: 0.0}, touch=frozenset({side}),
                release=frozenset({side}) if side in src else frozenset()))
            steps.append(StepSpec(f"{side}_grip_{site}", hands={side: HandTarget(site=site)},
                                  closure={side: poses.grip_closure(site)},
                                  grip={side: site}))
    for side in ARMS:
        if side in src and side not in dst:
            steps.append(StepSpec(f"{side}_release", release=frozenset({side}),
                                  home=frozenset({side}), closure={side: HOME_CLOSURE}))
    steps.append(StepSpec(f"return_to_{to_hold}", returns_to=to_hold))
    return steps
