"""Execute catalogue motions and hold transitions kinematically from canonical hold states."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from planner.catalogue import Catalogue, Motion
from sim.kinematics import DOF, INDEX, Kinematics, arm_slice, pose
from sim.motions import (
    HandTarget,
    MotionData,
    MotionDataError,
    ObjectTarget,
    StepSpec,
    mirror,
)
from sim.robot import ARMS
from sim.trajectory import (
    CollisionDetected,
    JointTrajectory,
    Limits,
    MotionPlanningError,
    UnreachableSubgoal,
    plan_motion,
)

#: A hand target is reached within this distance (m) ...
POS_TOLERANCE = 0.006
#: ... and this orientation error (rad); a hand spec may allow more with "slack_rad".
ROT_TOLERANCE = 0.12
#: A held box may tilt this much (rad) from its target where the wrists cannot follow.
HELD_ROT_TOLERANCE = 0.45
#: ... and miss its target position by this much (m).
HELD_POS_TOLERANCE = 0.015
#: Gesture targets (not grasp sites) only need to look right: 1 cm and about 17 degrees.
GESTURE_POS_TOLERANCE = 0.01
GESTURE_ROT_TOLERANCE = 0.3
IK_SEEDS = 6
#: Straight-line hand moves get a waypoint every this many metres or radians.
LINE_STEP_M = 0.08
LINE_STEP_RAD = 0.5
#: A phase-locked gesture key placed "as soon as possible" blends within this share of
#: the joint limits (the rest is left for the carried box's own motion) ...
AUTO_LIMIT_SHARE = 0.75
#: ... and takes at least this long (s).
AUTO_MIN_BLEND_S = 0.3


def frame_rotation(fingers: Sequence[float], palm: Sequence[float]) -> np.ndarray:
    """Return the hand rotation whose x axis follows the fingers and y axis the palm normal."""
    x = np.asarray(fingers, float)
    x /= np.linalg.norm(x)
    y = np.asarray(palm, float)
    y = y - y.dot(x) * x
    y /= np.linalg.norm(y)
    return np.column_stack([x, y, np.cross(x, y)])


@dataclass(frozen=True)
class Step:
    """A sub-goal as the motion planner sees it."""

    name: str
    speed: float
    pause_s: float
    index: int


@dataclass(frozen=True)
class Execution:
    """A planned motion: joint trajectory plus the box pose at every sample."""

    motion: str
    repetitions: int
    hold_in: str
    trajectory: JointTrajectory
    object_poses: np.ndarray
    subgoals: tuple[str, ...]
    #: Per sub-goal: hand side -> (world target pose, position tolerance in m).
    targets: tuple[dict[str, tuple[np.ndarray, float]], ...] = ()
    #: Per sub-goal: the hands gripping (or taking or leaving a grip on) the box meanwhile.
    holding: tuple[frozenset[str], ...] = ()
    #: Per sub-goal: link-name prefix pairs allowed to touch (a hand rubbing an arm).
    contacts: tuple[frozenset[tuple[str, str]], ...] = ()
    #: Per sample, where a hand takes or lets go within a sub-goal (phase-locked motions):
    #: the hands gripping or touching the box, and the hands gripping it.
    sample_holding: tuple[frozenset[str], ...] = ()
    sample_gripping: tuple[frozenset[str], ...] = ()

    @property
    def duration_s(self) -> float:
        """Return the execution time in simulated seconds."""
        return self.trajectory.duration_s

    def sample(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Return the joint configuration and the box pose at sample i."""
        return self.trajectory.positions[i], self.object_poses[i]

    def holding_at(self, i: int) -> frozenset[str]:
        """Return the hands gripping (or taking or leaving a grip on) the box at sample i."""
        if self.sample_holding:
            return self.sample_holding[i]
        return self.holding[int(self.trajectory.subgoal_index[i])]

    def gripping_at(self, i: int) -> frozenset[str]:
        """Return the hands whose grip carries the box at sample i."""
        if self.sample_gripping:
            return self.sample_gripping[i]
        return self.holding[int(self.trajectory.subgoal_index[i])]

    def contacts_at(self, i: int) -> frozenset[tuple[str, str]]:
        """Return the link pairs allowed to touch at sample i."""
        return self.contacts[int(self.trajectory.subgoal_index[i])]


@dataclass
class _Canonical:
    q: np.ndarray
    grips: dict[str, np.ndarray]
    obj: np.ndarray


@dataclass(frozen=True)
class _Solved:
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


#: A hand's step target: pose, orientation and position tolerance, straight line (or None).
_Goal = tuple[np.ndarray, float, float, "tuple[np.ndarray, np.ndarray] | None"]


def joint_limits(kin: Kinematics) -> Limits:
    """Return per-joint limits: the robot model's velocities, the scene's accelerations."""
    lim = kin.scene.limits
    vel, acc, jerk = [], [], []
    for name in DOF:
        if name.startswith("hand_"):
            vel.append(lim["hand_velocity"])
            acc.append(lim["hand_acceleration"])
            jerk.append(lim["hand_jerk"])
            continue
        group = "torso" if name.startswith("torso") else "head" if name.startswith(
            "head") else "arm"
        vel.append(kin.robot.velocity[name])
        acc.append(lim[f"{group}_acceleration"])
        jerk.append(lim[f"{group}_jerk"])
    return Limits(np.array(vel), np.array(acc), np.array(jerk))


def _vec3(values: Any) -> tuple[float, float, float]:
    """Return three floats."""
    x, y, z = (float(v) for v in values)
    return (x, y, z)


class Executor:
    """Plans motions on one Kinematics instance; canonical hold states are computed once."""

    def __init__(self, kin: Kinematics, data: MotionData, catalogue: Catalogue) -> None:
        self.kin, self.data, self.catalogue = kin, data, catalogue
        self.limits = joint_limits(kin)
        self.default_speed = float(kin.scene.limits["default_speed"])
        rest_left = np.array(data.data["rest"]["left"], float)
        self.rest = {"left": rest_left, "right": rest_left.copy()}
        self._ik_cache: dict[tuple[Any, ...], tuple[np.ndarray, bool, float, float]] = {}
        self.home = self._home_pose()
        self._canonical: dict[str, _Canonical] = {}
        self._bases: dict[str, Execution] = {}

    def _home_pose(self) -> np.ndarray:
        """Return the configuration with both hands at the home pose (from the rest pose)."""
        q = self.kin.neutral()
        for side in ARMS:
            q[arm_slice(side)] = self.rest[side]
        home = q.copy()
        for side in ARMS:
            spec = self.data.data["home"]["left"]
            spec = spec if side == "left" else mirror(spec)
            target = self._hand_target(HandTarget.from_dict(spec), side, np.eye(4), home)
            solved, ok, pos, rot = self._solve(side, target, home)
            if not ok:
                raise RuntimeError(f"home pose of the {side} arm is unreachable "
                                   f"({pos:.3f} m, {rot:.2f} rad off)")
            home = solved
        for side in ARMS:
            home[INDEX[f"hand_{side}"]] = 0.2
        return home

    # -- frames and targets -------------------------------------------------------------
    def _frame(self, name: str, obj: np.ndarray, q: np.ndarray) -> np.ndarray:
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

    def _hand_target(self, spec: HandTarget, side: str, obj: np.ndarray,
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
        base = self._frame(spec.frame, obj, q)
        return base @ pose(list(spec.xyz), frame_rotation(spec.fingers, spec.palm))

    def _object_target(self, spec: ObjectTarget, obj: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Return the box's world target pose from an object target."""
        frame = spec.frame
        if frame in ("initial", "lifted", "goal"):
            origin = self.kin.scene.object_xyz(frame)
        elif frame == "object":
            origin = obj[:3, 3]
        else:
            origin = self._frame(frame, obj, q)[:3, 3]
        rot = Rotation.from_euler("xyz", list(spec.rpy)).as_matrix()
        return pose(origin + np.asarray(spec.xyz, float), rot)

    def _solve(self, side: str, target: np.ndarray, q: np.ndarray, slack: float = ROT_TOLERANCE,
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

    # -- object pose ---------------------------------------------------------------------
    def _object_pose(self, q: np.ndarray, grips: dict[str, np.ndarray],
                     static: np.ndarray) -> np.ndarray:
        """Return the box pose: following the first gripping hand, else where it rests."""
        if not grips:
            return static
        side = "left" if "left" in grips else "right"
        self.kin.set_state(q)
        return self.kin.hand_pose(side) @ grips[side]

    def canonical(self, hold: str) -> _Canonical:
        """Return (and cache) the canonical configuration, grips and box pose of a hold."""
        if hold in self._canonical:
            return self._canonical[hold]
        sites = self.data.hold_sites(hold)
        scene = self.kin.scene
        obj = pose(scene.object_xyz("lifted" if sites else "initial"))
        q = self.home.copy()
        grips = {}
        for side, site in sites.items():
            target = self._hand_target(HandTarget(site=site), side, obj, q)
            q, ok, _, _ = self._solve(side, target, q)
            if not ok:
                raise RuntimeError(f"canonical pose of hold {hold!r} unreachable ({side} arm)")
            q[INDEX[f"hand_{side}"]] = 1.0 if site != "bottom" else 0.6
        for side in sites:
            self.kin.set_state(q)
            grips[side] = np.linalg.inv(self.kin.hand_pose(side)) @ obj
        self._canonical[hold] = _Canonical(q, grips, obj)
        return self._canonical[hold]

    def _line_path(self, q0: np.ndarray, q1: np.ndarray,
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
                qf, _ = self.kin.solve_arm(side, target, qf, self.rest[side], iterations=60)
            rows.append(qf)
            prev = qf
        rows.append(q1)
        return np.array(rows)

    def _detours(self, q0: np.ndarray, q1: np.ndarray, holding: set[str]) -> list[np.ndarray]:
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
                via, _, _, _ = self._solve(side, target, via, slack=np.pi, reach=0.05)
            out.append(via)
        home = mid.copy()
        for side in free:
            home[arm_slice(side)] = self.home[arm_slice(side)]
        out.append(home)
        return out

    # -- running -------------------------------------------------------------------------
    def run_motion(self, motion: Motion | str, repetitions: int = 1,
                   hold_in: str | None = None) -> Execution:
        """Plan a catalogue motion at a repetition count from its canonical start state."""
        m = motion if isinstance(motion, Motion) else self.catalogue.motion(motion)
        if not 1 <= repetitions <= m.max_repetitions:
            raise ValueError(f"motion {m.name!r} takes 1..{m.max_repetitions} repetitions, "
                             f"got {repetitions}")
        hold = hold_in or m.hold_in[0]
        if hold not in m.hold_in:
            raise ValueError(f"motion {m.name!r} cannot start from hold {hold!r}; "
                             f"valid: {list(m.hold_in)}")
        spec = self.data.phased(m.id)
        if spec is not None:
            base_motion, base_hold = self.data.base(spec["base"])
            if (m.id, hold) != (base_motion, base_hold):
                return self._run_phased(m, hold, spec)
        steps = [step for name, _, _ in m.subgoals.expand(repetitions)
                 for step in self.data.steps(m.id, name)]
        if m.stage != "transport":
            leaves = m.leaves(hold)
            steps.append(StepSpec(f"return_to_{leaves}", returns_to=leaves))
        return self._run(m.name, steps, hold, repetitions)

    def transition_steps(self, from_hold: str, to_hold: str) -> list[StepSpec]:
        """Return the regrasp sub-goals: each hand whose site changes lets go and re-grips."""
        src, dst = self.data.hold_sites(from_hold), self.data.hold_sites(to_hold)
        approach = self.data.data["approach"]
        steps: list[StepSpec] = []
        for side in ARMS:
            if side in dst and src.get(side) != dst[side]:
                site = dst[side]
                # Approach offsets are written for the left hand: the right one comes from -y.
                off = approach[site] if side == "left" else mirror({"offset": approach[site]})[
                    "offset"]
                steps.append(StepSpec(
                    f"{side}_to_{site}_approach",
                    hands={side: HandTarget(site=site, offset=_vec3(off), slack_rad=0.4)},
                    closure={side: 0.0}, touch=frozenset({side}),
                    release=frozenset({side}) if side in src else frozenset()))
                steps.append(StepSpec(f"{side}_grip_{site}", hands={side: HandTarget(site=site)},
                                      closure={side: 1.0 if site != "bottom" else 0.6},
                                      grip={side: site}))
        for side in ARMS:
            if side in src and side not in dst:
                steps.append(StepSpec(f"{side}_release", release=frozenset({side}),
                                      home=frozenset({side}), closure={side: 0.2}))
        steps.append(StepSpec(f"return_to_{to_hold}", returns_to=to_hold))
        return steps

    def run_transition(self, from_hold: str, to_hold: str) -> Execution:
        """Plan the regrasp from one held state to another."""
        t = self.catalogue.transition(from_hold, to_hold)
        return self._run(t.id, self.transition_steps(from_hold, to_hold), from_hold, 1)

    def _run(self, name: str, specs: list[StepSpec], hold: str, repetitions: int) -> Execution:
        """Plan a list of steps from a hold's canonical state.

        Every step's inverse kinematics is solved first, in order (each starts where the
        previous ended); the motion planner then times the configurations and checks the
        way between them against what each step says holds or touches the box.
        """
        start = self.canonical(hold)
        q, grips, obj = start.q, dict(start.grips), start.obj.copy()
        solved: list[_Solved] = []
        for spec in specs:
            step = self._solve_step(name, spec, q, grips, obj)
            solved.append(step)
            q, grips, obj = step.end, step.grips_after, step.obj_after
        steps = [Step(sp.name, sp.speed or self.default_speed, sp.pause_s, i)
                 for i, sp in enumerate(specs)]

        def ik(step: Any, q: np.ndarray) -> np.ndarray:
            return solved[step.index].path

        def collision(q: np.ndarray, step: Any) -> str | None:
            s = solved[step.index]
            self.kin.set_object(self._object_pose(q, s.grips_during, s.static))
            return self.kin.collision(q, set(s.grips_during) | s.touching,
                                      specs[step.index].contact)

        def detour(step: Any, q0: np.ndarray, q1: np.ndarray) -> list[np.ndarray]:
            return self._detours(q0, q1, set(solved[step.index].grips_during))

        traj = plan_motion(name, steps, start.q, ik, collision, self.limits,
                           dt=1.0 / float(self.kin.scene.render["fps"]), detour=detour,
                           check_every=2)
        objs = np.empty((len(traj.times), 4, 4))
        for i, qi in enumerate(traj.positions):
            s = solved[traj.subgoal_index[i]]
            objs[i] = self._object_pose(qi, s.grips_during, s.static)
        return Execution(name, repetitions, hold, traj, objs, tuple(s.name for s in steps),
                         tuple(s.targets for s in solved),
                         tuple(frozenset(s.grips_during) | s.touching for s in solved),
                         tuple(sp.contact for sp in specs))

    def _solve_step(self, motion: str, spec: StepSpec, q: np.ndarray,
                    grips: dict[str, np.ndarray], obj: np.ndarray) -> _Solved:
        """Solve one step from configuration q with the box gripped as given."""
        during = {s: g for s, g in grips.items() if s not in spec.release}
        obj_now = self._object_pose(q, grips, obj)
        touching = frozenset(grips) | frozenset(spec.grip) | spec.touch
        if spec.returns_to is not None:
            # The canonical grips (a few mm from the ones taken) make the box end exactly
            # where the hold state puts it, so concatenated segments join seamlessly.
            canon = self.canonical(spec.returns_to)
            return _Solved(canon.q.copy(), canon.q.copy(), dict(canon.grips), canon.obj.copy(),
                           dict(canon.grips), canon.obj.copy(), touching, {})
        obj_target = (self._object_target(spec.object, obj_now, q) if spec.object is not None
                      else obj_now)
        q_new = q.copy()
        if spec.torso is not None:
            q_new[INDEX["torso_lift_joint"]] = spec.torso
        if spec.head is not None:
            q_new[INDEX["head_1_joint"]], q_new[INDEX["head_2_joint"]] = spec.head
        for side, closure in spec.closure.items():
            q_new[INDEX[f"hand_{side}"]] = closure
        # Hands carrying the box, or going to a grasp site, move along straight lines.
        lines: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        targets: dict[str, tuple[np.ndarray, float]] = {}
        for side in ARMS:
            if side in spec.home:
                q_new[arm_slice(side)] = self.home[arm_slice(side)]
                continue
            goal = self._step_goal(spec, side, q, q_new, during, obj_now, obj_target)
            if goal is None:
                continue
            target, slack, reach, line = goal
            if line is not None:
                lines[side] = line
            q_new, ok, pos, rot = self._solve(side, target, q_new, slack, reach)
            targets[side] = (target, reach)
            if not ok:
                raise UnreachableSubgoal(
                    motion, spec.name, f"the {side} hand misses its target by {pos:.3f} m "
                    f"and {rot:.2f} rad (target {np.round(target[:3, 3], 3).tolist()})")
        # A held box ends where the hands took it, which may differ from a tilted target.
        obj_end = self._object_pose(q_new, during, obj_target) if during else obj_target
        after = dict(during)
        for side in spec.grip:
            self.kin.set_state(q_new)
            after[side] = np.linalg.inv(self.kin.hand_pose(side)) @ obj_end
        path = self._line_path(q, q_new, lines) if lines else q_new
        return _Solved(path, q_new, during, obj_now, after, obj_end, touching, targets)

    def _step_goal(self, spec: StepSpec, side: str, q: np.ndarray, q_new: np.ndarray,
                   during: dict[str, np.ndarray], obj_now: np.ndarray,
                   obj_target: np.ndarray) -> _Goal | None:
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
        target = self._hand_target(hand, side, obj_target, q_new)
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

    # -- phase-locked variants ------------------------------------------------------------
    def base_execution(self, kind: str) -> Execution:
        """Return (and cache) the default motion a phase-locked variant takes its timing from."""
        if kind not in self._bases:
            motion, hold = self.data.base(kind)
            m = self.catalogue.motion(motion)
            self._bases[kind] = self.run_motion(m, 1, hold)
        return self._bases[kind]

    def _run_phased(self, m: Motion, hold: str, spec: dict[str, Any]) -> Execution:
        """Run a variant on its default motion's clock: same samples, gesture superimposed.

        The box follows the default's path (plus the spec's offset); each hand either copies
        the default's arm ("follow"), keeps its start pose, or blends between key targets
        whose configurations are tracked sample by sample. The duration is the default's.
        """
        base = self.base_execution(spec["base"])
        line = self._timeline(m.name, hold, spec, base)
        follow = spec.get("follow", [])
        for side in follow:
            line.copy_arm(side, base)
        clock = _Clock(base, m.name)
        placed: dict[str, list[_Key]] = {}
        for side in ARMS:
            if side in follow or (side not in spec and side not in line.start.grips):
                continue
            keys = self._keys(side, spec.get(side, []), line.start, hold, clock)
            placed[side] = self._track_side(side, keys, line)
        clock.keys = {f"{side}:{k.name}": k.at for side, ks in placed.items() for k in ks}
        names, ends = self._phases(m, spec, base, clock)
        index = np.minimum(np.searchsorted(ends, line.phase - 1e-12), len(names) - 1)
        traj = base.trajectory
        for i in range(len(traj.times)):
            if base.gripping_at(i) and not line.gripping[i]:
                raise MotionPlanningError(m.name, names[int(index[i])],
                                          f"no hand holds the box at t={traj.times[i]:.2f} s")
        contacts = frozenset((str(a), str(b)) for a, b in spec.get("contact", []))
        out = JointTrajectory(m.name, traj.dt, traj.times.copy(), line.q, index,
                              tuple(float(e) * line.duration for e in ends), line.duration)
        run = Execution(m.name, 1, hold, out, line.objs, tuple(names),
                        self._phase_targets(placed, ends, line),
                        tuple(frozenset() for _ in names), tuple(contacts for _ in names),
                        tuple(frozenset(g | t) for g, t in zip(line.gripping, line.touching,
                                                               strict=True)),
                        tuple(frozenset(g) for g in line.gripping))
        self._check_phased(run)
        return run

    def _timeline(self, motion: str, hold: str, spec: dict[str, Any],
                  base: Execution) -> _Timeline:
        """Return the samples to fill in: the box on the default's path, arms at the start."""
        traj = base.trajectory
        phase = traj.times / traj.duration_s
        objs = _offset_path(base.object_poses, phase, spec.get("object"), motion)
        adapt = self.data.data["phased"]["bases"][spec["base"]].get("adapt", {}).get(hold)
        if adapt:
            # Where a hold's wrists cannot keep the box level (top grip near the goal), the
            # box tilts on the way, as the planner lets a held box tilt elsewhere.
            for i, s in enumerate(phase):
                w = _smooth((s - adapt["from"]) / (adapt["to"] - adapt["from"]))
                tilt = Rotation.from_euler("xyz", np.asarray(adapt["rpy"], float) * w)
                objs[i, :3, :3] = tilt.as_matrix() @ objs[i, :3, :3]
        start = self.canonical(hold)
        q = np.repeat(start.q[None], len(phase), axis=0)
        for name in ("torso_lift_joint", "head_1_joint", "head_2_joint"):
            q[:, INDEX[name]] = traj.positions[:, INDEX[name]]
        return _Timeline(motion, hold, start, phase, traj.duration_s, objs, q,
                         [set() for _ in phase], [set() for _ in phase])

    def _phase_targets(self, placed: dict[str, list[_Key]], ends: np.ndarray,
                       line: _Timeline) -> tuple[dict[str, tuple[np.ndarray, float]], ...]:
        """Return, per sub-goal, the hand targets reached exactly when it ends."""
        targets: list[dict[str, tuple[np.ndarray, float]]] = [{} for _ in ends]
        for side, keys in placed.items():
            for key in keys[1:]:
                at_end = np.flatnonzero(np.abs(ends - key.at) < 1e-9)
                goal = self._key_pose(key, side, line.hold, line.start,
                                      line.objs[line.index_at(key.at)])
                if len(at_end) and goal is not None:
                    tol = HELD_POS_TOLERANCE if key.target == "grip" else GESTURE_POS_TOLERANCE
                    targets[int(at_end[0])][side] = (goal, tol)
        return tuple(targets)

    def _phases(self, m: Motion, spec: dict[str, Any], base: Execution,
                clock: _Clock) -> tuple[list[str], np.ndarray]:
        """Return the variant's sub-goal names and the phase (0..1) each ends at."""
        names = [n for n, _, _ in m.subgoals.expand(1)]
        raw = spec.get("phases")
        if raw is None:
            if len(names) != len(base.subgoals):
                raise MotionDataError(f"{self.data.path}: phased motion {m.id!r} needs "
                                      f"'phases' for its sub-goals {names}")
            ends = [clock.at(k) for k in range(len(names))]
        else:
            if [r[0] for r in raw] != names:
                raise MotionDataError(
                    f"{self.data.path}: phased motion {m.id!r}: phases "
                    f"{[r[0] for r in raw]} must be the catalogue's sub-goals {names}")
            ends = [clock.phase(r[1]) for r in raw]
        ends[-1] = 1.0
        if any(b <= a for a, b in zip(ends, ends[1:], strict=False)):
            raise MotionDataError(f"{self.data.path}: phased motion {m.id!r}: phase ends "
                                  f"must increase, got {ends}")
        return names, np.array(ends)

    def _keys(self, side: str, raw: list[dict[str, Any]], start: _Canonical, hold: str,
              clock: _Clock) -> list[_KeySpec]:
        """Return a hand's key targets, starting with its pose in the hold's canonical state."""
        gripping = side in start.grips
        first = _KeySpec(0.0, "grip" if gripping else "start",
                     float(start.q[INDEX[f"hand_{side}"]]), "start")
        keys = [first]
        for k, item in enumerate(raw):
            when = item.get("when")
            if when not in (None, "gripping", "free"):
                raise MotionDataError(f"{self.data.path}: key 'when' must be gripping or free, "
                                      f"got {when!r}")
            if when == ("free" if gripping else "gripping"):
                continue
            target = item.get("to", keys[-1].target)
            if isinstance(target, dict):
                # A key may be written for the left hand, as "both" sub-goals are.
                target = HandTarget.from_dict(mirror(target) if item.get("mirror") else target)
            hand = item.get("hand")
            if hand is None:
                hand = self._closure(side, target, hold, keys[-1].hand)
            at = None if item.get("at") is None else clock.phase(item["at"])
            speed = float(item.get("speed", 1.0))
            if not 0.0 < speed <= 1.0:
                raise MotionDataError(f"{self.data.path}: key speed must be in (0, 1], "
                                      f"got {speed}")
            keys.append(_KeySpec(at, target, float(hand), str(item.get("name", f"{side}_{k}")),
                                 float(item.get("hold_s", 0.0)), speed))
        return keys

    def _blend_phase(self, side: str, delta: np.ndarray, hand: float, duration: float,
                     speed: float = 1.0) -> float:
        """Return the shortest minimum-jerk blend (as a phase) moving an arm by delta."""
        sl, h = arm_slice(side), INDEX[f"hand_{side}"]
        lim = self.limits
        share = AUTO_LIMIT_SHARE * speed
        d = np.append(np.abs(delta), abs(hand))
        v = np.append(lim.velocity[sl], lim.velocity[h]) * share
        a = np.append(lim.acceleration[sl], lim.acceleration[h]) * share
        j = np.append(lim.jerk[sl], lim.jerk[h]) * share
        need = np.maximum.reduce([1.875 * d / v, np.sqrt(5.7735 * d / a), np.cbrt(60.0 * d / j)])
        return max(float(need.max()), AUTO_MIN_BLEND_S) / duration

    def _site_of(self, side: str, hold: str) -> str:
        """Return the grasp site a hand takes in this hold (the other hand's, if it is free)."""
        sites = self.data.hold_sites(hold)
        return sites.get(side) or next(iter(sites.values()), "middle")

    def _closure(self, side: str, target: Any, hold: str, previous: float) -> float:
        """Return a key's default hand closure: closed on a grip, open near the box."""
        if target == "grip":
            return 0.6 if self._site_of(side, hold) == "bottom" else 1.0
        if target == "approach":
            return 0.0
        if target == "home":
            return float(self.home[INDEX[f"hand_{side}"]])
        return previous

    def _key_pose(self, key: _Key | _KeySpec, side: str, hold: str, start: _Canonical,
                  obj: np.ndarray) -> np.ndarray | None:
        """Return a key's world hand pose with the box at obj (None for joint-space keys)."""
        target = key.target
        if target in ("start", "home"):
            return None
        if target == "grip":
            if side in start.grips:
                return obj @ np.linalg.inv(start.grips[side])
            return self._grip_pose(side, hold, start, obj)
        if target == "approach":
            site = self._site_of(side, hold)
            off = self.data.data["approach"][site]
            off = off if side == "left" else mirror({"offset": off})["offset"]
            return self._hand_target(HandTarget(site=site, offset=_vec3(off)), side, obj,
                                     start.q)
        if not isinstance(target, HandTarget):
            raise MotionDataError(f"{self.data.path}: unknown key target {target!r}; valid: "
                                  f"grip, approach, start, home or a hand pose")
        return self._hand_target(target, side, obj, start.q)

    def _grip_pose(self, side: str, hold: str, start: _Canonical,
                   obj: np.ndarray) -> np.ndarray:
        """Return where a hand not gripping in this hold takes the box (the other's site)."""
        return self._hand_target(HandTarget(site=self._site_of(side, hold)), side, obj, start.q)

    @staticmethod
    def _moves_with_box(key: _Key | _KeySpec) -> bool:
        """Return whether a key's target is fixed to the box (so it is tracked per sample)."""
        t = key.target
        return t in ("grip", "approach") or (isinstance(t, HandTarget) and (
            t.site is not None or t.frame == "object"))

    def _key_track(self, motion: str, side: str, key: _KeySpec, seed: np.ndarray, lo: int,
                   hold: str, start: _Canonical, objs: np.ndarray) -> np.ndarray:
        """Return one key's arm configuration at every sample from lo on (rows before: lo's)."""
        sl = arm_slice(side)
        n = len(objs)
        track = np.repeat(seed[None, sl], n, axis=0)
        if key.target == "start":
            track[:] = start.q[sl]
        elif key.target == "home":
            track[:] = self.home[sl]
        elif not self._moves_with_box(key):
            # A pose in the torso or head frame stays put in the world: solve once.
            goal = self._key_pose(key, side, hold, start, objs[lo])
            assert goal is not None
            sol, ok, pos, rot = self._solve(side, goal, seed, GESTURE_ROT_TOLERANCE,
                                            GESTURE_POS_TOLERANCE)
            if not ok:
                raise UnreachableSubgoal(motion, key.name, f"the {side} hand misses its "
                                         f"target by {pos:.3f} m and {rot:.2f} rad")
            track[:] = sol[sl]
        else:
            prev = seed.copy()
            for i in range(lo, n):
                goal = self._key_pose(key, side, hold, start, objs[i])
                assert goal is not None
                if i == lo and key.name != "start":
                    # Continue from the previous key's arm, so the blend stays on its branch;
                    # only a target that continuation cannot reach gets a seeded solve.
                    prev = self.kin.track_arm(side, goal, prev, iterations=150)
                    pos, rot = self.kin.pose_errors(side, goal, prev)
                    if pos > GESTURE_POS_TOLERANCE or rot > GESTURE_ROT_TOLERANCE:
                        prev, _, _, _ = self._solve(side, goal, prev)
                prev = self.kin.track_arm(side, goal, prev)
                track[i] = prev[sl]
            track[:lo] = track[lo]
        return track

    def _track_side(self, side: str, keys: list[_KeySpec], line: _Timeline) -> list[_Key]:
        """Write one hand's joint values, blending between key configurations tracked in time.

        A key without "at" comes as soon after the previous one as a blend within a share
        of the joint limits allows (plus its hold_s); the keys are returned with their phases.
        """
        placed, tracks = self._place_keys(side, keys, line)
        sl = arm_slice(side)
        for k, done in enumerate(placed):
            i = line.index_at(done.at)
            goal = self._key_pose(done, side, line.hold, line.start, line.objs[i])
            if goal is not None:
                probe = line.q[i].copy()
                probe[sl] = tracks[k][i]
                miss, _ = self.kin.pose_errors(side, goal, probe)
                tol = HELD_POS_TOLERANCE if done.target == "grip" else GESTURE_POS_TOLERANCE
                if miss > tol:
                    raise UnreachableSubgoal(line.motion, done.name, f"the {side} hand misses "
                                             f"its target by {miss:.3f} m")
        self._blend_keys(side, placed, tracks, line)
        last = placed[-1]
        if last.target == "grip":
            slips = []
            for i in range(line.index_at(last.at), len(line.phase)):
                grip = self._key_pose(last, side, line.hold, line.start, line.objs[i])
                assert grip is not None
                slips.append(self.kin.pose_errors(side, grip, line.q[i])[0])
            if slips and max(slips) > HELD_POS_TOLERANCE:
                raise UnreachableSubgoal(line.motion, last.name,
                                         f"the {side} hand slips {max(slips):.3f} m off its grip")
        return placed

    def _place_keys(self, side: str, keys: list[_KeySpec],
                    line: _Timeline) -> tuple[list[_Key], list[np.ndarray]]:
        """Return the keys with their phases and each key's tracked arm configurations."""
        sl = arm_slice(side)
        tracks: list[np.ndarray] = []
        placed: list[_Key] = []
        for k, key in enumerate(keys):
            prev_at = placed[-1].at + placed[-1].hold_s / line.duration if placed else 0.0
            lo = line.index_at(prev_at)
            seed = line.q[lo].copy()
            seed[sl] = tracks[-1][lo] if tracks else line.start.q[sl]
            track = self._key_track(line.motion, side, key, seed, lo, line.hold, line.start,
                                    line.objs)
            if key.at is not None:
                at = key.at
            else:
                at = prev_at + self._blend_phase(side, track[lo] - tracks[-1][lo],
                                                 key.hand - placed[-1].hand, line.duration,
                                                 key.speed)
            if k and at <= prev_at:
                raise MotionDataError(f"{self.data.path}: motion {line.motion!r}: {side} key "
                                      f"{key.name!r} at {at:.3f} is not after the previous one")
            if at > 1.0 + 1e-9:
                raise MotionPlanningError(line.motion, key.name, f"the {side} hand's gesture "
                                          f"needs {at:.2f} of the default's duration")
            tracks.append(track)
            placed.append(_Key(at, key.target, key.hand, key.name, key.hold_s, key.speed))
        return placed, tracks

    def _blend_keys(self, side: str, placed: list[_Key], tracks: list[np.ndarray],
                    line: _Timeline) -> None:
        """Write the arm and hand closure between keys, and which samples grip or touch."""
        sl, hand = arm_slice(side), INDEX[f"hand_{side}"]
        ats = [k.at for k in placed]
        for i, s in enumerate(line.phase):
            j = int(np.searchsorted(ats, s, side="right"))
            a = placed[j - 1]
            if j >= len(placed):
                line.q[i, sl], line.q[i, hand] = tracks[j - 1][i], a.hand
                held, near = a.target == "grip", self._moves_with_box(a)
            else:
                b = placed[j]
                leave = a.at + a.hold_s / line.duration
                w = _smooth((s - leave) / (b.at - leave))
                line.q[i, sl] = (1 - w) * tracks[j - 1][i] + w * tracks[j][i]
                line.q[i, hand] = (1 - w) * a.hand + w * b.hand
                held = a.target == "grip" and b.target == "grip"
                near = self._moves_with_box(a) or self._moves_with_box(b)
            if held:
                line.gripping[i].add(side)
            if near:
                line.touching[i].add(side)

    def _check_phased(self, run: Execution) -> None:
        """Raise unless the phase-locked motion keeps the joint limits and stays clear."""
        traj = run.trajectory
        uniform = traj.positions[: len(traj.times) - 1]
        dt = traj.dt
        vel = np.diff(uniform, axis=0) / dt
        acc = np.diff(vel, axis=0) / dt
        jerk = np.diff(acc, axis=0) / dt
        for what, values, limit, slack in (("velocity", vel, self.limits.velocity, 1.0),
                                           ("acceleration", acc, self.limits.acceleration, 1.0),
                                           ("jerk", jerk, self.limits.jerk, 1.0)):
            over = np.abs(values) / limit
            if over.max() > slack + 1e-6:
                i, j = (int(x) for x in np.unravel_index(int(np.argmax(over)), over.shape))
                k = int(traj.subgoal_index[min(i + 1, len(traj.times) - 1)])
                raise MotionPlanningError(
                    run.motion, run.subgoals[k], f"{DOF[j]} {what} {values[i, j]:.2f} exceeds "
                    f"its limit {limit[j]:.2f} at t={traj.times[i]:.2f} s")
        for i in range(0, len(traj.times), 2):
            q, obj = run.sample(i)
            self.kin.set_object(obj)
            hit = self.kin.collision(q, set(run.holding_at(i)), run.contacts_at(i))
            if hit:
                k = int(traj.subgoal_index[i])
                raise CollisionDetected(run.motion, run.subgoals[k],
                                        f"{hit} at t={traj.times[i]:.2f} s")


@dataclass
class _Timeline:
    """The samples a phase-locked motion fills in: the default's clock, the box, the arms."""

    motion: str
    hold: str
    start: _Canonical
    phase: np.ndarray
    duration: float
    objs: np.ndarray
    q: np.ndarray
    #: Per sample: the hands gripping the box, and the hands that may touch it.
    gripping: list[set[str]]
    touching: list[set[str]]

    def index_at(self, at: float) -> int:
        """Return the first sample at or after a phase."""
        return min(int(np.searchsorted(self.phase, at - 1e-12)), len(self.phase) - 1)

    def copy_arm(self, side: str, base: Execution) -> None:
        """Make one arm (and its hand) do exactly what it does in the default motion."""
        traj = base.trajectory
        self.q[:, arm_slice(side)] = traj.positions[:, arm_slice(side)]
        self.q[:, INDEX[f"hand_{side}"]] = traj.positions[:, INDEX[f"hand_{side}"]]
        for i in range(len(self.phase)):
            if side in base.gripping_at(i):
                self.gripping[i].add(side)
            if side in base.holding_at(i):
                self.touching[i].add(side)


def _smooth(u: float) -> float:
    """Return the minimum-jerk blend weight (zero velocity and acceleration at both ends)."""
    u = min(max(u, 0.0), 1.0)
    return u * u * u * (10.0 - 15.0 * u + 6.0 * u * u)


@dataclass(frozen=True)
class _KeySpec:
    """A hand target of a phase-locked motion as written: its phase may be left open."""

    at: float | None
    target: Any
    hand: float
    name: str
    hold_s: float = 0.0
    speed: float = 1.0


@dataclass(frozen=True)
class _Key:
    """A hand target a phase-locked motion reaches at a phase (0..1 of the duration)."""

    at: float
    target: Any
    hand: float
    name: str
    #: Seconds the hand stays at this key before blending on.
    hold_s: float = 0.0
    #: Share of the automatic blend's limits used to reach this key (slow moves < 1).
    speed: float = 1.0


class _Clock:
    """Phases (0..1) of a default motion's duration, by number or by its sub-goal names."""

    def __init__(self, base: Execution, motion: str) -> None:
        self.base, self.motion = base, motion
        #: "side:key name" -> phase, once the hands' keys are placed.
        self.keys: dict[str, float] = {}

    def at(self, k: int) -> float:
        """Return the phase at which the default reaches its k-th sub-goal."""
        traj = self.base.trajectory
        return float(traj.reached_at[k] / traj.duration_s)

    def phase(self, value: Any) -> float:
        """Return a phase given as a number in [0, 1] or a default sub-goal's name."""
        if isinstance(value, str) and value in self.keys:
            return self.keys[value]
        if isinstance(value, str):
            if value not in self.base.subgoals:
                raise MotionDataError(f"motion {self.motion!r}: {value!r} is not a sub-goal of "
                                      f"{self.base.motion!r}: {list(self.base.subgoals)}")
            return self.at(self.base.subgoals.index(value))
        value = float(value)
        if not 0.0 <= value <= 1.0:
            raise MotionDataError(f"motion {self.motion!r}: phase {value} is outside 0..1")
        return value


def _offset_path(poses: np.ndarray, phase: np.ndarray, spec: dict[str, Any] | None,
                 motion: str) -> np.ndarray:
    """Return the default's box path with a gesture's offset added (zero at both ends)."""
    out = poses.copy()
    if not spec:
        return out
    keys = [(0.0, np.zeros(3), np.zeros(3))]
    for item in spec.get("keys", []):
        keys.append((float(item[0]), np.asarray(item[1], float),
                     np.asarray(item[2] if len(item) > 2 else [0, 0, 0], float)))
    if np.any(keys[-1][1]) or np.any(keys[-1][2]) or (len(keys) > 1 and keys[-1][0] != 1.0):
        raise MotionDataError(f"motion {motion!r}: the box offset must return to zero at "
                              f"phase 1, so the box ends at the goal")
    osc = spec.get("oscillate")
    for i, s in enumerate(phase):
        j = min(int(np.searchsorted([k[0] for k in keys], s, side="right")), len(keys) - 1)
        a, b = keys[j - 1], keys[j]
        w = _smooth((s - a[0]) / (b[0] - a[0])) if b[0] > a[0] else 1.0
        xyz = (1 - w) * a[1] + w * b[1]
        rpy = (1 - w) * a[2] + w * b[2]
        if osc:
            u = (s - osc["from"]) / (osc["to"] - osc["from"])
            if 0.0 < u < 1.0:
                xyz = xyz + np.asarray(osc["xyz"], float) * (
                    np.sin(2 * np.pi * osc["cycles"] * u) * np.sin(np.pi * u) ** 2)
        out[i, :3, 3] += xyz
        out[i, :3, :3] = Rotation.from_euler("xyz", rpy).as_matrix() @ out[i, :3, :3]
    return out
