"""Load the scene description (table, box, goal, camera, lights, render settings) and build it."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

SCENE_PATH = Path(__file__).resolve().parent / "data" / "scene.json"
SCENE_KIND = "propcomm.scene"


class SceneError(ValueError):
    """The scene file is malformed."""


@dataclass(frozen=True)
class Scene:
    """The scene data: everything a render depends on besides the robot and the motions."""

    data: dict[str, Any] = field(repr=False)
    path: Path

    @property
    def object_size(self) -> np.ndarray:
        """Return the box size (x, y, z) in metres."""
        return np.array(self.data["object"]["size"], dtype=float)

    def object_xyz(self, which: str) -> np.ndarray:
        """Return a named object position: initial, lifted or goal."""
        return np.array(self.data["object"][f"{which}_xyz"], dtype=float)

    @property
    def render(self) -> dict[str, Any]:
        """Return the render settings."""
        return dict(self.data["render"])

    @property
    def limits(self) -> dict[str, float]:
        """Return the acceleration, jerk and speed settings for trajectories."""
        return dict(self.data["limits"])

    def digest(self) -> str:
        """Return the sha256 of the canonical scene JSON."""
        return hashlib.sha256(json.dumps(self.data, sort_keys=True).encode()).hexdigest()


REQUIRED = ("robot", "floor", "table", "object", "camera", "light", "render", "limits", "collision")


def read_sim_file(path: Path, kind: str, required: Iterable[str], what: str,
                  error: type[ValueError]) -> dict[str, Any]:
    """Read a schema-1 JSON file of one kind with these sections, or raise `error`."""
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise error(f"{path}: cannot read {what}: {exc}") from exc
    if not isinstance(data, dict) or data.get("schema_version") != 1 or data.get("kind") != kind:
        raise error(f"{path}: expected kind {kind!r} schema_version 1")
    missing = [k for k in required if k not in data]
    if missing:
        raise error(f"{path}: missing section(s) {', '.join(missing)}")
    return data


def load_scene(path: Path | None = None) -> Scene:
    """Load and check the scene file."""
    path = Path(path) if path else SCENE_PATH
    data = read_sim_file(path, SCENE_KIND, REQUIRED, "scene", SceneError)
    return Scene(data, path)


@dataclass(frozen=True)
class World:
    """Body ids of the built scene in one PyBullet client."""

    client: int
    floor: int
    table: int
    obj: int


def _box(p: Any, client: int, half: list[float], rgba: list[float], pos: list[float],
         collide: bool = True) -> int:
    """Create a static box body."""
    vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=rgba, physicsClientId=client)
    col = (p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=client)
           if collide else -1)
    return int(p.createMultiBody(0, col, vis, pos, physicsClientId=client))


def build_world(client: int, scene: Scene) -> World:
    """Create floor, table and box in the client; the box starts at its initial pose."""
    import pybullet as p

    d = scene.data
    fx, fy = d["floor"]["size"]
    floor = _box(p, client, [fx / 2, fy / 2, 0.005], d["floor"]["rgba"], [0, 0, -0.005], False)
    t = d["table"]
    sx, sy = t["size"]
    th, top = t["height"], t["top_thickness"]
    cx, cy = t["center_xy"]
    table = _box(p, client, [sx / 2, sy / 2, top / 2], t["rgba"], [cx, cy, th - top / 2])
    for dx in (-1, 1):
        for dy in (-1, 1):
            _box(p, client, [0.025, 0.025, (th - top) / 2], t["leg_rgba"],
                 [cx + dx * (sx / 2 - 0.05), cy + dy * (sy / 2 - 0.05), (th - top) / 2], False)
    o = d["object"]
    half = [s / 2 for s in o["size"]]
    vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=o["rgba"],
                              physicsClientId=client)
    col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=client)
    # A tape strip across the lid makes the box's orientation (and turning over) readable.
    tape = p.createVisualShape(p.GEOM_BOX, halfExtents=[half[0] + 0.002, 0.03, 0.002],
                               rgbaColor=o["tape_rgba"], physicsClientId=client)
    obj = p.createMultiBody(
        0, col, vis, o["initial_xyz"],
        linkMasses=[0], linkCollisionShapeIndices=[-1], linkVisualShapeIndices=[tape],
        linkPositions=[[0, 0, half[2]]], linkOrientations=[[0, 0, 0, 1]],
        linkInertialFramePositions=[[0, 0, 0]], linkInertialFrameOrientations=[[0, 0, 0, 1]],
        linkParentIndices=[0], linkJointTypes=[p.JOINT_FIXED], linkJointAxis=[[0, 0, 1]],
        physicsClientId=client,
    )
    return World(client, floor, table, int(obj))
