"""Export simulated joint trajectories for a real TIAGo++: play_motion2 YAML, MCAP and CSV.

The simulator plans every motion on the reduced model (sim/models/README.md), whose
configuration is the torso, the head, both 7-DoF arms and one closure value (0..1) per
Hey5 hand. A real TIAGo++ takes the same torso, head and arm joints, and drives each Hey5
hand through three actuated joints (thumb, index, and middle-ring-little), so the export
maps a hand's closure onto those: 0 is the open hand, 1 each actuator's upper limit in the
description (the fully closed hand). The real actuators are slower than the simulated
closure, so hand joints follow it as fast as the description's velocity limits allow,
arriving at the final value exactly; how far they trail is reported as `hand_lag_s`.
"""

from __future__ import annotations

import csv
import io
import json
import math
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from planner.catalogue import Catalogue
from planner.common.files import atomic_write_bytes, atomic_write_text, did_you_mean
from planner.common.method import PROPERTIES
from sim.robot import ARMS

if TYPE_CHECKING:
    from planner.plan import Plan
    from sim.execute import Execution, Executor

FORMATS = ("play_motion2", "mcap", "csv")
#: Points per second in a play_motion2 motion (the controller interpolates between them).
DEFAULT_RATE_HZ = 10.0
#: The Hey5 hand's actuated joints, as the description names them (hand_<side>_<x>_joint).
HAND_ACTUATORS = ("thumb", "index", "mrl")
#: Decimal places of positions and times in YAML and CSV (a micro-radian, a microsecond).
DECIMALS = 6
#: The simulator's arm tracking may overshoot a joint limit by this much (rad or m); the
#: export holds such a joint at its limit and reports it, and refuses a larger overshoot.
CLAMP_TOLERANCE = 0.01
#: A written position may overshoot a limit by this much (round-off) ...
POSITION_SLACK = 1e-6
#: ... and a velocity by this share.
VELOCITY_SLACK = 1e-6
#: Consecutive segments must meet within this distance (rad or m), or the robot would jump.
JOIN_TOLERANCE = 1e-6
#: Key prefix of every exported motion, so they stand apart from the robot's own motions.
KEY_PREFIX = "propcomm_"
#: ROS 2 message definition of sensor_msgs/msg/JointState with its dependencies.
JOINT_STATE_MSGDEF = """\
std_msgs/Header header
string[] name
float64[] position
float64[] velocity
float64[] effort
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""
JOINT_STATES_TOPIC = "/joint_states"
PLAN_TOPIC = "/propcomm/plan"


class MotionExportError(ValueError):
    """A motion cannot be exported (bad input or a motion the robot could not follow)."""


@dataclass(frozen=True)
class JointLimit:
    """One joint's limits from the robot description."""

    lower: float
    upper: float
    velocity: float


def description_path() -> Path:
    """Return the TIAGo++ description (URDF) that example-robot-data installs."""
    from sim.robot import SOURCE_URDF, _find_robots_dir

    return _find_robots_dir() / SOURCE_URDF


def urdf_limits(path: Path | None = None) -> dict[str, JointLimit]:
    """Return every revolute and prismatic joint's limits as the description states them."""
    root = ET.parse(path or description_path()).getroot()
    out = {}
    for joint in root.findall("joint"):
        limit = joint.find("limit")
        if joint.get("type") in ("revolute", "prismatic") and limit is not None:
            out[str(joint.get("name"))] = JointLimit(
                float(limit.get("lower", "0")), float(limit.get("upper", "0")),
                float(limit.get("velocity", "0")))
    return out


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
    #: How far (s) the hand actuators trail the simulated closure at worst.
    hand_lag_s: float = 0.0
    #: Joints held at a limit the simulation overshot, and by how much at most.
    clamped: dict[str, float] = field(default_factory=dict)
    #: Hand joints the motion is too short to bring to the simulated end, and by how much.
    hand_short: dict[str, float] = field(default_factory=dict)
    model_hash: str = field(default="")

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
                "hand_lag_s": self.hand_lag_s, "clamped": self.clamped,
                "hand_short": self.hand_short,
                "model_hash": self.model_hash}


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


def _slew(target: np.ndarray, times: np.ndarray, rate: float) -> np.ndarray:
    """Follow target at most `rate` per second, reaching its last value at the last time.

    Besides the rate limit, each value stays within reach of the final one, so the end is
    exact; both bounds move at `rate`, so clamping to them keeps the rate limit. Where the
    final value is out of reach from the first, the end is left where the rate allows.
    """
    out = np.empty_like(target)
    out[0] = target[0]
    end, last = target[-1], times[-1]
    pin = abs(end - target[0]) <= rate * (last - times[0])
    for i in range(1, len(target)):
        step = rate * (times[i] - times[i - 1])
        y = min(max(target[i], out[i - 1] - step), out[i - 1] + step)
        if pin:
            left = rate * (last - times[i])
            y = min(max(y, end - left), end + left)
        out[i] = y
    return out


class MotionExporter:
    """Turns executed motions into named-joint trajectories for the real robot."""

    def __init__(self, executor: Executor, catalogue: Catalogue,
                 joints: Sequence[str] | None = None,
                 limits: dict[str, JointLimit] | None = None, model_hash: str = "") -> None:
        self.executor, self.catalogue = executor, catalogue
        self.limits = limits or urdf_limits()
        self.joints = check_joints(list(joints) if joints else robot_joints(), self.limits)
        self.model_hash = model_hash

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
        from sim.clips import CompositionError, plan_segments

        try:
            specs = plan_segments(self.catalogue, plan)
        except CompositionError as exc:
            raise MotionExportError(str(exc)) from None
        pieces, start = [], 0.0
        names = []
        for spec in specs:
            if spec.transition:
                t = next(t for t in self.catalogue.transitions if t.id == spec.motion)
                ex = self.executor.run_transition(t.from_hold, t.to_hold)
                name = t.id
            else:
                ex = self.executor.run_motion(spec.motion, spec.repetitions, spec.hold_in)
                name = self.catalogue.motion(spec.motion).name
                names.append(name + (f" x{spec.repetitions}" if spec.repetitions > 1 else ""))
            pieces.append((ex, Part(name, spec.repetitions, spec.hold_in, spec.hold_out,
                                    spec.transition, start, float(ex.duration_s))))
            start += float(ex.duration_s)
        ratio = f"{plan.time_ratio:g}"
        return self._assemble(
            motion_key(f"{plan.property} ratio {ratio}"),
            f"{plan.property} at time ratio {ratio}",
            f"propcomm plan communicating {plan.property!r} at time ratio {ratio}: "
            f"{', '.join(names)}. Starts in hold {specs[0].hold_in!r} (the first point).",
            pieces, plan=plan.to_dict())

    def every_element(self) -> list[RobotMotion]:
        """Return every catalogue motion at every repetition count, then every regrasp."""
        out = [self.element(m.name, r) for m in self.catalogue.motions
               for r in range(1, m.max_repetitions + 1)]
        out += [self.transition(t.from_hold, t.to_hold) for t in self.catalogue.transitions]
        return out

    # -- how ------------------------------------------------------------------------------

    def robot_positions(self, q: np.ndarray) -> np.ndarray:
        """Return simulator configurations (one per row) as every drivable joint's position."""
        from sim.kinematics import INDEX

        cols = []
        for name in robot_joints():
            if name.startswith("hand_"):
                side = name.split("_")[1]
                cols.append(q[:, INDEX[f"hand_{side}"]] * self.limits[name].upper)
            else:
                cols.append(q[:, INDEX[name]])
        return np.column_stack(cols)

    def _assemble(self, key: str, title: str, description: str,
                  pieces: list[tuple[Execution, Part]],
                  plan: dict[str, Any] | None = None) -> RobotMotion:
        """Join executed pieces end to end, map them onto the robot's joints and check them."""
        times: list[np.ndarray] = []
        rows: list[np.ndarray] = []
        offset = 0.0
        for i, (ex, part) in enumerate(pieces):
            traj = ex.trajectory
            t, q = np.asarray(traj.times, float), np.asarray(traj.positions, float)
            if rows:
                gap = float(np.abs(q[0] - rows[-1][-1]).max())
                if gap > JOIN_TOLERANCE:
                    raise MotionExportError(
                        f"{key}: piece {i} ({part.motion}) starts {gap:.3g} away from where "
                        f"the piece before ended; the robot would jump")
                t, q = t[1:], q[1:]
            times.append(t + offset)
            rows.append(q)
            offset += float(ex.duration_s)
        all_t = np.concatenate(times)
        keep = np.concatenate([[True], np.diff(all_t) > 1e-9])
        all_t = all_t[keep]
        full = self.robot_positions(np.concatenate(rows)[keep])
        lag, short = 0.0, {}
        for j, name in enumerate(robot_joints()):
            if name.startswith("hand_") and name in self.joints:
                rate = self.limits[name].velocity
                target = full[:, j].copy()
                full[:, j] = _slew(target, all_t, rate)
                lag = max(lag, float(np.abs(full[:, j] - target).max()) / rate)
                if abs(full[-1, j] - target[-1]) > 1e-9:
                    short[name] = round(float(abs(full[-1, j] - target[-1])), 4)
        names = robot_joints()
        cols = [names.index(n) for n in self.joints]
        clamped = self._clamp(key, full, all_t, cols)
        if clamped:
            description += (" Held at a joint limit the simulation overshot: " + ", ".join(
                f"{n} (by {v:.2g})" for n, v in clamped.items()) + ".")
        lag = round(lag, 2)
        if lag:
            description += (f" The Hey5 actuators are slower than the simulated hand: "
                            f"fingers trail it by up to {lag:.2f} s.")
        if short:
            description += (" Too short for the hand to get there: " + ", ".join(
                f"{n} ends {v:.2f} rad short" for n, v in short.items())
                + " (play_motion2's approach to the next motion closes the gap).")
        motion = RobotMotion(key, title, description, self.joints, all_t, full[:, cols],
                             tuple(p for _, p in pieces), plan, lag, clamped, short,
                             self.model_hash)
        check_limits(motion, self.limits)
        return motion

    def _clamp(self, key: str, full: np.ndarray, times: np.ndarray,
               cols: list[int]) -> dict[str, float]:
        """Hold exported joints inside their limits where the simulation overshot slightly."""
        names, out = robot_joints(), {}
        for j in cols:
            lim, x = self.limits[names[j]], full[:, j]
            over = np.maximum(lim.lower - x, x - lim.upper)
            worst = int(np.argmax(over))
            if over[worst] > CLAMP_TOLERANCE:
                raise MotionExportError(
                    f"{key}: {names[j]} at {x[worst]:.4f} leaves the model's limits "
                    f"[{lim.lower:.4f}, {lim.upper:.4f}] at {times[worst]:.2f} s")
            if over[worst] > 0:
                # Clipping to a constant bound never makes a step longer: velocities hold.
                full[:, j] = np.clip(x, lim.lower, lim.upper)
                out[names[j]] = round(float(over[worst]), 5)
        return out


def check_limits(motion: RobotMotion, limits: dict[str, JointLimit]) -> None:
    """Fail, naming the joint and time, where a motion leaves the description's limits."""
    vel = np.abs(np.diff(motion.positions, axis=0)) / np.diff(motion.times)[:, None] if len(
        motion.times) > 1 else np.zeros((0, len(motion.joints)))
    for j, name in enumerate(motion.joints):
        lim, x = limits[name], motion.positions[:, j]
        bad = np.flatnonzero((x < lim.lower - POSITION_SLACK) | (x > lim.upper + POSITION_SLACK))
        if bad.size:
            i = int(bad[0])
            raise MotionExportError(
                f"{motion.key}: {name} at {x[i]:.4f} leaves the model's limits "
                f"[{lim.lower:.4f}, {lim.upper:.4f}] at {motion.times[i]:.2f} s")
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
    """Return the kept samples, rounded as written and held inside the limits."""
    pos = np.round(motion.positions[idx], DECIMALS)
    if limits:
        lo = np.array([limits[n].lower for n in motion.joints])
        hi = np.array([limits[n].upper for n in motion.joints])
        # Rounding to the written precision must not step over a limit.
        pos = np.clip(pos, lo, hi)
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


def motion_mcap(motion: RobotMotion) -> bytes:
    """Return a ROS 2 MCAP: JointState on /joint_states at every sample, the plan as JSON."""
    from mcap.writer import Writer
    from mcap_ros2._dynamic import serialize_dynamic

    buf = io.BytesIO()
    writer = Writer(buf)
    writer.start(profile="ros2", library="propcomm export motion")
    schema = writer.register_schema("sensor_msgs/msg/JointState", "ros2msg",
                                    JOINT_STATE_MSGDEF.encode())
    states = writer.register_channel(JOINT_STATES_TOPIC, "cdr", schema)
    encode = serialize_dynamic("sensor_msgs/msg/JointState", JOINT_STATE_MSGDEF)[
        "sensor_msgs/msg/JointState"]
    plan_schema = writer.register_schema("propcomm.motion", "jsonschema", json.dumps(
        {"type": "object", "title": "propcomm exported motion"}).encode())
    plan_channel = writer.register_channel(PLAN_TOPIC, "json", plan_schema)
    writer.add_message(plan_channel, 0, json.dumps(motion.summary()).encode(), 0)
    vel = motion.velocities()
    names = list(motion.joints)
    for i, t in enumerate(motion.times):
        ns = int(round(float(t) * 1e9))
        msg = {"header": {"stamp": {"sec": ns // 1_000_000_000,
                                    "nanosec": ns % 1_000_000_000}, "frame_id": ""},
               "name": names, "position": motion.positions[i].tolist(),
               "velocity": vel[i].tolist(), "effort": []}
        writer.add_message(states, ns, encode(msg), ns, sequence=i)
    writer.add_metadata("propcomm", {"key": motion.key, "name": motion.title,
                                     "duration_s": repr(motion.duration_s),
                                     "model_hash": motion.model_hash})
    writer.finish()
    return buf.getvalue()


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
