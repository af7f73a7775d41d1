"""Execute catalogue motions and hold transitions kinematically from canonical hold states."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from planner.catalogue import Catalogue, Motion
from planner.motion import JointTrajectory, Limits, UnreachableSubgoal, plan_motion
from sim.kinematics import DOF, INDEX, Kinematics, arm_slice, pose
from sim.motions import MotionData, mirror
from sim.robot import ARMS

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


def frame_rotation(fingers: list[float], palm: list[float]) -> np.ndarray:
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

    @property
    def duration_s(self) -> float:
        """Return the execution time in simulated seconds."""
        return self.trajectory.duration_s

    def sample(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Return the joint configuration and the box pose at sample i."""
        return self.trajectory.positions[i], self.object_poses[i]

    def holding_at(self, i: int) -> frozenset[str]:
        """Return the hands gripping the box at sample i."""
        return self.holding[int(self.trajectory.subgoal_index[i])]

    def contacts_at(self, i: int) -> frozenset[tuple[str, str]]:
        """Return the link pairs allowed to touch at sample i."""
        return self.contacts[int(self.trajectory.subgoal_index[i])]


@dataclass
class _Canonical:
    q: np.ndarray
    grips: dict[str, np.ndarray]
    obj: np.ndarray


class Executor:
    """Plans motions on one Kinematics instance; canonical hold states are computed once."""

    def __init__(self, kin: Kinematics, data: MotionData, catalogue: Catalogue) -> None:
        self.kin, self.data, self.catalogue = kin, data, catalogue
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
        self.limits = Limits(np.array(vel), np.array(acc), np.array(jerk))
        self.default_speed = float(lim["default_speed"])
        rest_left = np.array(data.data["rest"]["left"], float)
        self.rest = {"left": rest_left, "right": rest_left.copy()}
        self._ik_cache: dict[tuple[Any, ...], tuple[np.ndarray, bool, float, float]] = {}
        q = kin.neutral()
        for side in ARMS:
            q[arm_slice(side)] = self.rest[side]
        self.home = q.copy()
        for side in ARMS:
            spec = data.data["home"]["left"]
            spec = spec if side == "left" else mirror(spec)
            target = self._hand_target(spec, side, np.eye(4), self.home)
            solved, ok, pos, rot = self._solve(side, target, self.home)
            if not ok:
                raise RuntimeError(f"home pose of the {side} arm is unreachable "
                                   f"({pos:.3f} m, {rot:.2f} rad off)")
            self.home = solved
        for side in ARMS:
            self.home[INDEX[f"hand_{side}"]] = 0.2
        self._canonical: dict[str, _Canonical] = {}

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

    def _hand_target(self, spec: dict[str, Any], side: str, obj: np.ndarray,
                     q: np.ndarray) -> np.ndarray:
        """Return a hand's world target pose from a pose or grasp-site spec."""
        if "site" in spec:
            site = self.data.data["sites"][spec["site"]]
            site = site if side == "left" else mirror(site)
            off = np.asarray(spec.get("offset", [0, 0, 0]), float)
            local = pose(np.asarray(site["xyz"], float) + off,
                         frame_rotation(site["fingers"], site["palm"]))
            return obj @ local
        base = self._frame(spec["frame"], obj, q)
        return base @ pose(spec["xyz"], frame_rotation(spec["fingers"], spec["palm"]))

    def _object_target(self, spec: dict[str, Any], obj: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Return the box's world target pose from an object spec."""
        frame = spec["frame"]
        if frame in ("initial", "lifted", "goal"):
            origin = self.kin.scene.object_xyz(frame)
        elif frame == "object":
            origin = obj[:3, 3]
        else:
            origin = self._frame(frame, obj, q)[:3, 3]
        rot = Rotation.from_euler("xyz", spec.get("rpy", [0, 0, 0])).as_matrix()
        return pose(origin + np.asarray(spec.get("xyz", [0, 0, 0]), float), rot)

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
            target = self._hand_target({"site": site}, side, obj, q)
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
        steps: list[dict[str, Any]] = []
        for name, _, _ in m.subgoals.expand(repetitions):
            steps.extend(self.data.subgoal(m.id, name))
        if m.stage != "transport":
            steps.append({"name": f"return_to_{m.leaves(hold)}", "return": m.leaves(hold)})
        return self._run(m.name, steps, hold, repetitions)

    def transition_steps(self, from_hold: str, to_hold: str) -> list[dict[str, Any]]:
        """Return the regrasp sub-goals: each hand whose site changes lets go and re-grips."""
        src, dst = self.data.hold_sites(from_hold), self.data.hold_sites(to_hold)
        approach = self.data.data["approach"]
        steps: list[dict[str, Any]] = []
        for side in ARMS:
            if side in dst and src.get(side) != dst[side]:
                site = dst[side]
                off = approach[site] if side == "left" else mirror(approach[site])
                first: dict[str, Any] = {"name": f"{side}_to_{site}_approach",
                                         side: {"site": site, "offset": off, "slack_rad": 0.4},
                                         "hands": {side: 0.0}, "touch": [side]}
                if side in src:
                    first["release"] = [side]
                steps.append(first)
                steps.append({"name": f"{side}_grip_{site}", side: {"site": site},
                              "hands": {side: 1.0 if site != "bottom" else 0.6},
                              "grip": {side: site}})
        for side in ARMS:
            if side in src and side not in dst:
                steps.append({"name": f"{side}_release", "release": [side], side: "home",
                              "hands": {side: 0.2}})
        steps.append({"name": f"return_to_{to_hold}", "return": to_hold})
        return steps

    def run_transition(self, from_hold: str, to_hold: str) -> Execution:
        """Plan the regrasp from one held state to another."""
        t = self.catalogue.transition(from_hold, to_hold)
        return self._run(t.id, self.transition_steps(from_hold, to_hold), from_hold, 1)

    def _run(self, name: str, dicts: list[dict[str, Any]], hold: str,
             repetitions: int) -> Execution:
        """Plan a list of step dicts from a hold's canonical state."""
        start = self.canonical(hold)
        state: dict[str, Any] = {"grips": dict(start.grips), "obj": start.obj.copy()}
        during: list[tuple[dict[str, np.ndarray], np.ndarray]] = [({}, start.obj)] * len(dicts)
        targets: list[dict[str, tuple[np.ndarray, float]]] = [{} for _ in dicts]
        # Hands leaving or taking a grip in a step may press into the box during it.
        touching: list[set[str]] = [set() for _ in dicts]
        contacts = [frozenset((str(a), str(b)) for a, b in d.get("contact", [])) for d in dicts]
        for d in dicts:
            d.setdefault("speed", 0.0)
            d.setdefault("pause_s", 0.0)
        steps = [Step(d["name"], float(d["speed"]) or self.default_speed, float(d["pause_s"]), i)
                 for i, d in enumerate(dicts)]

        def ik(step: Any, q: np.ndarray) -> np.ndarray | None:
            d = dicts[step.index]
            grips = {s: g for s, g in state["grips"].items() if s not in d.get("release", [])}
            obj_now = self._object_pose(q, state["grips"], state["obj"])
            during[step.index] = (dict(grips), obj_now)
            touching[step.index] = (set(state["grips"]) | set(d.get("grip", {}))
                                    | set(d.get("touch", [])))
            if "return" in d:
                canon = self.canonical(d["return"])
                # The canonical grips (a few mm from the ones taken) make the box end exactly
                # where the hold state puts it, so concatenated segments join seamlessly.
                during[step.index] = (dict(canon.grips), canon.obj.copy())
                state["grips"], state["obj"] = dict(canon.grips), canon.obj.copy()
                return canon.q.copy()
            obj_target = self._object_target(d["object"], obj_now, q) if "object" in d else obj_now
            q_new = q.copy()
            if "torso" in d:
                q_new[INDEX["torso_lift_joint"]] = d["torso"]
            if "head" in d:
                q_new[INDEX["head_1_joint"]], q_new[INDEX["head_2_joint"]] = d["head"]
            for side, closure in d.get("hands", {}).items():
                q_new[INDEX[f"hand_{side}"]] = closure
            # Hands carrying the box, or going to a grasp site, move along straight lines.
            lines: dict[str, tuple[np.ndarray, np.ndarray]] = {}
            for side in ARMS:
                spec = d.get(side)
                if spec == "home":
                    q_new[arm_slice(side)] = self.home[arm_slice(side)]
                    continue
                if isinstance(spec, dict):
                    target = self._hand_target(spec, side, obj_target, q_new)
                elif side in grips and "object" in d:
                    target = obj_target @ np.linalg.inv(grips[side])
                else:
                    continue
                slack, reach = ROT_TOLERANCE, POS_TOLERANCE
                if not isinstance(spec, dict) and "object" in d:
                    # A held box may be allowed to tilt where the wrists cannot follow.
                    slack = float(d["object"].get("slack_rad", HELD_ROT_TOLERANCE))
                    reach = HELD_POS_TOLERANCE
                if isinstance(spec, dict) and "site" not in spec:
                    slack, reach = GESTURE_ROT_TOLERANCE, GESTURE_POS_TOLERANCE
                if isinstance(spec, dict):
                    slack = float(spec.get("slack_rad", slack))
                if isinstance(spec, dict) and ("site" in spec or spec.get("line")):
                    self.kin.set_state(q)
                    lines[side] = (self.kin.hand_pose(side), target)
                elif not isinstance(spec, dict):
                    inv = np.linalg.inv(grips[side])
                    lines[side] = (obj_now @ inv, obj_target @ inv)
                q_new, ok, pos, rot = self._solve(side, target, q_new, slack, reach)
                targets[step.index][side] = (target, reach)
                if not ok:
                    raise UnreachableSubgoal(
                        name, step.name, f"the {side} hand misses its target by {pos:.3f} m "
                        f"and {rot:.2f} rad (target {np.round(target[:3, 3], 3).tolist()})")
            # A held box ends where the hands took it, which may differ from a tilted target.
            obj_end = self._object_pose(q_new, grips, obj_target) if grips else obj_target
            for side in d.get("grip", {}):
                self.kin.set_state(q_new)
                grips[side] = np.linalg.inv(self.kin.hand_pose(side)) @ obj_end
            state["grips"], state["obj"] = grips, obj_end
            return self._line_path(q, q_new, lines) if lines else q_new

        def collision(q: np.ndarray, step: Any) -> str | None:
            grips, static = during[step.index]
            self.kin.set_object(self._object_pose(q, grips, static))
            return self.kin.collision(q, set(grips) | touching[step.index],
                                      contacts[step.index])

        def detour(step: Any, q0: np.ndarray, q1: np.ndarray) -> list[np.ndarray]:
            return self._detours(q0, q1, set(during[step.index][0]))

        traj = plan_motion(name, steps, start.q, ik, collision, self.limits,
                           dt=1.0 / float(self.kin.scene.render["fps"]), detour=detour,
                           check_every=2)
        objs = np.empty((len(traj.times), 4, 4))
        for i, q in enumerate(traj.positions):
            grips, static = during[traj.subgoal_index[i]]
            objs[i] = self._object_pose(q, grips, static)
        return Execution(name, repetitions, hold, traj, objs, tuple(s.name for s in steps),
                         tuple(targets),
                         tuple(frozenset(g) | frozenset(t) for (g, _), t in zip(
                             during, touching, strict=True)), tuple(contacts))
