"""Derive the reduced TIAGo++ model from example-robot-data and load it into PyBullet."""

from __future__ import annotations

import contextlib
import hashlib
import os
import re
import sys
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

#: Folder of robot descriptions shipped by example-robot-data (installed through cmeel).
_PYVER = f"python{sys.version_info.major}.{sys.version_info.minor}"
ROBOTS_DIR = (
    Path(sys.prefix) / "lib" / _PYVER / "site-packages/cmeel.prefix/share/example-robot-data/robots"
)
SOURCE_URDF = "tiago_description/robots/tiago_dual.urdf"
PACKAGE_PREFIX = "package://example-robot-data/robots/"

#: Joints left movable; every other non-fixed joint (wheels, casters, suspension, finger
#: abduction and the virtual finger joints) is frozen at zero.
KEEP_JOINTS = re.compile(
    r"^(torso_lift|head_[12]|arm_(left|right)_[1-7])_joint$"
    r"|^hand_(left|right)_(thumb|index|middle|ring|little)_flex_[123]_joint$"
)
ARMS = ("left", "right")
#: Each Hey5 actuator's position at hand closure 1: the values PAL's own close_both motion
#: commands (tiago_dual_bringup's motions file), short of the description's upper limits
#: (6.28, 6.81, 9.25 rad) so a closed hand is never driven into its end stop.
HEY5_CLOSED = {"thumb": 6.2, "index": 6.8, "mrl": 9.2}
#: Share of the Hey5 actuators' velocity limits the simulated hand closes at, so the
#: real motors keep a margin instead of running pinned at their limit.
HEY5_SPEED_SHARE = 0.9
#: Fixed joints from the last arm link to the Hey5 grasping frame (merged away at load).
GRASP_CHAIN = (
    "arm_{side}_tool_joint",
    "wrist_{side}_ft_joint",
    "wrist_{side}_tool_joint",
    "hand_{side}_palm_joint",
    "hand_{side}_grasping_fixed_joint",
)


def _find_robots_dir() -> Path:
    """Return the example-robot-data robots folder, searching sys.path if needed."""
    if (ROBOTS_DIR / SOURCE_URDF).exists():
        return ROBOTS_DIR
    for entry in sys.path:
        cand = Path(entry) / "cmeel.prefix/share/example-robot-data/robots"
        if (cand / SOURCE_URDF).exists():
            return cand
    raise FileNotFoundError(
        f"{SOURCE_URDF} not found: install example-robot-data (pip install example-robot-data)"
    )


def reduced_urdf_text() -> str:
    """Return the reduced URDF with package:// mesh paths kept (the hashed form)."""
    root = ET.parse(_find_robots_dir() / SOURCE_URDF).getroot()
    for element in list(root):
        # Gazebo plugins and ros_control transmissions mean nothing to PyBullet.
        if element.tag in ("gazebo", "transmission"):
            root.remove(element)
    for joint in root.findall("joint"):
        if joint.get("type") != "fixed" and not KEEP_JOINTS.match(joint.get("name", "")):
            joint.set("type", "fixed")
    return ET.tostring(root, encoding="unicode")


def urdf_hash() -> str:
    """Return the sha256 of the reduced robot model (the URDF alone)."""
    return hashlib.sha256(reduced_urdf_text().encode()).hexdigest()


def write_reduced_urdf(folder: Path) -> Path:
    """Write the reduced URDF, with absolute mesh paths, into folder and return its path."""
    text = reduced_urdf_text().replace(PACKAGE_PREFIX, str(_find_robots_dir()) + "/")
    digest = hashlib.sha256(text.encode()).hexdigest()[:12]
    folder.mkdir(parents=True, exist_ok=True)
    return write_once(folder / f"tiago_dual_reduced_{digest}.urdf", text)


def write_once(path: Path, text: str) -> Path:
    """Write text to a content-named path unless it exists (atomically, so workers may race)."""
    if not path.exists():
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_text(text)
        tmp.replace(path)
    return path


def _origin(joint: ET.Element) -> np.ndarray:
    """Return a joint's origin as a 4x4 homogeneous transform."""
    origin = joint.find("origin")
    attrs = origin.attrib if origin is not None else {}
    xyz = [float(v) for v in attrs.get("xyz", "0 0 0").split()]
    rpy = [float(v) for v in attrs.get("rpy", "0 0 0").split()]
    tf = np.eye(4)
    tf[:3, :3] = Rotation.from_euler("xyz", rpy).as_matrix()
    tf[:3, 3] = xyz
    return tf


def grasp_offsets() -> dict[str, np.ndarray]:
    """Return, per arm, the transform from arm_<side>_7_link to the hand's grasping frame."""
    root = ET.parse(_find_robots_dir() / SOURCE_URDF).getroot()
    joints = {j.get("name"): j for j in root.findall("joint")}
    out = {}
    for side in ARMS:
        tf = np.eye(4)
        for name in GRASP_CHAIN:
            tf = tf @ _origin(joints[name.format(side=side)])
        out[side] = tf
    return out


@contextlib.contextmanager
def quiet_stdout() -> Iterator[None]:
    """Silence C-level stdout (PyBullet prints every merged link) for the block."""
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


@dataclass(frozen=True)
class JointLimit:
    """One joint's limits in the description: hard range, safety-controller range, speed."""

    lower: float
    upper: float
    velocity: float
    soft_lower: float
    soft_upper: float


def description_limits(path: Path | None = None) -> dict[str, JointLimit]:
    """Return every revolute and prismatic joint's limits as the full description states them.

    The soft range is the safety controller's (PAL keeps arm joints 1-4 and the head 0.07
    rad inside the hard range); a joint without one gets its hard range.
    """
    root = ET.parse(path or _find_robots_dir() / SOURCE_URDF).getroot()
    out = {}
    for joint in root.findall("joint"):
        limit = joint.find("limit")
        if joint.get("type") not in ("revolute", "prismatic") or limit is None:
            continue
        lo, hi = float(limit.get("lower", "0")), float(limit.get("upper", "0"))
        safety = joint.find("safety_controller")
        soft_lo, soft_hi = lo, hi
        if safety is not None:
            soft_lo = max(lo, float(safety.get("soft_lower_limit", lo)))
            soft_hi = min(hi, float(safety.get("soft_upper_limit", hi)))
        out[str(joint.get("name"))] = JointLimit(lo, hi, float(limit.get("velocity", "0")),
                                                 soft_lo, soft_hi)
    return out


def hand_closure_rate(limits: dict[str, JointLimit], side: str = "left") -> float:
    """Return the fastest hand closure (per second) that keeps every Hey5 actuator in its limit.

    Closure c puts actuator a at c * HEY5_CLOSED[a], so the slowest actuator relative to its
    closed position sets the pace (middle-ring-little: 3.56 rad/s over 9.2 rad).
    """
    return HEY5_SPEED_SHARE * min(limits[f"hand_{side}_{a}_joint"].velocity / closed
                                  for a, closed in HEY5_CLOSED.items())


@dataclass(frozen=True)
class RobotModel:
    """A loaded reduced TIAGo++: body id and the indices of its movable joints."""

    client: int
    body: int
    joint_index: dict[str, int]
    link_index: dict[str, int]
    lower: dict[str, float]
    upper: dict[str, float]
    velocity: dict[str, float]
    grasp_offset: dict[str, np.ndarray]
    #: The description's limits by joint name (soft ranges and the Hey5 actuators too).
    description: dict[str, JointLimit]

    def arm_joints(self, side: str) -> list[str]:
        """Return the 7 arm joint names of one side, shoulder first."""
        return [f"arm_{side}_{i}_joint" for i in range(1, 8)]

    def finger_joints(self, side: str) -> list[str]:
        """Return the finger flexion joints of one hand."""
        return [n for n in self.joint_index if n.startswith(f"hand_{side}_")]

    def ee_link(self, side: str) -> int:
        """Return the link index the grasping frame is rigidly attached to."""
        return self.link_index[f"arm_{side}_7_link"]


def load_robot(client: int, folder: Path) -> RobotModel:
    """Load the reduced TIAGo++ into a PyBullet client, fixed base at the world origin."""
    import pybullet as p

    urdf = write_reduced_urdf(folder)
    flags = p.URDF_MERGE_FIXED_LINKS | p.URDF_USE_SELF_COLLISION
    flags |= p.URDF_USE_SELF_COLLISION_EXCLUDE_ALL_PARENTS
    with quiet_stdout():
        body = p.loadURDF(str(urdf), useFixedBase=True, flags=flags, physicsClientId=client)
    return describe_robot(client, body)


def describe_robot(client: int, body: int) -> RobotModel:
    """Return a loaded robot body's joint and link indices, limits and grasp offsets."""
    import pybullet as p

    joint_index, link_index, lower, upper, velocity = {}, {}, {}, {}, {}
    for i in range(p.getNumJoints(body, physicsClientId=client)):
        info = p.getJointInfo(body, i, physicsClientId=client)
        name, link = info[1].decode(), info[12].decode()
        link_index[link] = i
        if info[2] in (p.JOINT_REVOLUTE, p.JOINT_PRISMATIC):
            joint_index[name] = i
            lower[name], upper[name], velocity[name] = info[8], info[9], info[11]
    return RobotModel(client, body, joint_index, link_index, lower, upper, velocity,
                      grasp_offsets(), description_limits())
