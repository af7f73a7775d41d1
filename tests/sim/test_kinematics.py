"""The reduced model, inverse kinematics and collision checks of the simulator."""

from __future__ import annotations

import numpy as np

from sim.execute import Executor
from sim.kinematics import Kinematics, arm_slice, pose
from sim.poses import frame_rotation
from sim.robot import KEEP_JOINTS, reduced_urdf_text


def test_reduced_model_keeps_torso_head_arms_and_fingers(kinematics: Kinematics) -> None:
    """Only the torso, head, 14 arm joints and 28 finger flexion joints (thumb: 2) stay movable."""
    names = set(kinematics.robot.joint_index)
    assert "torso_lift_joint" in names and {"head_1_joint", "head_2_joint"} <= names
    assert all(f"arm_{s}_{i}_joint" in names for s in ("left", "right") for i in range(1, 8))
    assert len(kinematics.robot.finger_joints("left")) == 14
    assert all(KEEP_JOINTS.match(n) for n in names)
    assert "wheel_left_joint" not in names
    assert "package://example-robot-data/robots/" in reduced_urdf_text()


def test_ik_reaches_a_reachable_target_within_limits(executor: Executor) -> None:
    """DLS IK puts the hand on a pose in front of the robot and respects joint limits."""
    target = pose([0.55, 0.2, 0.95], frame_rotation([1, 0, 0], [0, -1, 0]))
    q, ok, pos, rot = executor.poses.solve("left", target, executor.home)
    assert ok and pos < 0.006 and rot < 0.12
    lo, hi = executor.kin.limits("left")
    arm = q[arm_slice("left")]
    assert np.all(arm >= lo - 1e-9) and np.all(arm <= hi + 1e-9)
    executor.kin.set_state(q)
    assert np.linalg.norm(executor.kin.hand_pose("left")[:3, 3] - target[:3, 3]) < 0.006


def test_ik_reports_an_unreachable_target(executor: Executor) -> None:
    """A target 2 m away is reported as not reached rather than silently approximated."""
    target = pose([2.5, 0.2, 1.0], frame_rotation([1, 0, 0], [0, -1, 0]))
    _, ok, pos, _ = executor.poses.solve("left", target, executor.home)
    assert not ok and pos > 1.0


def test_collision_flags_a_hand_in_the_table(executor: Executor) -> None:
    """A hand pushed into the table top is a collision; the home pose is not."""
    kin = executor.kin
    kin.set_object(pose(kin.scene.object_xyz("initial")))
    assert kin.collision(executor.home, False) is None
    top = kin.scene.data["table"]["height"]
    target = pose([0.75, 0.35, top - 0.03], frame_rotation([1, 0, 0], [0, 0, -1]))
    q, _, pos, _ = executor.poses.solve("left", target, executor.home, slack=np.pi, reach=0.02)
    assert pos < 0.02
    hit = kin.collision(q, False)
    assert hit is not None and "table" in hit


def test_collision_flags_an_arm_through_the_box(executor: Executor) -> None:
    """An arm placed through the resting box is reported, naming the box."""
    kin = executor.kin
    kin.set_state(executor.home)
    elbow = kin.link_pose("arm_left_4_link")[:3, 3]
    kin.set_object(pose(elbow))
    hit = kin.collision(executor.home, False)
    assert hit is not None and "box" in hit
    kin.set_object(pose(kin.scene.object_xyz("initial")))
