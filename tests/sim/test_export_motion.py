"""Motions exported for the real TIAGo++: limits, timings, play_motion2 YAML, MCAP, CSV."""

from __future__ import annotations

import csv
import io
import json
import math
import xml.etree.ElementTree as ET
from importlib.metadata import distribution
from pathlib import Path

import numpy as np
import pytest
import yaml
from click.testing import CliRunner
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from planner.catalogue import Motion, load_catalogue
from planner.common.method import DEFAULT_RATIOS, PROPERTIES
from planner.generator import plan_sequence
from planner.plan import TRANSITION, Plan
from planner.timings import load_timings
from sim.execute import Executor
from sim.execution import Execution
from sim.export_motion import (
    DECIMALS,
    MotionExporter,
    MotionExportError,
    RobotMotion,
    check_limits,
    motion_csv,
    motion_mcap,
    play_motion2_yaml,
    robot_joints,
    urdf_limits,
)

#: Timings are stored to four decimals, so a duration matches its timing within half of one.
TIMING_PRECISION = 0.5e-4
#: Written values are rounded to DECIMALS places.
WRITTEN = 0.5 * 10.0 ** -DECIMALS


def _urdf() -> dict[str, tuple[float, float, float]]:
    """Return (lower, upper, velocity) per joint, read here from example-robot-data's file."""
    dist = distribution("example-robot-data")
    path = next(f for f in dist.files or () if str(f).endswith(
        "tiago_description/robots/tiago_dual.urdf"))
    root = ET.parse(Path(str(dist.locate_file(path)))).getroot()
    out = {}
    for joint in root.findall("joint"):
        lim = joint.find("limit")
        if lim is not None and joint.get("type") in ("revolute", "prismatic"):
            out[str(joint.get("name"))] = (float(lim.get("lower", 0)), float(lim.get("upper", 0)),
                                           float(lim.get("velocity", 0)))
    return out


URDF = _urdf()


@pytest.fixture(scope="module")
def exporter(executor: Executor) -> MotionExporter:
    """Return an exporter over the session's simulator."""
    return MotionExporter(executor, load_catalogue())


@pytest.fixture(scope="module")
def element(exporter: MotionExporter) -> RobotMotion:
    """Return one repeatable element at two repetitions."""
    return exporter.element("fan", 2)


@pytest.fixture(scope="module")
def plan() -> Plan:
    """Return the shortest plan for hot (a two-handed grasp from the middle, then a move)."""
    return plan_sequence("hot", 1.0)


@pytest.fixture(scope="module")
def plan_motion(exporter: MotionExporter, plan: Plan) -> RobotMotion:
    """Return the plan exported as one motion."""
    return exporter.plan(plan)


def _motions(text: str) -> dict[str, dict]:
    """Return the motions of play_motion2 YAML."""
    return yaml.safe_load(text)["/play_motion2"]["ros__parameters"]["motions"]


def _assert_within_limits(joints: list[str], times: np.ndarray, pos: np.ndarray,
                          slack: float = 0.0) -> None:
    """Assert every position, and every velocity between points, is within the URDF's."""
    vel = np.abs(np.diff(pos, axis=0)) / np.diff(times)[:, None]
    for j, name in enumerate(joints):
        lower, upper, velocity = URDF[name]
        assert pos[:, j].min() >= lower - slack, name
        assert pos[:, j].max() <= upper + slack, name
        # Rounding both ends of a step, in position and in time, can add 2 * slack to each.
        step = np.diff(times)
        assert (vel[:, j] <= velocity * (step + 2 * slack) / step + 2 * slack / step
                + 1e-9).all(), name


def test_joints_are_the_models_drivable_joints() -> None:
    joints = robot_joints()
    assert len(joints) == len(set(joints)) == 23
    assert all(name in URDF for name in joints)
    assert {"torso_lift_joint", "head_1_joint", "arm_right_7_joint",
            "hand_left_thumb_joint", "hand_right_mrl_joint"} <= set(joints)
    lim = urdf_limits()["arm_left_4_joint"]
    assert (lim.lower, lim.upper, lim.velocity) == pytest.approx(URDF["arm_left_4_joint"])


def test_yaml_has_the_play_motion2_structure(element: RobotMotion,
                                             plan_motion: RobotMotion) -> None:
    motions = _motions(play_motion2_yaml([element, plan_motion]))
    assert set(motions) == {element.key, plan_motion.key}
    for key, m in motions.items():
        assert key.replace("_", "").isalnum() and key == key.lower()
        joints, positions, times = m["joints"], m["positions"], m["times_from_start"]
        assert all(isinstance(j, str) and j in URDF for j in joints)
        # play_motion2 takes only double arrays: every value must be read as a float.
        assert all(type(v) is float for v in positions + times)
        assert len(positions) == len(times) * len(joints)
        assert times[0] == 0.0 and all(b > a for a, b in zip(times, times[1:], strict=False))
        assert set(m["meta"]) == {"name", "usage", "description"}
        assert all(isinstance(v, str) and v for v in m["meta"].values())


def test_yaml_is_subsampled_and_keeps_the_exact_end(element: RobotMotion) -> None:
    m = _motions(play_motion2_yaml([element], rate_hz=10.0))[element.key]
    times = np.array(m["times_from_start"])
    steps = np.diff(times)
    # Points every 0.1 s; the last one is dropped when it would come within 0.05 s of the end.
    assert steps[:-1] == pytest.approx(0.1, abs=1e-5)
    assert 0.05 - 1e-5 <= steps[-1] <= 0.15 + 1e-5
    assert times[-1] == pytest.approx(element.duration_s, abs=WRITTEN)
    # The last row is the last simulated configuration.
    last = np.array(m["positions"][-len(m["joints"]):])
    assert last == pytest.approx(element.positions[-1], abs=WRITTEN)


def test_every_exported_position_and_velocity_is_within_the_urdf(
        element: RobotMotion, plan_motion: RobotMotion) -> None:
    for motion in (element, plan_motion):
        _assert_within_limits(list(motion.joints), motion.times, motion.positions)
        m = _motions(play_motion2_yaml([motion]))[motion.key]
        pos = np.array(m["positions"]).reshape(len(m["times_from_start"]), -1)
        _assert_within_limits(m["joints"], np.array(m["times_from_start"]), pos, WRITTEN)
        vel = motion.velocities()
        for j, name in enumerate(motion.joints):
            assert np.abs(vel[:, j]).max() <= URDF[name][2] + 1e-9, name


def test_hands_open_and_close_through_the_hey5_actuators(executor: Executor,
                                                         plan_motion: RobotMotion) -> None:
    from sim.robot import HEY5_CLOSED

    # Pieces join at a shared sample, written once.
    closure = np.concatenate([
        executor.run_motion(p.motion, p.repetitions, p.hold_in).trajectory.positions[
            int(k > 0):, -2:] for k, p in enumerate(plan_motion.parts)])
    for s, side in enumerate(("left", "right")):
        for actuator in ("thumb", "index", "mrl"):
            name = f"hand_{side}_{actuator}_joint"
            x = plan_motion.positions[:, plan_motion.joints.index(name)]
            closed = HEY5_CLOSED[actuator]
            # Closure 1 is PAL's own close value, short of the actuator's upper limit; the
            # export writes the simulated hand as it is, since it already keeps the Hey5 pace.
            assert closed < URDF[name][1]
            assert x == pytest.approx(closure[:, s] * closed)


def test_durations_equal_the_measured_timings(element: RobotMotion, plan: Plan,
                                              plan_motion: RobotMotion) -> None:
    timings = load_timings()
    assert element.duration_s == pytest.approx(timings.duration("fan", 2), abs=TIMING_PRECISION)
    assert [p.motion for p in plan_motion.parts if not p.transition] == [
        e.element for e in plan.elements if e.stage != TRANSITION]
    expected = [timings.transitions[(p.hold_in, p.hold_out)] if p.transition
                else timings.duration(p.motion, p.repetitions) for p in plan_motion.parts]
    for part, seconds in zip(plan_motion.parts, expected, strict=True):
        assert part.duration_s == pytest.approx(seconds, abs=TIMING_PRECISION)
    total = math.fsum(expected)
    assert plan_motion.duration_s == pytest.approx(total, abs=len(expected) * TIMING_PRECISION)
    times = _motions(play_motion2_yaml([plan_motion]))[plan_motion.key]["times_from_start"]
    assert times[-1] == pytest.approx(plan_motion.duration_s, abs=WRITTEN)


def test_plan_pieces_join_without_a_jump(plan_motion: RobotMotion) -> None:
    boundary = plan_motion.parts[1].start_s
    i = int(np.searchsorted(plan_motion.times, boundary))
    step = np.abs(plan_motion.positions[i + 1] - plan_motion.positions[i - 1]).max()
    typical = np.abs(np.diff(plan_motion.positions, axis=0)).max()
    assert step <= 2 * typical


def test_mcap_round_trip(plan_motion: RobotMotion, tmp_path: Path) -> None:
    path = tmp_path / "plan.mcap"
    path.write_bytes(motion_mcap(plan_motion))
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        states, times = [], []
        for schema, channel, message, decoded in reader.iter_decoded_messages(
                topics=["/joint_states"]):
            assert schema is not None and schema.name == "sensor_msgs/msg/JointState"
            assert channel.message_encoding == "cdr"
            states.append(decoded)
            times.append(message.log_time)
    assert len(states) == len(plan_motion.times)
    assert all(list(s.name) == list(plan_motion.joints) for s in states)
    pos = np.array([s.position for s in states])
    assert pos == pytest.approx(plan_motion.positions, abs=1e-12)
    from sim.export_motion import STAMP_EPOCH_NS

    # Stamps count from the documented epoch (2025-01-01), the motion's time 0.
    stamps = np.array([s.header.stamp.sec + s.header.stamp.nanosec * 1e-9 for s in states])
    assert stamps - STAMP_EPOCH_NS * 1e-9 == pytest.approx(plan_motion.times, abs=1e-6)
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        channels = reader.get_summary().channels.values()  # type: ignore[union-attr]
        assert all("offered_qos_profiles" in c.metadata for c in channels)
        boxes = [d for _, _, _, d in reader.iter_decoded_messages(topics=["/propcomm/box_pose"])]
    assert len(boxes) == len(plan_motion.times)
    assert boxes[0].header.frame_id == "base_footprint"
    assert plan_motion.box is not None
    assert [boxes[-1].pose.position.x, boxes[-1].pose.position.z] == pytest.approx(
        plan_motion.box[-1, [0, 2]])
    assert np.all(np.diff(times) > 0)
    vel = np.array([s.velocity for s in states])
    for j, name in enumerate(plan_motion.joints):
        assert np.abs(vel[:, j]).max() <= URDF[name][2] + 1e-9, name
    with path.open("rb") as f:
        plans = [json.loads(m.data) for _, c, m in make_reader(f).iter_messages(
            topics=["/propcomm/plan"])]
    assert len(plans) == 1
    assert plans[0]["key"] == plan_motion.key
    assert plans[0]["plan"]["property"] == "hot"
    assert [p["motion"] for p in plans[0]["parts"]] == [p.motion for p in plan_motion.parts]


def test_csv_has_time_then_one_column_per_joint(element: RobotMotion) -> None:
    rows = list(csv.reader(io.StringIO(motion_csv(element))))
    assert rows[0] == ["time_s", *element.joints]
    assert len(rows) == len(element.times) + 1
    values = np.array(rows[1:], dtype=float)
    assert values[:, 0] == pytest.approx(element.times, abs=WRITTEN)
    assert values[:, 1:] == pytest.approx(element.positions, abs=WRITTEN)


def test_a_motion_outside_the_limits_is_refused(element: RobotMotion) -> None:
    j = element.joints.index("arm_left_4_joint")
    pos = element.positions.copy()
    pos[len(pos) // 2, j] = URDF["arm_left_4_joint"][1] + 0.01
    bad = RobotMotion(element.key, element.title, element.description, element.joints,
                      element.times, pos, element.parts)
    with pytest.raises(MotionExportError, match="arm_left_4_joint"):
        check_limits(bad, urdf_limits())


def test_cli_writes_a_play_motion2_file(tmp_path: Path) -> None:
    from planner.common.cli import main

    out = tmp_path / "smelly.yaml"
    result = CliRunner().invoke(main, ["export", "motion", "--property", "smelly", "--ratio",
                                       "2", "--format", "play_motion2", "-o", str(out)])
    assert result.exit_code == 0, result.output
    motions = _motions(out.read_text())
    assert list(motions) == ["propcomm_smelly_ratio_2"]
    m = motions["propcomm_smelly_ratio_2"]
    assert m["joints"] == list(robot_joints())
    expected = plan_sequence("smelly", 2.0).duration_s
    assert m["times_from_start"][-1] == pytest.approx(expected, abs=1e-3)


@pytest.mark.parametrize(("args", "named"), [
    (["--property", "smely", "--ratio", "2"], "'smely'"),
    (["--property", "smelly", "--ratio", "0.5"], "0.5"),
    (["--property", "smelly", "--ratio", "2", "--joints", "arm_left_8_joint"],
     "'arm_left_8_joint'"),
    (["--property", "smelly", "--ratio", "2", "--joints", "torso_lift_joint,wheel_left_joint"],
     "'wheel_left_joint'"),
    (["--property", "smelly", "--ratio", "2", "--rate", "0"], "rate"),
])
def test_bad_input_gets_a_one_line_error_and_writes_nothing(
        tmp_path: Path, args: list[str], named: str) -> None:
    from planner.common.cli import main

    out = tmp_path / "motion.yaml"
    result = CliRunner().invoke(main, ["export", "motion", *args, "--format", "play_motion2",
                                       "-o", str(out)])
    assert result.exit_code != 0
    message = result.output.strip()
    assert len(message.splitlines()) == 1 and named in message, message
    assert not out.exists()


def test_joints_can_be_chosen(executor: Executor) -> None:
    arm = [f"arm_right_{i}_joint" for i in range(1, 8)]
    motion = MotionExporter(executor, load_catalogue(), joints=arm[::-1]).element("move")
    assert list(motion.joints) == arm
    assert motion.positions.shape == (len(motion.times), 7)
    assert "Hey5" not in motion.description


@pytest.mark.slow
def test_all_writes_every_element_and_regrasp_with_its_timing(tmp_path: Path) -> None:
    from planner.common.cli import main

    out = tmp_path / "motions"
    result = CliRunner().invoke(main, ["export", "motion", "--all", "--format", "csv",
                                       "-o", str(out)])
    assert result.exit_code == 0, result.output
    catalogue, timings = load_catalogue(), load_timings()
    expected = {f"{m.name} r{r}": timings.duration(m.name, r) for m in catalogue.motions
                for r in range(1, m.max_repetitions + 1)}
    expected |= {f"regrasp {t.from_hold} to {t.to_hold}": timings.transitions[
        (t.from_hold, t.to_hold)] for t in catalogue.transitions}
    files = {p.stem: p for p in out.glob("*.csv")}
    # Besides the elements and regrasps: the approach from home and a reset per transport.
    extra = {name for name in files
             if name == "propcomm_approach" or name.startswith("propcomm_reset_after_")}
    assert "propcomm_approach" in extra and len(extra) > 1
    assert len(files) - len(extra) == len(expected)
    for name, seconds in expected.items():
        key = "propcomm_" + "_".join("".join(c if c.isalnum() else " " for c in name).split())
        rows = list(csv.reader(files[key.lower()].open()))
        values = np.array(rows[1:], dtype=float)
        assert values[-1, 0] == pytest.approx(seconds, abs=TIMING_PRECISION + WRITTEN), name
        _assert_within_limits(rows[0][1:], values[:, 0], values[:, 1:], WRITTEN)


def test_a_slight_overshoot_is_held_at_the_soft_limit_and_reported(
        executor: Executor, element: RobotMotion) -> None:
    from dataclasses import replace

    limits = urdf_limits()
    lim = limits["arm_left_4_joint"]
    x = element.positions[:, element.joints.index("arm_left_4_joint")]
    # Narrow the joint's soft range so the simulated motion overshoots it by 5 mrad.
    tight = dict(limits)
    tight["arm_left_4_joint"] = replace(lim, soft_upper=float(x.max()) - 0.005)
    motion = MotionExporter(executor, load_catalogue(), limits=tight).element("fan", 2)
    held = motion.positions[:, motion.joints.index("arm_left_4_joint")]
    assert held.max() == tight["arm_left_4_joint"].soft_upper
    assert motion.clamped == {"arm_left_4_joint": pytest.approx(0.005, abs=1e-5)}
    assert "arm_left_4_joint" in motion.description
    tight["arm_left_4_joint"] = replace(lim, soft_upper=float(x.max()) - 0.05)
    with pytest.raises(MotionExportError,
                       match="arm_left_4_joint .* leaves the model's soft limits"):
        MotionExporter(executor, load_catalogue(), limits=tight).element("fan", 2)


def test_cli_exports_a_plan_file_as_mcap(tmp_path: Path, plan: Plan) -> None:
    from planner.common.cli import main
    from planner.plan import save_plan

    plan_file = save_plan(plan, tmp_path / "plan.json")
    out = tmp_path / "plan.mcap"
    result = CliRunner().invoke(main, ["export", "motion", "--plan", str(plan_file),
                                       "--format", "mcap", "-o", str(out)])
    assert result.exit_code == 0, result.output
    with out.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None
        topics = {c.topic: c.message_encoding for c in summary.channels.values()}
        counts = summary.statistics.channel_message_counts if summary.statistics else {}
        by_topic = {summary.channels[i].topic: n for i, n in counts.items()}
        last = max(m.log_time for _, _, m in reader.iter_messages(topics=["/joint_states"]))
    assert topics == {"/joint_states": "cdr", "/propcomm/plan": "json",
                      "/propcomm/box_pose": "cdr", "/tf": "cdr"}
    assert by_topic["/propcomm/plan"] == 1 and by_topic["/joint_states"] > 100
    from sim.export_motion import STAMP_EPOCH_NS

    assert (last - STAMP_EPOCH_NS) * 1e-9 == pytest.approx(math.fsum(
        e.duration_s for e in plan.elements), abs=len(plan.elements) * TIMING_PRECISION)


# -- the robot's rules, on every motion `export motion --all` writes -----------------------

#: PAL's `home` (tiago_dual_bringup motions file, last point): arm joints 1-7, then torso.
PAL_HOME = (-1.1, 1.4679, 2.714, 1.7095, -1.5708, 1.3898, 0.0)
#: Hey5 actuator speed limits in the description (rad/s): thumb, index, middle-ring-little.
HEY5_SPEED = {"thumb": 3.35, "index": 3.35, "mrl": 3.56}


def _soft() -> dict[str, tuple[float, float]]:
    """Return each joint's safety-controller range, read here from the description."""
    dist = distribution("example-robot-data")
    path = next(f for f in dist.files or () if str(f).endswith(
        "tiago_description/robots/tiago_dual.urdf"))
    out = {}
    for joint in ET.parse(Path(str(dist.locate_file(path)))).getroot().findall("joint"):
        safety, name = joint.find("safety_controller"), str(joint.get("name"))
        if safety is not None and name in URDF:
            lo, hi, _ = URDF[name]
            out[name] = (max(lo, float(safety.get("soft_lower_limit", lo))),
                         min(hi, float(safety.get("soft_upper_limit", hi))))
    return out


@pytest.fixture(scope="module")
def every(exporter: MotionExporter) -> list[RobotMotion]:
    """Return every motion `export motion --all` writes."""
    return exporter.every_element()


@pytest.mark.slow
def test_every_exported_motion_stays_inside_the_soft_limits_and_hey5_speeds(
        every: list[RobotMotion]) -> None:
    soft = _soft()
    assert soft["arm_left_1_joint"][1] == pytest.approx(URDF["arm_left_1_joint"][1] - 0.07)
    for motion in every:
        m = _motions(play_motion2_yaml([motion], limits=urdf_limits()))[motion.key]
        written = np.array(m["positions"]).reshape(len(m["times_from_start"]), -1)
        for rows in (motion.positions, written):
            for j, name in enumerate(motion.joints):
                lo, hi = soft[name]
                assert lo <= rows[:, j].min() and rows[:, j].max() <= hi, (motion.key, name)
        vel = np.abs(np.diff(motion.positions, axis=0)) / np.diff(motion.times)[:, None]
        for j, name in enumerate(motion.joints):
            limit = URDF[name][2]
            if name.startswith("hand_"):
                limit = HEY5_SPEED[name.split("_")[2]]
            assert vel[:, j].max() <= limit * (1 + 1e-6), (motion.key, name)


@pytest.mark.slow
def test_the_approach_leaves_pal_home_slowly_and_every_plan_starts_where_it_ends(
        every: list[RobotMotion], executor: Executor, exporter: MotionExporter) -> None:
    approach = next(m for m in every if m.key == "propcomm_approach")
    first = dict(zip(approach.joints, approach.positions[0], strict=True))
    for side in ("left", "right"):
        assert [first[f"arm_{side}_{i}_joint"] for i in range(1, 8)] == pytest.approx(PAL_HOME)
    assert first["torso_lift_joint"] == pytest.approx(0.15)
    assert np.abs(approach.velocities()).max() <= 0.5
    ex = executor.approach()
    for i in range(len(ex.trajectory.times)):
        q, obj = ex.sample(i)
        executor.kin.set_object(obj)
        assert executor.kin.collision(q, set()) is None, ex.trajectory.times[i]
    start = approach.positions[-1]
    from_none = [m for m in every if m.parts[0].hold_in == "none" and m.key != approach.key]
    assert from_none and all(np.abs(m.positions[0] - start).max() < 1e-9 for m in from_none)
    resets = [m for m in every if m.key.startswith("propcomm_reset_after_")]
    transports = {f"propcomm_reset_after_{m.key.removeprefix('propcomm_')}" for m in every
                  if m.parts[0].motion in {x.name for x in load_catalogue().motions
                                           if x.stage == "transport"}}
    missing = {f"propcomm_reset_after_{k.removeprefix('propcomm_')}" for k in exporter.no_reset}
    assert {r.key for r in resets} | missing == transports
    # Only the box turned over cannot be set down again by the arms (the forearms hit the
    # table); no plan ends with it.
    assert set(exporter.no_reset) <= {"propcomm_turn_over_while_move_r1"}
    for reset in resets:
        assert np.abs(reset.positions[-1] - start).max() < 1e-9, reset.key
        assert reset.box is not None
        put = reset.box[int(np.searchsorted(reset.times, reset.parts[0].duration_s * 0.9))]
        assert put[:3] == pytest.approx(executor.kin.scene.object_xyz("initial"), abs=0.015)
        arms = [j for j, n in enumerate(reset.joints) if not n.startswith("hand_")]
        assert np.abs(reset.velocities()[:, arms]).max() <= 0.5


def test_plans_start_from_the_empty_hold_where_the_approach_ends() -> None:
    from planner.common.method import PROPERTIES

    for mode in ("measured", "none"):
        for prop in PROPERTIES:
            for ratio in (1.0, 1.5, 2.0, 2.5, 3.0):
                plan = plan_sequence(prop, ratio, transitions=mode)
                assert plan.elements[0].hold_in == "none", (mode, prop, ratio)


@pytest.mark.slow
def test_every_carried_box_moves_only_once_its_grips_are_closed(executor: Executor) -> None:
    from sim.kinematics import INDEX

    catalogue = load_catalogue()
    runs = [executor.run_motion(m, 1, m.hold_in[0]) for m in catalogue.motions]
    runs += [executor.run_transition(t.from_hold, t.to_hold) for t in catalogue.transitions]
    runs.append(executor.reset(executor.run_motion("move"), "both_middle"))
    for run in runs:
        box = run.object_poses[:, :3, 3]
        moving = np.flatnonzero(np.linalg.norm(np.diff(box, axis=0), axis=1) > 1e-6) + 1
        carried = [i for i in moving if run.carried_by[i]]
        assert carried or not moving.size or run.motion.startswith("reset"), run.motion
        for i in carried:
            for side, grip in run.carried_by[i].items():
                closure = run.trajectory.positions[i, INDEX[f"hand_{side}"]]
                assert closure >= grip - 1e-6, (run.motion, side, run.trajectory.times[i])


def test_a_box_moving_before_its_grip_closes_is_refused(executor: Executor) -> None:
    from dataclasses import replace

    from sim.export_motion import Part, check_grips
    from sim.kinematics import INDEX

    run = executor.run_motion("grasp from middle")
    q = run.trajectory.positions.copy()
    lifting = next(i for i in range(1, len(q)) if np.linalg.norm(
        run.object_poses[i, :3, 3] - run.object_poses[i - 1, :3, 3]) > 1e-6)
    q[lifting:, INDEX["hand_left"]] = 0.5
    bad = replace(run, trajectory=replace(run.trajectory, positions=q))
    part = Part(run.motion, 1, "none", "both_middle", False, 0.0, run.duration_s)
    with pytest.raises(MotionExportError, match=r"grasp from middle.*left hand.*50% closed"):
        check_grips("propcomm_test", [(bad, part)])


def test_the_scene_file_holds_the_table_and_box_in_base_footprint() -> None:
    from sim.export_motion import moveit_scene
    from sim.scene import load_scene

    scene = load_scene()
    lines = moveit_scene(scene).splitlines()
    assert lines[0] == "propcomm" and lines[-1] == "."
    table = lines.index("* table")
    top = scene.data["table"]["height"] - scene.data["table"]["top_thickness"] / 2
    assert [float(v) for v in lines[table + 1].split()] == pytest.approx(
        [*scene.data["table"]["center_xy"], top])
    box = lines.index("* box")
    assert [float(v) for v in lines[box + 1].split()] == pytest.approx(
        list(scene.object_xyz("initial")))
    assert [float(v) for v in lines[box + 5].split()] == pytest.approx(
        list(scene.object_size))


class _MemoExecutor(Executor):
    """An Executor that plans each element and regrasp once (plans share most of them)."""

    def __init__(self, ex: Executor) -> None:
        super().__init__(ex.kin, ex.data, ex.catalogue)
        self._runs: dict[tuple, Execution] = {}

    def run_motion(self, motion: Motion | str, repetitions: int = 1,
                   hold_in: str | None = None) -> Execution:
        """Return the cached run of a motion, planning it the first time."""
        key = ("motion", getattr(motion, "id", motion), repetitions, hold_in)
        if key not in self._runs:
            self._runs[key] = super().run_motion(motion, repetitions, hold_in)
        return self._runs[key]

    def run_transition(self, from_hold: str, to_hold: str) -> Execution:
        """Return the cached run of a regrasp, planning it the first time."""
        key = ("transition", from_hold, to_hold)
        if key not in self._runs:
            self._runs[key] = super().run_transition(from_hold, to_hold)
        return self._runs[key]


@pytest.mark.slow
@pytest.mark.parametrize("transitions", ["measured", "none"])
def test_every_plan_of_plan_all_exports(executor: Executor, transitions: str) -> None:
    """Each plan `plan --all` makes exports inside the soft limits, at either transition mode."""
    exporter = MotionExporter(_MemoExecutor(executor), load_catalogue())
    soft = _soft()
    for prop in PROPERTIES:
        for ratio in DEFAULT_RATIOS:
            plan = plan_sequence(prop, ratio, timings=load_timings(), transitions=transitions)
            motion = exporter.plan(plan)
            text = play_motion2_yaml([motion], limits=urdf_limits())
            m = _motions(text)[motion.key]
            written = np.array(m["positions"]).reshape(len(m["times_from_start"]), -1)
            for j, name in enumerate(motion.joints):
                lo, hi = soft[name]
                assert lo <= written[:, j].min() and written[:, j].max() <= hi, (
                    prop, ratio, transitions, name)
