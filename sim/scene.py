"""Load the scene description (table, box, goal, looks, render settings) and build it."""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

SCENE_PATH = Path(__file__).resolve().parent / "data" / "scene.json"
SCENE_KIND = "propcomm.scene"
SCENE_SCHEMA = 2
#: Sections the executor reads: they decide what the robot does, so timings depend on them.
PHYSICS = ("robot", "table", "object", "limits", "collision")
REQUIRED = (*PHYSICS, "render", "looks")
LOOK_FIELDS = ("background_rgb", "floor", "walls", "camera", "lights", "shadows", "antialias")
SHADOW_RECEIVERS = ("floor", "table")


class SceneError(ValueError):
    """The scene file is malformed."""


@dataclass(frozen=True)
class Look:
    """How a render looks: room, camera, lights, shadows and anti-aliasing (one named look)."""

    name: str
    data: dict[str, Any] = field(repr=False)

    @property
    def camera(self) -> dict[str, Any]:
        """Return the camera: eye, target, up, vertical field of view, near and far."""
        return dict(self.data["camera"])

    @property
    def key(self) -> dict[str, Any]:
        """Return the key light in getCameraImage's terms."""
        return dict(self.data["lights"]["key"])

    @property
    def fill(self) -> dict[str, Any] | None:
        """Return the fill light (direction, strength), or None."""
        fill = self.data["lights"].get("fill")
        return dict(fill) if fill else None

    @property
    def shadows(self) -> dict[str, Any] | None:
        """Return the soft-shadow settings, or None for no cast shadows."""
        return dict(self.data["shadows"]) if self.data["shadows"] else None

    @property
    def antialias(self) -> dict[str, Any] | None:
        """Return the anti-aliasing settings, or None."""
        return dict(self.data["antialias"]) if self.data["antialias"] else None

    def digest(self) -> str:
        """Return the sha256 of the look's canonical JSON."""
        blob = json.dumps({"name": self.name, **self.data}, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()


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

    @property
    def looks(self) -> tuple[str, ...]:
        """Return the names of the looks, the default first."""
        default = str(self.data["render"]["look"])
        return (default, *sorted(n for n in self.data["looks"] if n != default))

    def look(self, name: str | None = None) -> Look:
        """Return a look by name (default: the render section's), naming the valid ones."""
        name = name or str(self.data["render"]["look"])
        if name not in self.data["looks"]:
            raise SceneError(f"unknown look {name!r}; valid: {', '.join(self.looks)}")
        return Look(name, self.data["looks"][name])

    def digest(self) -> str:
        """Return the sha256 of the sections that decide the motion (not the looks)."""
        part = {k: self.data[k] for k in PHYSICS}
        return hashlib.sha256(json.dumps(part, sort_keys=True).encode()).hexdigest()


def read_sim_file(path: Path, kind: str, required: Iterable[str], what: str,
                  error: type[ValueError], schema: int = 1) -> dict[str, Any]:
    """Read a JSON file of one kind and schema version with these sections, or raise `error`."""
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise error(f"{path}: cannot read {what}: {exc}") from exc
    if not isinstance(data, dict) or data.get("schema_version") != schema or \
            data.get("kind") != kind:
        found = data.get("schema_version") if isinstance(data, dict) else None
        raise error(f"{path}: expected kind {kind!r} schema_version {schema}, "
                    f"got schema_version {found!r}")
    missing = [k for k in required if k not in data]
    if missing:
        raise error(f"{path}: missing section(s) {', '.join(missing)}")
    return data


def _check_look(path: Path, name: str, look: Any) -> None:
    """Check one look's sections, naming the file, look and field on failure."""
    where = f"{path}: looks.{name}"
    if not isinstance(look, dict):
        raise SceneError(f"{where}: must be an object")
    missing = [k for k in LOOK_FIELDS if k not in look]
    extra = sorted(set(look) - set(LOOK_FIELDS))
    if missing or extra:
        raise SceneError(f"{where}: " + "; ".join(
            ([f"missing {', '.join(missing)}"] if missing else [])
            + ([f"unknown {', '.join(extra)}"] if extra else [])))
    for k in ("eye", "target", "up", "fov_deg", "near", "far"):
        if k not in look["camera"]:
            raise SceneError(f"{where}.camera: missing {k}")
    if "key" not in look["lights"]:
        raise SceneError(f"{where}.lights: missing key")
    fill = look["lights"].get("fill")
    if fill is not None and not 0 <= float(fill.get("strength", -1)) <= 1:
        raise SceneError(f"{where}.lights.fill: strength must be in [0, 1]")
    if not isinstance(look["walls"], list):
        raise SceneError(f"{where}.walls: must be a list")
    for i, wall in enumerate(look["walls"]):
        if not isinstance(wall, dict) or any(k not in wall for k in ("center", "size", "rgba")):
            raise SceneError(f"{where}.walls[{i}]: needs center, size and rgba")
    shadows = look["shadows"]
    if shadows is not None:
        bad = sorted(set(shadows.get("receivers", [])) - set(SHADOW_RECEIVERS))
        if bad or not 0 <= float(shadows.get("strength", -1)) <= 1:
            raise SceneError(f"{where}.shadows: strength in [0, 1] and receivers among "
                             f"{list(SHADOW_RECEIVERS)} (got {bad or shadows.get('strength')})")
    texture = look["floor"].get("texture")
    if texture is not None and texture.get("pattern") != "planks":
        raise SceneError(f"{where}.floor.texture: pattern must be 'planks'")


def load_scene(path: Path | None = None) -> Scene:
    """Load and check the scene file."""
    path = Path(path) if path else SCENE_PATH
    data = read_sim_file(path, SCENE_KIND, REQUIRED, "scene", SceneError, SCENE_SCHEMA)
    looks = data["looks"]
    if not isinstance(looks, dict) or not looks:
        raise SceneError(f"{path}: looks must be a non-empty object")
    for name, look in looks.items():
        _check_look(path, name, look)
    if data["render"].get("look") not in looks:
        raise SceneError(f"{path}: render.look must name one of {', '.join(sorted(looks))}, "
                         f"got {data['render'].get('look')!r}")
    return Scene(data, path)


@dataclass(frozen=True)
class World:
    """Body ids of the built scene in one PyBullet client."""

    client: int
    floor: int
    table: int
    obj: int
    #: Walls, skirting and table legs: drawn, never collided with.
    scenery: tuple[int, ...] = ()


def _box(p: Any, client: int, half: list[float], rgba: list[float], pos: list[float],
         collide: bool = True) -> int:
    """Create a static box body."""
    vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=rgba, physicsClientId=client)
    col = (p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=client)
           if collide else -1)
    return int(p.createMultiBody(0, col, vis, pos, physicsClientId=client))


def plank_texture(tex: dict[str, Any], folder: Path) -> Path:
    """Write (once) a seamless PNG of wooden planks for one repeat of the floor; return it."""
    from PIL import Image

    key = hashlib.sha256(json.dumps(tex, sort_keys=True).encode()).hexdigest()[:12]
    path = folder / f"floor_planks_{key}.png"
    if path.exists():
        return path
    n, rep = int(tex["pixels"]), float(tex["repeat_m"])
    px = n / rep
    rng = np.random.default_rng(int(tex["seed"]))
    colors = np.asarray(tex["colors"], float)
    width, length = float(tex["plank_width_m"]), float(tex["plank_length_m"])
    rows = max(1, int(round(rep / width)))
    cols = max(1, int(round(rep / length)))
    v, u = np.mgrid[0:n, 0:n] / px  # metres across (rows of planks) and along
    row = np.minimum((v / (rep / rows)).astype(int), rows - 1)
    # Each row of planks is shifted along, so the seams do not line up.
    shift = rng.uniform(0, rep / cols, rows)[row]
    along = (u + shift) % rep
    col = np.minimum((along / (rep / cols)).astype(int), cols - 1)
    tone = colors[rng.integers(0, len(colors), (rows, cols))][row, col]
    tone *= rng.uniform(0.94, 1.06, (rows, cols, 1))[row, col]
    # Grain: thin streaks along each plank, different per plank.
    phase = rng.uniform(0, 2 * np.pi, (rows, cols))[row, col]
    streak = np.sin(v * 2 * np.pi * 60 + 3 * np.sin(along * 5 + phase) + phase)
    tone *= (1 + float(tex["grain"]) * streak)[..., None]
    edge_across = np.minimum(v % (rep / rows), rep / rows - v % (rep / rows)) * px
    edge_along = np.minimum(along % (rep / cols), rep / cols - along % (rep / cols)) * px
    seam = np.minimum(edge_across, edge_along) < 1.0
    tone[seam] = tex["seam_rgb"]
    folder.mkdir(parents=True, exist_ok=True)
    # Render workers start together: each writes its own file, the first rename wins.
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.png")
    Image.fromarray((np.clip(tone, 0, 1) * 255).astype(np.uint8)).save(tmp)
    tmp.replace(path)
    return path


def _floor(p: Any, client: int, floor: dict[str, Any], texture_dir: Path | None) -> int:
    """Create the floor: a flat box, or a quad whose texture repeats every repeat_m."""
    fx, fy = floor["size"]
    tex = floor.get("texture")
    if tex is None or texture_dir is None:
        return _box(p, client, [fx / 2, fy / 2, 0.005], floor["rgba"], [0, 0, -0.005], False)
    hx, hy, rep = fx / 2, fy / 2, float(tex["repeat_m"])
    verts = [[-hx, -hy, 0.0], [hx, -hy, 0.0], [hx, hy, 0.0], [-hx, hy, 0.0]]
    uvs = [[0.0, 0.0], [fx / rep, 0.0], [fx / rep, fy / rep], [0.0, fy / rep]]
    vis = p.createVisualShape(p.GEOM_MESH, vertices=verts, indices=[0, 1, 2, 0, 2, 3],
                              uvs=uvs, normals=[[0, 0, 1]] * 4, rgbaColor=floor["rgba"],
                              physicsClientId=client)
    body = int(p.createMultiBody(0, -1, vis, [0, 0, 0], physicsClientId=client))
    image = plank_texture(tex, texture_dir)
    p.changeVisualShape(body, -1, textureUniqueId=p.loadTexture(str(image),
                                                                physicsClientId=client),
                        physicsClientId=client)
    return body


def build_world(client: int, scene: Scene, look: Look | None = None,
                texture_dir: Path | None = None) -> World:
    """Create floor, table and box (and the look's walls); the box starts at its initial pose.

    Without a look (planning clients) the floor is plain and there are no walls.
    """
    import pybullet as p

    d = scene.data
    floor_data = look.data["floor"] if look else {"size": [6.0, 6.0], "rgba": [0.8, 0.8, 0.8, 1]}
    floor = _floor(p, client, floor_data, texture_dir)
    scenery = [_box(p, client, [s / 2 for s in w["size"]], w["rgba"], w["center"], False)
               for w in (look.data["walls"] if look else [])]
    t = d["table"]
    sx, sy = t["size"]
    th, top = t["height"], t["top_thickness"]
    cx, cy = t["center_xy"]
    table = _box(p, client, [sx / 2, sy / 2, top / 2], t["rgba"], [cx, cy, th - top / 2])
    for dx in (-1, 1):
        for dy in (-1, 1):
            scenery.append(_box(p, client, [0.025, 0.025, (th - top) / 2], t["leg_rgba"],
                                [cx + dx * (sx / 2 - 0.05), cy + dy * (sy / 2 - 0.05),
                                 (th - top) / 2], False))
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
    return World(client, floor, table, int(obj), tuple(scenery))
