"""Export simulated joint trajectories for a real TIAGo++: play_motion2 YAML, MCAP and CSV.

The simulator plans every motion on the reduced model (sim/models/README.md), whose
configuration is the torso, the head, both 7-DoF arms and one closure value (0..1) per
Hey5 hand. A real TIAGo++ takes the same torso, head and arm joints, and drives each Hey5
hand through three actuated joints (thumb, index, and middle-ring-little), so the export
maps a hand's closure onto those: 0 is the open hand, 1 the position PAL's own close
motion commands (sim.robot.HEY5_CLOSED). The simulator already closes the hand no faster
than the slowest actuator allows, so the export writes what it simulated, and refuses a
motion that leaves the description's soft limits, drives a joint faster than its limit, or
moves a carried box while a carrying hand is still closing.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from planner.catalogue import Catalogue
from planner.common.files import atomic_write_bytes, atomic_write_text, did_you_mean
from planner.common.method import PROPERTIES
from sim.execute import SAFE_SPEED
from sim.robot import ARMS, HEY5_CLOSED, JointLimit, description_limits
from sim.trajectory import MotionPlanningError

if TYPE_CHECKING:
    from planner.plan import Plan
    from sim.execute import Executor
    from sim.execution import Execution
    from sim.scene import Scene

FORMATS = ("play_motion2", "mcap", "csv")
#: Points per second in a play_motion2 motion (the controller interpolates between them).
DEFAULT_RATE_HZ = 10.0
#: The Hey5 hand's actuated joints, as the description names them (hand_<side>_<x>_joint).
HAND_ACTUATORS = ("thumb", "index", "mrl")
#: Decimal places of positions and times in YAML and CSV (a micro-radian, a microsecond).
DECIMALS = 6
#: The simulator's spline through waypoints may overshoot a soft limit by this much (rad
#: or m); the export holds such a joint at the soft limit and reports it, and refuses more.
CLAMP_TOLERANCE = 0.01
#: A position may pass a soft limit by this much (round-off) ...
POSITION_SLACK = 1e-9
#: ... and a velocity its limit by this share.
VELOCITY_SLACK = 1e-6
#: A carrying hand counts as closed within this much of its grip closure (0..1) ...
GRIP_SLACK = 1e-6
#: ... and a box as moving once it shifts this far (m) between samples.
BOX_STILL_M = 1e-6
#: Consecutive segments must meet within this distance (rad or m), or the robot would jump.
JOIN_TOLERANCE = 1e-6
#: Key prefix of every exported motion, so they stand apart from the robot's own motions.
KEY_PREFIX = "propcomm_"
#: The motion from PAL's home pose to where every plan starts.
APPROACH_KEY = KEY_PREFIX + "approach"
#: The line that sets off each dependency in a ROS 2 message definition (as rosbag2 writes).
_SEPARATOR = "=" * 80


def _lines(*lines: str) -> str:
    """Return the lines of a message definition, each ended by a newline."""
    return "".join(f"{line}\n" for line in lines)


def _msg(name: str, *fields: str) -> str:
    """Return one dependency's block of a ROS 2 message definition."""
    return _lines(_SEPARATOR, f"MSG: {name}", *fields)


_XYZ = ("float64 x", "float64 y", "float64 z")
_HEADER_MSGDEF = (
    _msg("std_msgs/Header", "builtin_interfaces/Time stamp", "string frame_id")
    + _msg("builtin_interfaces/Time", "int32 sec", "uint32 nanosec"))
_QUATERNION_MSGDEF = _msg("geometry_msgs/Quaternion", *_XYZ, "float64 w")
#: ROS 2 message definitions, each with its dependencies: sensor_msgs/msg/JointState,
#: geometry_msgs/msg/PoseStamped and tf2_msgs/msg/TFMessage.
JOINT_STATE_MSGDEF = _lines(
    "std_msgs/Header header", "string[] name", "float64[] position", "float64[] velocity",
    "float64[] effort") + _HEADER_MSGDEF
POSE_STAMPED_MSGDEF = (
    _lines("std_msgs/Header header", "geometry_msgs/Pose pose")
    + _msg("geometry_msgs/Pose", "geometry_msgs/Point position",
           "geometry_msgs/Quaternion orientation")
    + _msg("geometry_msgs/Point", *_XYZ) + _QUATERNION_MSGDEF + _HEADER_MSGDEF)
TF_MESSAGE_MSGDEF = (
    _lines("geometry_msgs/TransformStamped[] transforms")
    + _msg("geometry_msgs/TransformStamped", "std_msgs/Header header",
           "string child_frame_id", "geometry_msgs/Transform transform")
    + _msg("geometry_msgs/Transform", "geometry_msgs/Vector3 translation",
           "geometry_msgs/Quaternion rotation")
    + _msg("geometry_msgs/Vector3", *_XYZ) + _QUATERNION_MSGDEF + _HEADER_MSGDEF)
JOINT_STATES_TOPIC = "/joint_states"
PLAN_TOPIC = "/propcomm/plan"
BOX_POSE_TOPIC = "/propcomm/box_pose"
TF_TOPIC = "/tf"
#: The robot's root frame (the world origin of the simulated scene) and the box's frame.
BASE_FRAME = "base_footprint"
BOX_FRAME = "propcomm_box"
MCAP_TOPICS = {JOINT_STATES_TOPIC: ("sensor_msgs/msg/JointState", JOINT_STATE_MSGDEF),
               BOX_POSE_TOPIC: ("geometry_msgs/msg/PoseStamped", POSE_STAMPED_MSGDEF),
               TF_TOPIC: ("tf2_msgs/msg/TFMessage", TF_MESSAGE_MSGDEF)}
#: MCAP stamps count from this instant (time 0 of the motion), not from 1970.
STAMP_EPOCH = "2025-01-01T00:00:00Z"
STAMP_EPOCH_NS = 1_735_689_600 * 1_000_000_000


class MotionExportError(ValueError):
    """A motion cannot be exported (bad input or a motion the robot could not follow)."""


def description_path() -> Path:
    """Return the TIAGo++ description (URDF) that example-robot-data installs."""
    from sim.robot import SOURCE_URDF, _find_robots_dir

    return _find_robots_dir() / SOURCE_URDF


def urdf_limits(path: Path | None = None) -> dict[str, JointLimit]:
    """Return every revolute and prismatic joint's hard and soft limits and speed."""
    return description_limits(path or description_path())


def robot_joints() -> tuple[str, ...]:
    """Return the joints an export drives: torso, head, both arms, both hands' actuators."""
    names = ["torso_lift_joint", "head_1_joint", "head_2_joint"]
    for side in ARMS:
        names += [f"arm_{side}_{i}_joint" for i in range(1, 8)]
    for side in ARMS:
        names += [f"hand_{side}_{a}_joint" for a in HAND_ACTUATORS]
    return tuple(names)


def check_joints(names: Sequence[str], limits: dict[str, JointLimit]) -> tuple[str, ...]:
    """Return the chosen joints in export order; fail on one the model lacks or cannot drive."""
    drivable = robot_joints()
    if not names:
        raise MotionExportError("no joint chosen: give at least one joint name")
    for name in names:
        if name not in limits:
            raise MotionExportError(f"joint {name!r} is not in the TIAGo++ model "
                                    f"({description_path().name})."
                                    + did_you_mean(name, drivable, list_valid=False))
        if name not in drivable:
            raise MotionExportError(f"joint {name!r} is in the model but the simulator does "
                                    f"not drive it; exportable joints: {', '.join(drivable)}")
    chosen = set(names)
    return tuple(n for n in drivable if n in chosen)


def motion_key(text: str) -> str:
    """Return a play_motion2 motion key (a ROS parameter name part: [a-z0-9_])."""
    word = "".join(c if c.isalnum() else " " for c in text.lower())
    return KEY_PREFIX + "_".join(word.split())


@dataclass(frozen=True)
class Part:
    """One executed piece of an exported motion: a key element or a regrasp."""

    motion: str
    repetitions: int
    hold_in: str
    hold_out: str
    transition: bool
    start_s: float
    duration_s: float

    def to_dict(self) -> dict[str, Any]:
        """Return the JSON form."""
        return {"motion": self.motion, "repetitions": self.repetitions,
                "hold_in": self.hold_in, "hold_out": self.hold_out,
                "transition": self.transition, "start_s": self.start_s,
                "duration_s": self.duration_s}


@dataclass(frozen=True)
class RobotMotion:
    """A motion as the real robot plays it: named joints sampled at the trajectory rate."""

    key: str
    title: str
    description: str
    joints: tuple[str, ...]
    times: np.ndarray
    positions: np.ndarray
    parts: tuple[Part, ...]
    plan: dict[str, Any] | None = None
    #: Joints held at a soft limit the simulation overshot, and by how much at most.
    clamped: dict[str, float] = field(default_factory=dict)
    model_hash: str = field(default="")
    #: The box's pose in base_footprint at every sample: x, y, z, then an xyzw quaternion.
    box: np.ndarray | None = None

    @property
    def duration_s(self) -> float:
        """Return the motion's duration in seconds."""
        return float(self.times[-1])

    def velocities(self) -> np.ndarray:
        """Return joint velocities at every sample (finite differences over the samples)."""
        if len(self.times) < 2:
            return np.zeros_like(self.positions)
        return np.gradient(self.positions, self.times, axis=0)

    def sample_indices(self, rate_hz: float | None) -> np.ndarray:
        """Return the samples kept at rate_hz (every one when None), first and last included."""
        n = len(self.times)
        if rate_hz is None or n < 3:
            return np.arange(n)
        period = 1.0 / rate_hz
        wanted = np.arange(0.0, self.duration_s, period)
        idx = np.unique(np.clip(np.searchsorted(self.times, wanted - 1e-9), 0, n - 1))
        idx = idx[idx < n - 1]
        # A point just before the end adds nothing but a very short last interval.
        if len(idx) > 1 and self.duration_s - self.times[idx[-1]] < 0.5 * period:
            idx = idx[:-1]
        return np.append(idx, n - 1)

    def summary(self) -> dict[str, Any]:
        """Return what the motion is, for the MCAP plan channel and file metadata."""
        return {"key": self.key, "name": self.title, "description": self.description,
                "duration_s": self.duration_s, "joints": list(self.joints),
                "parts": [p.to_dict() for p in self.parts], "plan": self.plan,
                "clamped": self.clamped, "model_hash": self.model_hash}


def check_property(prop: str) -> str:
    """Return the property, failing on an unknown one with the valid names."""
    if prop not in PROPERTIES:
        raise MotionExportError(f"unknown property {prop!r}." + did_you_mean(prop, PROPERTIES))
    return prop


def check_ratio(ratio: float) -> float:
    """Return the time ratio, failing unless it is a finite number of at least 1."""
    if isinstance(ratio, bool) or not isinstance(ratio, int | float) or not math.isfinite(
            ratio) or ratio < 1:
        raise MotionExportError(f"time ratio must be a number >= 1 (1 = the default "
                                f"sequence's duration), got {ratio!r}")
    return float(ratio)


def check_rate(rate_hz: float | None) -> float | None:
    """Return the sampling rate, failing unless it is a positive finite number (or None)."""
    if rate_hz is not None and not (math.isfinite(rate_hz) and rate_hz > 0):
        raise MotionExportError(f"rate must be a positive number of points per second, "
                                f"got {rate_hz!r}")
    return rate_hz


class MotionExporter:
    """Turns executed motions into named-joint trajectories for the real robot."""

    def __init__(self, executor: Executor, catalogue: Catalogue,
                 joints: Sequence[str] | None = None,
                 limits: dict[str, JointLimit] | None = None, model_hash: str = "") -> None:
        self.executor, self.catalogue = executor, catalogue
        self.limits = limits or urdf_limits()
        self.joints = check_joints(list(joints) if joints else robot_joints(), self.limits)
        self.model_hash = model_hash
        #: Motions after which no reset could be planned, with the reason.
        self.no_reset: dict[str, str] = {}

    # -- what to export -------------------------------------------------------------------

    def element(self, name: str, repetitions: int = 1) -> RobotMotion:
        """Return one catalogue motion at a repetition count, from its first start hold."""
        from planner.catalogue import CatalogueError

        try:
            m = self.catalogue.motion(name)
        except CatalogueError as exc:
            raise MotionExportError(str(exc)) from None
        if not 1 <= repetitions <= m.max_repetitions:
            raise MotionExportError(f"{m.name!r} takes 1..{m.max_repetitions} repetitions, "
                                    f"got {repetitions}")
        hold = m.hold_in[0]
        ex = self.executor.run_motion(m, repetitions, hold)
        part = (ex, Part(m.name, repetitions, hold, m.leaves(hold), False, 0.0,
                         float(ex.duration_s)))
        reps = f" x{repetitions}" if m.max_repetitions > 1 else ""
        return self._assemble(
            motion_key(f"{m.name} r{repetitions}"), f"{m.name}{reps}",
            f"propcomm key element {m.name!r}{reps} ({m.stage} stage): {m.description} "
            f"Starts in hold {hold!r} (the first point), ends in {m.leaves(hold)!r}.", [part])

    def transition(self, from_hold: str, to_hold: str) -> RobotMotion:
        """Return the regrasp between two hold states."""
        from planner.catalogue import CatalogueError

        try:
            t = self.catalogue.transition(from_hold, to_hold)
        except CatalogueError as exc:
            raise MotionExportError(str(exc)) from None
        ex = self.executor.run_transition(from_hold, to_hold)
        part = (ex, Part(t.id, 1, from_hold, to_hold, True, 0.0, float(ex.duration_s)))
        return self._assemble(
            motion_key(f"regrasp {from_hold} to {to_hold}"),
            f"regrasp {from_hold} -> {to_hold}",
            f"propcomm regrasp from hold {from_hold!r} (the first point) to {to_hold!r}.", [part])

    def plan(self, plan: Plan) -> RobotMotion:
        """Return a whole plan, its regrasps included, as one motion."""
        return self._plan_motion(plan, self._plan_pieces(plan))

    def plan_with_approach_and_reset(self, plan: Plan) -> list[RobotMotion]:
        """Return the approach from PAL's home, the plan, and the reset after it."""
        pieces = self._plan_pieces(plan)
        motion = self._plan_motion(plan, pieces)
        return [self.approach(), motion, self._reset(motion.key, *pieces[-1])]

    def _plan_pieces(self, plan: Plan) -> list[tuple[Execution, Part]]:
        """Execute a plan's elements and regrasps in order."""
        from sim.clips import CompositionError, plan_segments

        try:
            specs = plan_segments(self.catalogue, plan)
        except CompositionError as exc:
            raise MotionExportError(str(exc)) from None
        pieces, start = [], 0.0
        for spec in specs:
            if spec.transition:
                t = next(t for t in self.catalogue.transitions if t.id == spec.motion)
                ex = self.executor.run_transition(t.from_hold, t.to_hold)
                name = t.id
            else:
                ex = self.executor.run_motion(spec.motion, spec.repetitions, spec.hold_in)
                name = self.catalogue.motion(spec.motion).name
            pieces.append((ex, Part(name, spec.repetitions, spec.hold_in, spec.hold_out,
                                    spec.transition, start, float(ex.duration_s))))
            start += float(ex.duration_s)
        return pieces

    def _plan_motion(self, plan: Plan, pieces: list[tuple[Execution, Part]]) -> RobotMotion:
        """Return a plan's executed pieces as one motion."""
        names = [p.motion + (f" x{p.repetitions}" if p.repetitions > 1 else "")
                 for _, p in pieces if not p.transition]
        ratio = f"{plan.time_ratio:g}"
        return self._assemble(
            motion_key(f"{plan.property} ratio {ratio}"),
            f"{plan.property} at time ratio {ratio}",
            f"propcomm plan communicating {plan.property!r} at time ratio {ratio}: "
            f"{', '.join(names)}. Starts in hold {pieces[0][1].hold_in!r} (the first point), "
            f"where propcomm_approach ends.", pieces, plan=plan.to_dict())

    def approach(self) -> RobotMotion:
        """Return the slow approach from PAL's home pose to the pose every plan starts from."""
        ex = self.executor.approach()
        part = Part("approach", 1, "none", "none", False, 0.0, float(ex.duration_s))
        return self._assemble(
            APPROACH_KEY, "approach from home",
            "propcomm approach: from PAL's home pose (arms tucked, torso 0.15 m) to the pose "
            "every propcomm plan starts from, the box on the table; no joint faster than "
            f"{SAFE_SPEED} rad/s. Play it once before the first plan.", [(ex, part)])

    def _reset(self, after_key: str, ex: Execution, part: Part) -> RobotMotion:
        """Return the reset following an executed piece that ends with the box carried."""
        reset = self.executor.reset(ex, part.hold_out)
        what = after_key.removeprefix(KEY_PREFIX)
        return self._assemble(
            motion_key(f"reset after {what}"), f"reset after {what}",
            f"propcomm reset after {after_key}: puts the box back on the table where it "
            f"started, opens the hands and retreats to the pose every plan starts from "
            f"(where propcomm_approach ends); no joint faster than {SAFE_SPEED} rad/s.",
            [(reset, Part(reset.motion, 1, part.hold_out, "none", False, 0.0,
                          float(reset.duration_s)))])

    def every_element(self) -> list[RobotMotion]:
        """Return the approach, every element at every repetition count, resets and regrasps."""
        out = [self.approach()]
        for m in self.catalogue.motions:
            for r in range(1, m.max_repetitions + 1):
                out.append(self.element(m.name, r))
                if m.stage == "transport":
                    hold = m.hold_in[0]
                    ex = self.executor.run_motion(m, r, hold)
                    part = Part(m.name, r, hold, m.leaves(hold), False, 0.0,
                                float(ex.duration_s))
                    try:
                        out.append(self._reset(out[-1].key, ex, part))
                    except MotionPlanningError as exc:
                        self.no_reset[out[-1].key] = str(exc)
        out += [self.transition(t.from_hold, t.to_hold) for t in self.catalogue.transitions]
        return out

    # -- how ------------------------------------------------------------------------------

    def robot_positions(self, q: np.ndarray) -> np.ndarray:
        """Return simulator configurations (one per row) as every drivable joint's position."""
        from sim.kinematics import INDEX

        cols = []
        for name in robot_joints():
            if name.startswith("hand_"):
                side, actuator = name.split("_")[1:3]
                cols.append(q[:, INDEX[f"hand_{side}"]] * HEY5_CLOSED[actuator])
            else:
                cols.append(q[:, INDEX[name]])
        return np.column_stack(cols)

    def _assemble(self, key: str, title: str, description: str,
                  pieces: list[tuple[Execution, Part]],
                  plan: dict[str, Any] | None = None) -> RobotMotion:
        """Join executed pieces end to end, map them onto the robot's joints and check them."""
        times, rows, boxes = self._join(key, pieces)
        check_grips(key, pieces)
        full = self.robot_positions(rows)
        names = robot_joints()
        cols = [names.index(n) for n in self.joints]
        clamped = self._clamp(key, full, times, cols)
        if clamped:
            description += (" Held at a soft limit the simulation overshot: " + ", ".join(
                f"{n} (by {v:.2g})" for n, v in clamped.items()) + ".")
        motion = RobotMotion(key, title, description, self.joints, times, full[:, cols],
                             tuple(p for _, p in pieces), plan, clamped, self.model_hash,
                             boxes)
        check_limits(motion, self.limits)
        return motion

    @staticmethod
    def _join(key: str, pieces: list[tuple[Execution, Part]]
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return the pieces' times, configurations and box poses end to end."""
        from sim.kinematics import pose_to_xyzq

        times: list[np.ndarray] = []
        rows: list[np.ndarray] = []
        boxes: list[np.ndarray] = []
        offset = 0.0
        for i, (ex, part) in enumerate(pieces):
            traj = ex.trajectory
            t, q = np.asarray(traj.times, float), np.asarray(traj.positions, float)
            box = np.array([np.concatenate(pose_to_xyzq(tf)) for tf in ex.object_poses])
            if rows:
                gap = float(np.abs(q[0] - rows[-1][-1]).max())
                if gap > JOIN_TOLERANCE:
                    raise MotionExportError(
                        f"{key}: piece {i} ({part.motion}) starts {gap:.3g} away from where "
                        f"the piece before ended; the robot would jump")
                t, q, box = t[1:], q[1:], box[1:]
            times.append(t + offset)
            rows.append(q)
            boxes.append(box)
            offset += float(ex.duration_s)
        all_t = np.concatenate(times)
        keep = np.concatenate([[True], np.diff(all_t) > 1e-9])
        return all_t[keep], np.concatenate(rows)[keep], np.concatenate(boxes)[keep]

    def _clamp(self, key: str, full: np.ndarray, times: np.ndarray,
               cols: list[int]) -> dict[str, float]:
        """Hold exported joints inside their soft limits where the simulation overshot slightly."""
        names, out = robot_joints(), {}
        for j in cols:
            lim, x = self.limits[names[j]], full[:, j]
            over = np.maximum(lim.soft_lower - x, x - lim.soft_upper)
            worst = int(np.argmax(over))
            if over[worst] > CLAMP_TOLERANCE:
                raise MotionExportError(
                    f"{key}: {names[j]} at {x[worst]:.4f} leaves the model's soft limits "
                    f"[{lim.soft_lower:.4f}, {lim.soft_upper:.4f}] at {times[worst]:.2f} s")
            if over[worst] > 0:
                # Clipping to a constant bound never makes a step longer: velocities hold.
                full[:, j] = np.clip(x, lim.soft_lower, lim.soft_upper)
                out[names[j]] = round(float(over[worst]), 5)
        return out


def check_grips(key: str, pieces: list[tuple[Execution, Part]]) -> None:
    """Fail, naming motion, hand and time, where a carried box moves before its grip closed."""
    from sim.kinematics import INDEX

    offset = 0.0
    for ex, part in pieces:
        traj = ex.trajectory
        box = ex.object_poses[:, :3, 3]
        moved = np.linalg.norm(np.diff(box, axis=0), axis=1) > BOX_STILL_M
        for i in np.flatnonzero(moved) + 1:
            for side, closure in (ex.carried_by[i] if ex.carried_by else {}).items():
                now = float(traj.positions[i, INDEX[f"hand_{side}"]])
                if now < closure - GRIP_SLACK:
                    raise MotionExportError(
                        f"{key}: in {part.motion!r} the box moves at "
                        f"{offset + float(traj.times[i]):.2f} s while the {side} hand carrying "
                        f"it is {now:.0%} closed, short of its grip ({closure:.0%})")
        offset += float(ex.duration_s)


def check_limits(motion: RobotMotion, limits: dict[str, JointLimit]) -> None:
    """Fail, naming the joint and time, where a motion leaves the soft limits or a speed."""
    vel = np.abs(np.diff(motion.positions, axis=0)) / np.diff(motion.times)[:, None] if len(
        motion.times) > 1 else np.zeros((0, len(motion.joints)))
    for j, name in enumerate(motion.joints):
        lim, x = limits[name], motion.positions[:, j]
        bad = np.flatnonzero((x < lim.soft_lower - POSITION_SLACK)
                             | (x > lim.soft_upper + POSITION_SLACK))
        if bad.size:
            i = int(bad[0])
            raise MotionExportError(
                f"{motion.key}: {name} at {x[i]:.4f} leaves the model's soft limits "
                f"[{lim.soft_lower:.4f}, {lim.soft_upper:.4f}] at {motion.times[i]:.2f} s")
        fast = np.flatnonzero(vel[:, j] > lim.velocity * (1 + VELOCITY_SLACK))
        if fast.size:
            i = int(fast[0])
            raise MotionExportError(
                f"{motion.key}: {name} moves at {vel[i, j]:.3f}, over the model's "
                f"{lim.velocity} limit, at {motion.times[i]:.2f} s")


# -- writers --------------------------------------------------------------------------------


def _num(value: float) -> str:
    """Return a fixed-point number (always with a decimal point: ROS reads it as a double)."""
    text = f"{value:.{DECIMALS}f}"
    return "0." + "0" * DECIMALS if text.lstrip("-") == "0." + "0" * DECIMALS else text


def _clamped(motion: RobotMotion, idx: np.ndarray,
             limits: dict[str, JointLimit] | None) -> np.ndarray:
    """Return the kept samples rounded as written, never past a soft limit after rounding."""
    pos = np.round(motion.positions[idx], DECIMALS)
    if limits:
        unit = 10.0 ** -DECIMALS
        # The nearest written values inside each soft range: rounding must not step out.
        lo = np.array([math.ceil(round(limits[n].soft_lower / unit, 3)) * unit
                       for n in motion.joints])
        hi = np.array([math.floor(round(limits[n].soft_upper / unit, 3)) * unit
                       for n in motion.joints])
        pos = np.round(np.clip(pos, lo, hi), DECIMALS)
    return pos


def play_motion2_yaml(motions: Sequence[RobotMotion], rate_hz: float | None = DEFAULT_RATE_HZ,
                      limits: dict[str, JointLimit] | None = None) -> str:
    """Return PAL play_motion2 parameters holding the motions (positions row-major)."""
    keys = [m.key for m in motions]
    if len(set(keys)) != len(keys):
        raise MotionExportError("two motions share a key: " + ", ".join(
            sorted({k for k in keys if keys.count(k) > 1})))
    out = [
        "# play_motion2 motions exported by propcomm from the simulated TIAGo++.",
        "# Each motion's first point (time 0) is its start pose: play_motion2 first",
        "# approaches it at approach_velocity, then plays the rest on the motion's own clock,",
        "# whose last time is the simulator's execution time.",
        "/play_motion2:",
        "  ros__parameters:",
        "    motions:",
    ]
    for m in motions:
        idx = m.sample_indices(rate_hz)
        pos = _clamped(m, idx, limits)
        rows = [", ".join(_num(v) for v in row) for row in pos]
        pad = " " * 20
        out += [f"      {m.key}:",
                f"        joints: [{', '.join(m.joints)}]",
                "        positions: [" + (",\n" + pad).join(rows) + "]",
                "        times_from_start: [" + ", ".join(_num(t) for t in m.times[idx]) + "]",
                "        meta:",
                f"          name: {json.dumps(m.title)}",
                "          usage: \"propcomm\"",
                f"          description: {json.dumps(m.description)}"]
    return "\n".join(out) + "\n"


def motion_csv(motion: RobotMotion, rate_hz: float | None = None,
               limits: dict[str, JointLimit] | None = None) -> str:
    """Return the motion as CSV: time in seconds, then one column per joint."""
    idx = motion.sample_indices(rate_hz)
    pos = _clamped(motion, idx, limits)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["time_s", *motion.joints])
    for t, row in zip(motion.times[idx], pos, strict=True):
        w.writerow([_num(float(t)), *(_num(float(v)) for v in row)])
    return buf.getvalue()


def _qos(durability: int) -> str:
    """Return rosbag2's offered_qos_profiles YAML: reliable, keep last, the given durability.

    Durability 2 is volatile, 1 transient local (a late subscriber still gets the message).
    """
    forever = "    sec: 2147483647\n    nsec: 4294967295\n"
    return ("- history: 1\n  depth: 10\n  reliability: 1\n"
            f"  durability: {durability}\n  deadline:\n{forever}  lifespan:\n{forever}"
            f"  liveliness: 1\n  liveliness_lease_duration:\n{forever}"
            "  avoid_ros_namespace_conventions: false\n")


def _stamp(ns: int) -> dict[str, int]:
    """Return a builtin_interfaces/Time for nanoseconds since the Unix epoch."""
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


def motion_mcap(motion: RobotMotion) -> bytes:
    """Return a ROS 2 MCAP: joint states, the box's pose and TF at every sample, the plan.

    Time 0 of the motion is STAMP_EPOCH_NS (2025-01-01T00:00:00Z), so stamps read as dates
    rather than as 1970; every channel carries the QoS rosbag2 would record.
    """
    from mcap.writer import Writer
    from mcap_ros2._dynamic import serialize_dynamic

    buf = io.BytesIO()
    writer = Writer(buf)
    writer.start(profile="ros2", library="propcomm export motion")
    volatile = {"offered_qos_profiles": _qos(2)}
    channels, encoders = {}, {}
    for topic, (kind, msgdef) in MCAP_TOPICS.items():
        schema = writer.register_schema(kind, "ros2msg", msgdef.encode())
        channels[topic] = writer.register_channel(topic, "cdr", schema, volatile)
        encoders[topic] = serialize_dynamic(kind, msgdef)[kind]
    plan_schema = writer.register_schema("propcomm.motion", "jsonschema", json.dumps(
        {"type": "object", "title": "propcomm exported motion"}).encode())
    plan_channel = writer.register_channel(PLAN_TOPIC, "json", plan_schema,
                                           {"offered_qos_profiles": _qos(1)})
    writer.add_message(plan_channel, STAMP_EPOCH_NS, json.dumps(motion.summary()).encode(),
                       STAMP_EPOCH_NS)
    vel = motion.velocities()
    for i, t in enumerate(motion.times):
        ns = STAMP_EPOCH_NS + int(round(float(t) * 1e9))
        for topic, msg in _messages(motion, vel, i, ns).items():
            writer.add_message(channels[topic], ns, encoders[topic](msg), ns, sequence=i)
    writer.add_metadata("propcomm", {"key": motion.key, "name": motion.title,
                                     "duration_s": repr(motion.duration_s),
                                     "model_hash": motion.model_hash,
                                     "stamp_epoch": STAMP_EPOCH})
    writer.finish()
    return buf.getvalue()


def _messages(motion: RobotMotion, vel: np.ndarray, i: int, ns: int) -> dict[str, Any]:
    """Return sample i's messages by topic: joint states, and the box's pose and TF."""
    header = {"stamp": _stamp(ns), "frame_id": ""}
    out: dict[str, Any] = {JOINT_STATES_TOPIC: {
        "header": header, "name": list(motion.joints),
        "position": motion.positions[i].tolist(), "velocity": vel[i].tolist(), "effort": []}}
    if motion.box is not None:
        x, y, z, qx, qy, qz, qw = (float(v) for v in motion.box[i])
        frame = {"stamp": _stamp(ns), "frame_id": BASE_FRAME}
        rotation = {"x": qx, "y": qy, "z": qz, "w": qw}
        out[BOX_POSE_TOPIC] = {"header": frame, "pose": {
            "position": {"x": x, "y": y, "z": z}, "orientation": rotation}}
        out[TF_TOPIC] = {"transforms": [{"header": frame, "child_frame_id": BOX_FRAME,
                                         "transform": {"translation": {"x": x, "y": y, "z": z},
                                                       "rotation": rotation}}]}
    return out


def write_motions(motions: Sequence[RobotMotion], fmt: str, output: Path,
                  rate_hz: float | None = None,
                  limits: dict[str, JointLimit] | None = None) -> list[Path]:
    """Write motions in a format: one YAML file, or one MCAP/CSV per motion into a folder.

    A single motion in MCAP or CSV goes to `output` itself; several go into the folder
    `output`, one `<key>.<format>` each.
    """
    if fmt not in FORMATS:
        raise MotionExportError(f"unknown format {fmt!r}." + did_you_mean(fmt, FORMATS))
    check_rate(rate_hz)
    if not motions:
        raise MotionExportError("nothing to export")
    one_file = fmt == "play_motion2" or len(motions) == 1
    if one_file and output.is_dir():
        raise MotionExportError(f"{output} is a folder; give a file name to write")
    if fmt == "play_motion2":
        text = play_motion2_yaml(motions, rate_hz if rate_hz else DEFAULT_RATE_HZ, limits)
        return [atomic_write_text(output, text)]
    # Everything is rendered before anything is written, so a failure leaves no file.
    files: list[tuple[Path, bytes]] = []
    for m in motions:
        data = motion_mcap(m) if fmt == "mcap" else motion_csv(m, rate_hz, limits).encode()
        target = output if len(motions) == 1 else output / f"{m.key}.{fmt}"
        files.append((target, data))
    if len(motions) > 1 and output.exists() and not output.is_dir():
        raise MotionExportError(f"{output} is a file; several motions need a folder")
    return [atomic_write_bytes(path, data) for path, data in files]


def open_exporter(joints: Sequence[str] | None = None) -> tuple[MotionExporter, Any]:
    """Return an exporter over a fresh simulator client, and the client to close."""
    limits = urdf_limits()
    # Checked before the simulator starts, so a typo costs nothing.
    check_joints(list(joints) if joints else robot_joints(), limits)
    from planner.catalogue import load_catalogue
    from planner.common.instance import instance_dir
    from sim.execute import Executor
    from sim.kinematics import Kinematics
    from sim.measure import model_hash
    from sim.motions import load_motion_data

    catalogue = load_catalogue()
    kin = Kinematics.create(instance_dir() / "cache" / "models")
    executor = Executor(kin, load_motion_data(), catalogue)
    return MotionExporter(executor, catalogue, joints, limits, model_hash()), kin


def moveit_scene(scene: Scene | None = None, name: str = "propcomm") -> str:
    """Return the table and the box (at its start pose) in MoveIt's .scene text format.

    Poses are in the planning frame, the robot's base_footprint: the simulator's robot
    stands at the scene's base_xyz, so every pose is taken relative to it. The format is
    MoveIt's newer one (object pose, shapes with their own poses, subframes), which
    PlanningScene::loadGeometryFromStream reads in ROS 1 and ROS 2.
    """
    from sim.scene import load_scene

    scene = scene or load_scene()
    base = np.asarray(scene.data["robot"]["base_xyz"], float)
    t = scene.data["table"]
    (cx, cy), (sx, sy) = t["center_xy"], t["size"]
    top = float(t["top_thickness"])
    table = [("box", (sx, sy, top), (0.0, 0.0, 0.0), t["rgba"])]
    legs = float(t["height"]) - top
    for dx in (-1, 1):
        for dy in (-1, 1):
            table.append(("box", (0.05, 0.05, legs), (dx * (sx / 2 - 0.05),
                                                       dy * (sy / 2 - 0.05), -(top + legs) / 2),
                          t.get("leg_rgba", t["rgba"])))
    objects = [("table", np.array([cx, cy, float(t["height"]) - top / 2]) - base, table),
               ("box", scene.object_xyz("initial") - base,
                [("box", tuple(scene.object_size), (0.0, 0.0, 0.0),
                  scene.data["object"]["rgba"])])]
    lines = [name]
    for object_id, xyz, shapes in objects:
        lines += [f"* {object_id}", _xyz(xyz), "0 0 0 1", str(len(shapes))]
        for kind, size, offset, rgba in shapes:
            lines += [kind, _xyz(size), _xyz(offset), "0 0 0 1",
                      " ".join(f"{float(c):g}" for c in rgba)]
        lines.append("0")
    return "\n".join([*lines, "."]) + "\n"


def _xyz(values: Sequence[float] | np.ndarray) -> str:
    """Return three numbers separated by spaces, as the .scene format writes them."""
    return " ".join(f"{float(v):.6g}" for v in values)
