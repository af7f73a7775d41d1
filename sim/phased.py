"""The phased engine: a variant on its default motion's clock, hands blended between keys."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from planner.catalogue import Motion
from sim.execution import Execution
from sim.kinematics import DOF, INDEX, arm_slice
from sim.motions import HandTarget, MotionDataError, mirror
from sim.poses import (
    GESTURE_POS_TOLERANCE,
    GESTURE_ROT_TOLERANCE,
    HELD_POS_TOLERANCE,
    Canonical,
    Poses,
)
from sim.robot import ARMS
from sim.trajectory import (
    CollisionDetected,
    JointTrajectory,
    MotionPlanningError,
    UnreachableSubgoal,
)

#: A phase-locked gesture key placed "as soon as possible" blends within this share of
#: the joint limits (the rest is left for the carried box's own motion) ...
AUTO_LIMIT_SHARE = 0.75
#: ... and takes at least this long (s).
AUTO_MIN_BLEND_S = 0.3


class PhasedEngine:
    """Runs phase-locked variants; `base` returns the default execution of a base kind."""

    def __init__(self, poses: Poses, base: Callable[[str], Execution]) -> None:
        self.poses, self.kin, self.base = poses, poses.kin, base

    def run(self, m: Motion, hold: str, spec: dict[str, Any]) -> Execution:
        """Run a variant on its default motion's clock: same samples, gesture superimposed.

        The box follows the default's path (plus the spec's offset); each hand either copies
        the default's arm ("follow"), keeps its start pose, or blends between key targets
        whose configurations are tracked sample by sample. The duration is the default's.
        """
        base = self.base(spec["base"])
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
        run = self._execution(m, hold, spec, line, names, ends, index, placed)
        self._check_phased(run)
        return run

    def _execution(self, m: Motion, hold: str, spec: dict[str, Any], line: _Timeline,
                   names: list[str], ends: np.ndarray, index: np.ndarray,
                   placed: dict[str, list[_Key]]) -> Execution:
        """Return the filled-in timeline as an execution on the default's clock."""
        traj = self.base(spec["base"]).trajectory
        contacts = frozenset((str(a), str(b)) for a, b in spec.get("contact", []))
        out = JointTrajectory(m.name, traj.dt, traj.times.copy(), line.q, index,
                              tuple(float(e) * line.duration for e in ends), line.duration)
        return Execution(m.name, 1, hold, out, line.objs, tuple(names),
                         self._phase_targets(placed, ends, line),
                         tuple(frozenset() for _ in names), tuple(contacts for _ in names),
                         tuple(frozenset(g | t) for g, t in zip(line.gripping, line.touching,
                                                                strict=True)),
                         tuple(frozenset(g) for g in line.gripping),
                         tuple(dict(c) for c in line.carried))

    def _timeline(self, motion: str, hold: str, spec: dict[str, Any],
                  base: Execution) -> _Timeline:
        """Return the samples to fill in: the box on the default's path, arms at the start."""
        traj = base.trajectory
        phase = traj.times / traj.duration_s
        objs = _offset_path(base.object_poses, phase, spec.get("object"), motion)
        adapt = self.poses.data.data["phased"]["bases"][spec["base"]].get("adapt", {}).get(hold)
        if adapt:
            # Where a hold's wrists cannot keep the box level (top grip near the goal), the
            # box tilts on the way, as the planner lets a held box tilt elsewhere.
            for i, s in enumerate(phase):
                w = _smooth((s - adapt["from"]) / (adapt["to"] - adapt["from"]))
                tilt = Rotation.from_euler("xyz", np.asarray(adapt["rpy"], float) * w)
                objs[i, :3, :3] = tilt.as_matrix() @ objs[i, :3, :3]
        start = self.poses.canonical(hold)
        q = np.repeat(start.q[None], len(phase), axis=0)
        for name in ("torso_lift_joint", "head_1_joint", "head_2_joint"):
            q[:, INDEX[name]] = traj.positions[:, INDEX[name]]
        return _Timeline(motion, hold, start, phase, traj.duration_s, objs, q,
                         [set() for _ in phase], [set() for _ in phase],
                         [{} for _ in phase])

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
                raise MotionDataError(f"{self.poses.data.path}: phased motion {m.id!r} needs "
                                      f"'phases' for its sub-goals {names}")
            ends = [clock.at(k) for k in range(len(names))]
        else:
            if [r[0] for r in raw] != names:
                raise MotionDataError(
                    f"{self.poses.data.path}: phased motion {m.id!r}: phases "
                    f"{[r[0] for r in raw]} must be the catalogue's sub-goals {names}")
            ends = [clock.phase(r[1]) for r in raw]
        ends[-1] = 1.0
        if any(b <= a for a, b in zip(ends, ends[1:], strict=False)):
            raise MotionDataError(f"{self.poses.data.path}: phased motion {m.id!r}: phase ends "
                                  f"must increase, got {ends}")
        return names, np.array(ends)

    def _keys(self, side: str, raw: list[dict[str, Any]], start: Canonical, hold: str,
              clock: _Clock) -> list[_KeySpec]:
        """Return a hand's key targets, starting with its pose in the hold's canonical state."""
        gripping = side in start.grips
        first = _KeySpec(0.0, "grip" if gripping else "start",
                     float(start.q[INDEX[f"hand_{side}"]]), "start")
        keys = [first]
        for k, item in enumerate(raw):
            when = item.get("when")
            if when not in (None, "gripping", "free"):
                raise MotionDataError(f"{self.poses.data.path}: key 'when' must be gripping "
                                      f"or free, got {when!r}")
            if when == ("free" if gripping else "gripping"):
                continue
            target = item.get("to", keys[-1].target)
            if isinstance(target, dict):
                # A key may be written for the left hand, as "both" sub-goals are.
                target = HandTarget.from_dict(mirror(target) if item.get("mirror") else target)
            hand = item.get("hand")
            if "open_by" in item:
                # Opened this much from the hold's grip: a slow hand can only ease off
                # within a short handover.
                hand = self._closure(side, "grip", hold, 0.0) - float(item["open_by"])
            elif hand is None:
                hand = self._closure(side, target, hold, keys[-1].hand)
            at = None if item.get("at") is None else clock.phase(item["at"])
            speed = float(item.get("speed", 1.0))
            if not 0.0 < speed <= 1.0:
                raise MotionDataError(f"{self.poses.data.path}: key speed must be in (0, 1], "
                                      f"got {speed}")
            keys.append(_KeySpec(at, target, float(hand), str(item.get("name", f"{side}_{k}")),
                                 float(item.get("hold_s", 0.0)), speed))
        return keys

    def _blend_phase(self, side: str, delta: np.ndarray, hand: float, duration: float,
                     speed: float = 1.0) -> float:
        """Return the shortest minimum-jerk blend (as a phase) moving an arm by delta."""
        sl, h = arm_slice(side), INDEX[f"hand_{side}"]
        lim = self.poses.limits
        # The hand's own limit already keeps the Hey5 below its rated speed.
        share = np.append(np.full(7, AUTO_LIMIT_SHARE), 1.0) * speed
        d = np.append(np.abs(delta), abs(hand))
        v = np.append(lim.velocity[sl], lim.velocity[h]) * share
        a = np.append(lim.acceleration[sl], lim.acceleration[h]) * share
        j = np.append(lim.jerk[sl], lim.jerk[h]) * share
        need = np.maximum.reduce([1.875 * d / v, np.sqrt(5.7735 * d / a), np.cbrt(60.0 * d / j)])
        return max(float(need.max()), AUTO_MIN_BLEND_S) / duration

    def _closure(self, side: str, target: Any, hold: str, previous: float) -> float:
        """Return a key's default hand closure: closed on a grip, open near the box."""
        if target == "grip":
            return self.poses.grip_closure(self.poses.site_of(side, hold))
        if target == "approach":
            return 0.0
        if target == "home":
            return float(self.poses.home[INDEX[f"hand_{side}"]])
        return previous

    def _key_pose(self, key: _Key | _KeySpec, side: str, hold: str, start: Canonical,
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
            site = self.poses.site_of(side, hold)
            offset = self.poses.approach_offset(side, site)
            return self.poses.hand_target(HandTarget(site=site, offset=offset), side, obj,
                                          start.q)
        if not isinstance(target, HandTarget):
            raise MotionDataError(f"{self.poses.data.path}: unknown key target {target!r}; valid: "
                                  f"grip, approach, start, home or a hand pose")
        return self.poses.hand_target(target, side, obj, start.q)

    def _grip_pose(self, side: str, hold: str, start: Canonical,
                   obj: np.ndarray) -> np.ndarray:
        """Return where a hand not gripping in this hold takes the box (the other's site)."""
        site = self.poses.site_of(side, hold)
        return self.poses.hand_target(HandTarget(site=site), side, obj, start.q)

    @staticmethod
    def _moves_with_box(key: _Key | _KeySpec) -> bool:
        """Return whether a key's target is fixed to the box (so it is tracked per sample)."""
        t = key.target
        return t in ("grip", "approach") or (isinstance(t, HandTarget) and (
            t.site is not None or t.frame == "object"))

    def _key_track(self, motion: str, side: str, key: _KeySpec, seed: np.ndarray, lo: int,
                   hold: str, start: Canonical, objs: np.ndarray) -> np.ndarray:
        """Return one key's arm configuration at every sample from lo on (rows before: lo's)."""
        sl = arm_slice(side)
        n = len(objs)
        track = np.repeat(seed[None, sl], n, axis=0)
        if key.target == "start":
            track[:] = start.q[sl]
        elif key.target == "home":
            track[:] = self.poses.home[sl]
        elif not self._moves_with_box(key):
            # A pose in the torso or head frame stays put in the world: solve once.
            goal = self._key_pose(key, side, hold, start, objs[lo])
            assert goal is not None
            sol, ok, pos, rot = self.poses.solve(side, goal, seed, GESTURE_ROT_TOLERANCE,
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
                        prev, _, _, _ = self.poses.solve(side, goal, prev)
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
                raise MotionDataError(f"{self.poses.data.path}: motion {line.motion!r}: {side} key "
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
                line.carried[i][side] = self.poses.grip_closure(
                    self.poses.site_of(side, line.hold))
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
        lim = self.poses.limits
        for what, values, limit in (("velocity", vel, lim.velocity),
                                    ("acceleration", acc, lim.acceleration),
                                    ("jerk", jerk, lim.jerk)):
            over = np.abs(values) / limit
            if over.max() > 1.0 + 1e-6:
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
    start: Canonical
    phase: np.ndarray
    duration: float
    objs: np.ndarray
    q: np.ndarray
    #: Per sample: the hands gripping the box, and the hands that may touch it.
    gripping: list[set[str]]
    touching: list[set[str]]
    #: Per sample: the hands carrying the box and the closure each grips it at.
    carried: list[dict[str, float]]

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
            if base.carried_by and side in base.carried_by[i]:
                self.carried[i][side] = base.carried_by[i][side]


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
