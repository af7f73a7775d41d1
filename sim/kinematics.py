"""PyBullet kinematics of the reduced TIAGo++: forward kinematics, arm IK, collision checks."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import pybullet as p
from scipy.spatial.transform import Rotation

from sim.render import enable_egl
from sim.robot import ARMS, RobotModel, load_robot
from sim.scene import Scene, World, build_world, load_scene

HEAD = ("head_1_joint", "head_2_joint")
#: Tracking keeps joints this far (rad) from their limits where the null space allows ...
LIMIT_MARGIN = 0.25
#: ... moving back by this share of the intrusion per sample.
LIMIT_GAIN = 0.3
#: Deepest contact (m) a robot link may have with the table top (PyBullet's contact slop).
TABLE_PENETRATION = 0.002
#: Finger flexion at closure 1 (the Hey5 flex joints' upper limit is 0.785 rad).
FINGER_CLOSED = 0.78


def dof_names() -> list[str]:
    """Return the configuration vector's names: torso, head, both arms, both hand closures."""
    names = ["torso_lift_joint", *HEAD]
    for side in ARMS:
        names += [f"arm_{side}_{i}_joint" for i in range(1, 8)]
    return names + ["hand_left", "hand_right"]


DOF = dof_names()
INDEX = {n: i for i, n in enumerate(DOF)}


def arm_slice(side: str) -> slice:
    """Return the slice of the configuration vector holding one arm's 7 joints."""
    start = INDEX[f"arm_{side}_1_joint"]
    return slice(start, start + 7)


def pose(xyz: np.ndarray | list[float], rot: np.ndarray | None = None) -> np.ndarray:
    """Return a 4x4 transform from a position and an optional rotation matrix."""
    tf = np.eye(4)
    tf[:3, 3] = xyz
    if rot is not None:
        tf[:3, :3] = rot
    return tf


def pose_to_xyzq(tf: np.ndarray) -> tuple[list[float], list[float]]:
    """Return position and xyzw quaternion of a 4x4 transform."""
    return tf[:3, 3].tolist(), Rotation.from_matrix(tf[:3, :3]).as_quat().tolist()


@dataclass
class _ArmChain:
    """One arm's joint ids, Jacobian columns and grasp offset for an IK loop."""

    body: int
    client: int
    link: int
    arm_ids: list[int]
    cols: list[int]
    offset: np.ndarray
    joints: list[float]
    zeros: list[float]
    sl: slice
    lo: np.ndarray
    hi: np.ndarray

    def hand_at(self, q_arm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Move the arm to q_arm and return the grasping frame's position and rotation."""
        for ji, col, value in zip(self.arm_ids, self.cols, q_arm, strict=True):
            p.resetJointState(self.body, ji, float(value), physicsClientId=self.client)
            self.joints[col] = float(value)
        s = p.getLinkState(self.body, self.link, computeForwardKinematics=True,
                           physicsClientId=self.client)
        link_rot = np.array(p.getMatrixFromQuaternion(s[5])).reshape(3, 3)
        return np.array(s[4]) + link_rot @ self.offset[:3, 3], link_rot @ self.offset[:3, :3]

    def jacobian(self) -> np.ndarray:
        """Return the 6x7 Jacobian of the grasping frame at the current arm joints."""
        # PyBullet's localPosition is in the link frame (checked against finite differences).
        jl, ja = p.calculateJacobian(self.body, self.link, self.offset[:3, 3].tolist(),
                                     self.joints, self.zeros, self.zeros,
                                     physicsClientId=self.client)
        return np.vstack([np.array(jl)[:, self.cols], np.array(ja)[:, self.cols]])


@dataclass
class Kinematics:
    """One PyBullet client with the robot and scene loaded, used for IK, FK and collisions."""

    scene: Scene
    client: int
    robot: RobotModel
    world: World
    allowed_pairs: frozenset[tuple[int, int]]
    egl_loaded: bool = False

    @classmethod
    def create(cls, model_dir: Path, scene: Scene | None = None,
               egl: bool = False) -> Kinematics:
        """Connect a DIRECT client, load robot and scene and learn always-touching link pairs."""
        scene = scene or load_scene()
        client = p.connect(p.DIRECT)
        # The EGL plugin only draws bodies created after it is loaded.
        loaded = enable_egl(client) if egl else False
        robot = load_robot(client, model_dir)
        world = build_world(client, scene)
        kin = cls(scene, client, robot, world, frozenset(), bool(egl and loaded))
        q = kin.neutral()
        kin.set_state(q)
        p.performCollisionDetection(physicsClientId=client)
        # Links touching in the neutral pose (shoulder covers, finger bases) touch by design.
        pairs = {tuple(sorted((c[3], c[4])))
                 for c in p.getContactPoints(robot.body, robot.body, physicsClientId=client)}
        kin.allowed_pairs = frozenset(pairs)  # type: ignore[assignment]
        return kin

    def close(self) -> None:
        """Disconnect the client."""
        p.disconnect(self.client)

    def neutral(self) -> np.ndarray:
        """Return a configuration with the scene's torso and head and arms at zero."""
        q = np.zeros(len(DOF))
        r = self.scene.data["robot"]
        q[INDEX["torso_lift_joint"]] = r["torso_lift"]
        q[INDEX["head_1_joint"]], q[INDEX["head_2_joint"]] = r["head"]
        return q

    @cached_property
    def _state_joints(self) -> tuple[list[int], list[int]]:
        """Return the joint indices set_state writes (DOF order, then each hand's fingers)."""
        ji = self.robot.joint_index
        fingers = [self.robot.finger_joints(side) for side in ARMS]
        indices = [ji[name] for name in DOF[:-2]] + [ji[n] for names in fingers for n in names]
        return indices, [len(names) for names in fingers]

    def set_state(self, q: np.ndarray) -> None:
        """Put the robot in configuration q (no dynamics)."""
        indices, per_hand = self._state_joints
        # One call for every joint: the render loop sets about 90 joints per frame.
        values = np.concatenate([q[:-2], np.repeat(np.asarray(q[-2:]) * FINGER_CLOSED,
                                                   per_hand)])
        p.resetJointStatesMultiDof(self.robot.body, indices, [[float(v)] for v in values],
                                   physicsClientId=self.client)

    def set_object(self, tf: np.ndarray) -> None:
        """Place the box at a 4x4 pose."""
        xyz, quat = pose_to_xyzq(tf)
        p.resetBasePositionAndOrientation(self.world.obj, xyz, quat, physicsClientId=self.client)

    def link_pose(self, link: str) -> np.ndarray:
        """Return the world pose of a robot link frame in the current state."""
        s = p.getLinkState(self.robot.body, self.robot.link_index[link],
                           computeForwardKinematics=True, physicsClientId=self.client)
        return pose(s[4], np.array(p.getMatrixFromQuaternion(s[5])).reshape(3, 3))

    def hand_pose(self, side: str) -> np.ndarray:
        """Return the world pose of a hand's grasping frame (x: fingers, y: palm normal)."""
        return self.link_pose(f"arm_{side}_7_link") @ self.robot.grasp_offset[side]

    def limits(self, side: str) -> tuple[np.ndarray, np.ndarray]:
        """Return the soft (safety-controller) lower and upper limits of one arm's joints."""
        names = self.robot.arm_joints(side)
        soft = self.robot.description
        return (np.array([soft[n].soft_lower for n in names]),
                np.array([soft[n].soft_upper for n in names]))

    def _arm_chain(self, side: str, q: np.ndarray) -> _ArmChain:
        """Set the state to q and gather what one arm's IK iterations read and write."""
        movable = list(self.robot.joint_index)
        self.set_state(q)
        joints = [p.getJointState(self.robot.body, self.robot.joint_index[n],
                                  physicsClientId=self.client)[0] for n in movable]
        lo, hi = self.limits(side)
        return _ArmChain(
            body=self.robot.body, client=self.client, link=self.robot.ee_link(side),
            arm_ids=[self.robot.joint_index[n] for n in self.robot.arm_joints(side)],
            cols=[movable.index(n) for n in self.robot.arm_joints(side)],
            offset=self.robot.grasp_offset[side], joints=joints, zeros=[0.0] * len(movable),
            sl=arm_slice(side), lo=lo, hi=hi)

    def solve_arm(self, side: str, target: np.ndarray, q: np.ndarray, rest: np.ndarray,
                  iterations: int = 120, rot_weight: float = 0.6) -> tuple[np.ndarray, float]:
        """Damped least squares IK of one arm with the rest pose in the null space."""
        q = q.copy()
        chain = self._arm_chain(side, q)
        sl = chain.sl
        best, best_err = q.copy(), np.inf
        for _ in range(iterations):
            cur_pos, cur_rot = chain.hand_at(q[sl])
            dp = target[:3, 3] - cur_pos
            dr = Rotation.from_matrix(target[:3, :3] @ cur_rot.T).as_rotvec()
            err = float(np.linalg.norm(dp) + rot_weight / 6 * np.linalg.norm(dr))
            if err < best_err:
                best, best_err = q.copy(), err
            if np.linalg.norm(dp) < 0.002 and np.linalg.norm(dr) < 0.02:
                break
            jac = chain.jacobian()
            e = np.concatenate([dp, rot_weight * dr])
            lam = 0.05
            jinv = jac.T @ np.linalg.inv(jac @ jac.T + lam**2 * np.eye(6))
            # The exact pseudo-inverse gives a true null-space projector; a damped one would
            # leak the rest-pose pull into the task and leave the hand ~1 cm off.
            null = np.eye(7) - np.linalg.pinv(jac, rcond=1e-3) @ jac
            step = jinv @ e + null @ (0.1 * (rest - q[sl]))
            norm = np.linalg.norm(step)
            if norm > 0.3:
                step *= 0.3 / norm
            q[sl] = np.clip(q[sl] + step, chain.lo, chain.hi)
        return best, best_err

    def track_arm(self, side: str, target: np.ndarray, q: np.ndarray, iterations: int = 30,
                  rot_weight: float = 0.6) -> np.ndarray:
        """Converge one arm onto a target from a nearby configuration, without null-space pull.

        Tracking a moving target sample by sample needs a solution that changes smoothly
        with the target: solve_arm stops at millimetres and pulls towards the rest pose,
        which shows as noise in finite-difference accelerations, so this iterates damped
        least squares until the weighted error is below a micrometre.
        """
        q = q.copy()
        chain = self._arm_chain(side, q)
        sl, lo, hi = chain.sl, chain.lo, chain.hi
        weight = np.array([1.0, 1.0, 1.0, rot_weight, rot_weight, rot_weight])
        for it in range(iterations):
            cur_pos, cur_rot = chain.hand_at(q[sl])
            dr = Rotation.from_matrix(target[:3, :3] @ cur_rot.T).as_rotvec()
            e = np.concatenate([target[:3, 3] - cur_pos, dr]) * weight
            if np.linalg.norm(e) < 1e-6:
                break
            jac = chain.jacobian() * weight[:, None]
            step = jac.T @ np.linalg.solve(jac @ jac.T + 1e-6 * np.eye(6), e)
            if it == 0:
                # Once per call, so the drift is a smooth function of the previous sample:
                # move away from joint limits within the task's null space.
                near_lo = np.clip(LIMIT_MARGIN - (q[sl] - lo), 0.0, None)
                near_hi = np.clip(LIMIT_MARGIN - (hi - q[sl]), 0.0, None)
                push = LIMIT_GAIN * (near_lo - near_hi)
                step += (np.eye(7) - np.linalg.pinv(jac, rcond=1e-3) @ jac) @ push
            norm = np.linalg.norm(step)
            if norm > 0.2:
                step *= 0.2 / norm
            q[sl] = np.clip(q[sl] + step, lo, hi)
        return q

    def pose_errors(self, side: str, target: np.ndarray, q: np.ndarray) -> tuple[float, float]:
        """Return the hand's position error (m) and orientation error (rad) at q."""
        self.set_state(q)
        cur = self.hand_pose(side)
        dr = Rotation.from_matrix(target[:3, :3] @ cur[:3, :3].T).as_rotvec()
        return float(np.linalg.norm(target[:3, 3] - cur[:3, 3])), float(np.linalg.norm(dr))

    def collision(self, q: np.ndarray, object_held: bool | set[str],
                  contact: frozenset[tuple[str, str]] = frozenset()) -> str | None:
        """Return a description of the first self- or scene collision at q, else None.

        object_held: the hands gripping the box (True: both); contact: pairs of link-name
        prefixes that may touch (up to 2 cm), such as a hand rubbing the other forearm.
        """
        self.set_state(q)
        c, body = self.client, self.robot.body
        p.performCollisionDetection(physicsClientId=c)
        names = {i: n for n, i in self.robot.link_index.items()}
        names[-1] = "base"
        for ct in p.getContactPoints(body, body, physicsClientId=c):
            pair = tuple(sorted((ct[3], ct[4])))
            na, nb = names[ct[3]], names[ct[4]]
            touch = any((na.startswith(a) and nb.startswith(b)) or (na.startswith(b) and
                        nb.startswith(a)) for a, b in contact)
            depth = 0.02 if touch else 0.002
            if pair not in self.allowed_pairs and ct[8] < -depth:
                return f"self-collision {names[ct[3]]} / {names[ct[4]]}"
        for ct in p.getContactPoints(body, self.world.table, physicsClientId=c):
            # A palm or finger may rest on the table top, never sink into it.
            if ct[8] < -TABLE_PENETRATION:
                return f"{names[ct[3]]} hits the table"
        holding = set(object_held) if isinstance(object_held, set) else set(
            ARMS if object_held else ())
        for ct in p.getContactPoints(body, self.world.obj, physicsClientId=c):
            link = names[ct[3]]
            # A gripping palm follows the box only approximately between samples.
            if any(link == f"arm_{side}_7_link" for side in holding):
                continue
            # Fingers touch the box on purpose, and the palm is merged into arm_*_7_link, so
            # that link may press in slightly; the rest of the arm must stay clear.
            allowed = 0.035 if link.endswith("_7_link") else 0.01
            if ct[8] < -allowed and not link.startswith("hand_"):
                return f"{link} passes through the box"
        if object_held:
            for ct in p.getContactPoints(self.world.obj, self.world.table, physicsClientId=c):
                if ct[8] < -0.005:
                    return "the held box passes through the table"
        return None
