"""The render view: PyBullet client(s) that show the robot and box in the participant's camera."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Protocol

import numpy as np
import pybullet as p

from sim.kinematics import Kinematics
from sim.render import Camera, enable_egl, make_camera
from sim.render_model import load_render_robot
from sim.scene import Scene, World, build_world

#: auto = fast where it can run; egl = PyBullet's EGL plugin (Mesa's software OpenGL here);
#: tiny = TinyRenderer drawing everything; fast = TinyRenderer drawing only the robot and
#: box over a background (floor, table) drawn once per camera and merged by depth.
RENDERERS = ("auto", "fast", "egl", "tiny")


class Frames(Protocol):
    """Something that renders the current state to an RGB array."""

    def frame(self) -> np.ndarray: ...


def chosen_renderer(scene: Scene, requested: str | None = None) -> str:
    """Return the renderer to use: the request, else PROPCOMM_RENDERER, else the scene's."""
    name = requested or os.environ.get("PROPCOMM_RENDERER") or str(
        scene.render.get("renderer", "auto"))
    if name not in RENDERERS:
        raise ValueError(f"unknown renderer {name!r}; valid: {', '.join(RENDERERS)}")
    return "fast" if name == "auto" else name


def _light_kwargs(camera: Camera, shadow: bool) -> dict[str, object]:
    """Return getCameraImage's light arguments from the scene's light section."""
    light = camera.light
    return {"lightDirection": light["direction"], "lightColor": light["color"],
            "lightDistance": light["distance"], "shadow": int(shadow),
            "lightAmbientCoeff": light["ambient"], "lightDiffuseCoeff": light["diffuse"],
            "lightSpecularCoeff": light["specular"]}


#: Pixels added around the projected bounds of the moving bodies before cropping, so
#: rounding at the rectangle's edge never cuts off a rasterised pixel.
CROP_MARGIN_PX = 2


def _quat_matrices(quats: np.ndarray) -> np.ndarray:
    """Return rotation matrices (n, 3, 3) for quaternions (n, 4) in PyBullet's x, y, z, w."""
    x, y, z, w = quats.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def _local_bounds(geometry: int, dims: np.ndarray, mesh_file: str) -> np.ndarray:
    """Return the 8 corners of a visual shape's box in its own frame."""
    if geometry == p.GEOM_MESH:
        from sim.render_model import read_stl

        verts = read_stl(Path(mesh_file)).reshape(-1, 3) * dims
        lo, hi = verts.min(axis=0), verts.max(axis=0)
    elif geometry == p.GEOM_BOX:
        lo, hi = -dims / 2, dims / 2
    elif geometry == p.GEOM_SPHERE:
        lo, hi = -np.full(3, dims[0]), np.full(3, dims[0])
    elif geometry in (p.GEOM_CYLINDER, p.GEOM_CAPSULE):
        # dims = (length, radius); a capsule's caps add a radius at each end.
        r, half = dims[1], dims[0] / 2 + (dims[1] if geometry == p.GEOM_CAPSULE else 0.0)
        lo, hi = np.array([-r, -r, -half]), np.array([r, r, half])
    else:
        raise ValueError(f"cannot bound visual geometry type {geometry} of {mesh_file!r}")
    return np.array([[hi[0] if k & 1 else lo[0], hi[1] if k & 2 else lo[1],
                      hi[2] if k & 4 else lo[2]] for k in range(8)])


@dataclass
class BodyBounds:
    """Corners of every visual shape of one body, in the frames of the links carrying them."""

    body: int
    #: The links carrying visuals, in order (-1: the base).
    ids: tuple[int, ...]
    #: Per row of `corners`, its position in `ids`.
    row: np.ndarray
    corners: np.ndarray

    @classmethod
    def of(cls, client: int, body: int) -> BodyBounds:
        """Collect the visual shapes' corners from PyBullet's visual shape data."""
        links, corners = [], []
        for shape in p.getVisualShapeData(body, physicsClientId=client):
            link, geometry, dims, mesh, xyz, quat = shape[1:7]
            name = mesh.decode() if isinstance(mesh, bytes) else str(mesh)
            local = _local_bounds(geometry, np.asarray(dims, float), name)
            rot = _quat_matrices(np.asarray([quat], float))[0]
            corners.append(local @ rot.T + np.asarray(xyz))
            links.append(np.full(8, link))
        if not corners:
            return cls(body, (), np.zeros(0, int), np.zeros((0, 3)))
        every = np.concatenate(links)
        ids, row = np.unique(every, return_inverse=True)
        return cls(body, tuple(int(i) for i in ids), row.ravel(), np.concatenate(corners))

    def world(self, client: int) -> np.ndarray:
        """Return the corners in world coordinates in the body's current state."""
        if not self.ids:
            return self.corners
        frames: list[tuple[tuple[float, ...], tuple[float, ...]]] = []
        if self.ids[0] == -1:
            frames.append(p.getBasePositionAndOrientation(self.body, physicsClientId=client))
        links = [i for i in self.ids if i >= 0]
        if links:
            # The link frame (URDF origin) carries the visuals, not the inertial frame.
            states = p.getLinkStates(self.body, links, computeForwardKinematics=True,
                                     physicsClientId=client)
            frames.extend((s[4], s[5]) for s in states)
        pos = np.asarray([f[0] for f in frames], float)
        rot = _quat_matrices(np.asarray([f[1] for f in frames], float))
        return np.einsum("nij,nj->ni", rot[self.row], self.corners) + pos[self.row]


@dataclass
class CompositeCamera:
    """TinyRenderer on the moving bodies, merged by depth over a background drawn once."""

    fg: Camera
    background: np.ndarray
    #: Background depth, (height, width).
    depth: np.ndarray
    kwargs: dict[str, object] = field(repr=False)
    #: Visual bounds of the moving bodies; empty draws the whole frame every time.
    bounds: tuple[BodyBounds, ...] = ()

    @cached_property
    def _clip_from_world(self) -> np.ndarray:
        """Return projection times view, mapping world points to clip space."""
        view = np.asarray(self.fg.view, float).reshape(4, 4).T
        return np.asarray(self.fg.projection, float).reshape(4, 4).T @ view

    def crop(self) -> tuple[int, int, int, int] | None:
        """Return the pixel rectangle (x0, y0, x1, y1) the moving bodies can cover now."""
        c = self.fg
        if not self.bounds:
            return None
        pts = np.concatenate([b.world(c.client) for b in self.bounds])
        clip = self._clip_from_world @ np.c_[pts, np.ones(len(pts))].T
        if np.any(clip[3] <= 1e-6):
            return None  # something at or behind the eye: draw the whole frame
        ndc = clip[:2] / clip[3]
        cols = (ndc[0] + 1) / 2 * c.width
        rows = (1 - ndc[1]) / 2 * c.height
        x0 = max(0, int(np.floor(cols.min())) - CROP_MARGIN_PX)
        x1 = min(c.width, int(np.ceil(cols.max())) + CROP_MARGIN_PX)
        y0 = max(0, int(np.floor(rows.min())) - CROP_MARGIN_PX)
        y1 = min(c.height, int(np.ceil(rows.max())) + CROP_MARGIN_PX)
        if x1 <= x0 or y1 <= y0:
            return (0, 0, 0, 0)
        return x0, y0, x1, y1

    def frame(self) -> np.ndarray:
        """Render the robot and box and put them in front of the background where nearer."""
        c = self.fg
        rect = self.crop()
        x0, y0, x1, y1 = rect if rect is not None else (0, 0, c.width, c.height)
        out = self.background.copy()
        w, h = x1 - x0, y1 - y0
        if w == 0 or h == 0:
            return out
        # Draw only the rectangle: scale and shift clip space so it fills a w x h image,
        # which rasterises the same pixels as the full frame would there.
        shift = np.array([[c.width / w, 0, 0, (c.width - 2 * x0 - w) / w],
                          [0, c.height / h, 0, -(c.height - 2 * y0 - h) / h],
                          [0, 0, 1, 0], [0, 0, 0, 1]])
        proj = shift @ np.asarray(c.projection, float).reshape(4, 4).T
        img = p.getCameraImage(w, h, c.view, proj.T.reshape(-1).tolist(),
                               renderer=p.ER_TINY_RENDERER, flags=p.ER_NO_SEGMENTATION_MASK,
                               physicsClientId=c.client, **self.kwargs)
        rgba = np.reshape(np.asarray(img[2], np.uint8), (h, w, 4))
        depth = np.reshape(np.asarray(img[3], np.float32), (h, w))
        near = depth < self.depth[y0:y1, x0:x1]
        np.copyto(out[y0:y1, x0:x1], rgba[:, :, :3], where=near[:, :, None])
        return out


@dataclass
class View:
    """Render clients plus a Kinematics over the one holding the robot, for setting states."""

    name: str
    kin: Kinematics
    camera: Frames
    clients: tuple[int, ...]

    def show(self, q: np.ndarray, obj: np.ndarray) -> np.ndarray:
        """Return the frame of configuration q with the box at pose obj."""
        self.kin.set_state(q)
        self.kin.set_object(obj)
        return self.camera.frame()

    def close(self) -> None:
        """Disconnect every client."""
        for c in self.clients:
            p.disconnect(c)


def _robot_client(scene: Scene, model_dir: Path, egl: bool,
                  part: str = "all") -> tuple[Kinematics, bool]:
    """Connect a client with the simplified robot and the scene (EGL loaded first if asked)."""
    client = p.connect(p.DIRECT)
    # The EGL plugin only draws bodies created after it is loaded.
    loaded = enable_egl(client) if egl else False
    robot = load_render_robot(client, model_dir, part=part)
    world = build_world(client, scene)
    return Kinematics(scene, client, robot, world, frozenset(), loaded), loaded


def open_view(scene: Scene, width: int, height: int, renderer: str,
              model_dir: Path) -> View:
    """Open the clients a renderer needs; an EGL plugin that fails to load falls back to tiny."""
    if renderer in ("egl", "tiny"):
        kin, loaded = _robot_client(scene, model_dir, renderer == "egl")
        cam = make_camera(kin.client, scene, width, height, loaded)
        return View(cam.renderer_name, kin, cam, (kin.client,))
    if renderer != "fast":
        raise ValueError(f"unknown renderer {renderer!r}; valid: {', '.join(RENDERERS)}")
    back = p.connect(p.DIRECT)
    world = build_world(back, scene)
    p.removeBody(world.obj, physicsClientId=back)
    # The base, wheels and lower torso never move: they belong to the background.
    load_render_robot(back, model_dir, part="static")
    bg_cam = make_camera(back, scene, width, height, False)
    # Shadows would need the robot in the background pass; the merge draws none.
    kwargs = _light_kwargs(bg_cam, shadow=False)
    img = p.getCameraImage(width, height, bg_cam.view, bg_cam.projection,
                           renderer=p.ER_TINY_RENDERER, flags=p.ER_NO_SEGMENTATION_MASK,
                           physicsClientId=back, **kwargs)
    background = np.reshape(np.asarray(img[2], np.uint8), (height, width, 4))[:, :, :3].copy()
    depth = np.reshape(np.asarray(img[3], np.float32), (height, width)).copy()
    p.disconnect(back)
    kin, _ = _robot_client(scene, model_dir, False, part="moving")
    w = kin.world
    # Keep only the box: floor, table and legs are in the background image.
    for body in range(w.floor, w.obj):
        p.removeBody(body, physicsClientId=kin.client)
    kin.world = World(kin.client, -1, -1, w.obj)
    fg = make_camera(kin.client, scene, width, height, False)
    bounds = (BodyBounds.of(kin.client, kin.robot.body), BodyBounds.of(kin.client, w.obj))
    return View("fast", kin, CompositeCamera(fg, background, depth, kwargs, bounds),
                (kin.client,))
