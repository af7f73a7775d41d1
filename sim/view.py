"""The render view: PyBullet client(s) that show the robot and box in the participant's camera."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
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


@dataclass
class CompositeCamera:
    """TinyRenderer on the moving bodies, merged by depth over a background drawn once."""

    fg: Camera
    background: np.ndarray
    #: Background depth, flattened to match the flattened foreground depth.
    depth: np.ndarray
    kwargs: dict[str, object] = field(repr=False)

    def frame(self) -> np.ndarray:
        """Render the robot and box and put them in front of the background where nearer."""
        c = self.fg
        img = p.getCameraImage(c.width, c.height, c.view, c.projection,
                               renderer=p.ER_TINY_RENDERER, flags=p.ER_NO_SEGMENTATION_MASK,
                               physicsClientId=c.client, **self.kwargs)
        rgba = np.reshape(np.asarray(img[2], np.uint8), (-1, 4))
        depth = np.reshape(np.asarray(img[3], np.float32), -1)
        # The robot and box cover a small part of the view: copy only their pixels.
        near = np.flatnonzero(depth < self.depth)
        out = self.background.copy()
        out.reshape(-1, 3)[near] = rgba[near, :3]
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


def _robot_client(scene: Scene, model_dir: Path, egl: bool) -> tuple[Kinematics, bool]:
    """Connect a client with the simplified robot and the scene (EGL loaded first if asked)."""
    client = p.connect(p.DIRECT)
    # The EGL plugin only draws bodies created after it is loaded.
    loaded = enable_egl(client) if egl else False
    robot = load_render_robot(client, model_dir)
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
    bg_cam = make_camera(back, scene, width, height, False)
    # Shadows would need the robot in the background pass; the merge draws none.
    kwargs = _light_kwargs(bg_cam, shadow=False)
    img = p.getCameraImage(width, height, bg_cam.view, bg_cam.projection,
                           renderer=p.ER_TINY_RENDERER, flags=p.ER_NO_SEGMENTATION_MASK,
                           physicsClientId=back, **kwargs)
    background = np.reshape(np.asarray(img[2], np.uint8), (height, width, 4))[:, :, :3].copy()
    depth = np.reshape(np.asarray(img[3], np.float32), -1).copy()
    p.disconnect(back)
    kin, _ = _robot_client(scene, model_dir, False)
    w = kin.world
    # Keep only the box: floor, table and legs are in the background image.
    for body in range(w.floor, w.obj):
        p.removeBody(body, physicsClientId=kin.client)
    kin.world = World(kin.client, -1, -1, w.obj)
    fg = make_camera(kin.client, scene, width, height, False)
    return View("fast", kin, CompositeCamera(fg, background, depth, kwargs), (kin.client,))
