"""The render view: PyBullet client(s) that show the robot and box in the participant's camera."""

from __future__ import annotations

import os
from collections.abc import Collection, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np
import pybullet as p

from sim.kinematics import Kinematics
from sim.render import Camera, enable_egl, make_camera
from sim.render_model import load_render_robot
from sim.scene import Look, Scene, World, build_world

if TYPE_CHECKING:
    from PIL import Image

#: auto = fast where it can run; egl = PyBullet's EGL plugin (Mesa's software OpenGL here);
#: tiny = TinyRenderer drawing everything; fast = TinyRenderer drawing only the robot and
#: box over a background (floor, table) drawn once per camera and merged by depth.
RENDERERS = ("auto", "fast", "egl", "tiny")


class Frames(Protocol):
    """Something that renders the current state to an RGB array."""

    def frame(self) -> np.ndarray:
        """Render the current state as an RGB array."""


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


def _local_bounds(geometry: int, dims: np.ndarray, mesh_file: str,
                  hull: bool = False) -> np.ndarray:
    """Return the 8 corners of a visual shape's box in its own frame (a mesh's hull if asked)."""
    if geometry == p.GEOM_MESH:
        from scipy.spatial import ConvexHull

        from sim.render_model import read_stl

        verts = read_stl(Path(mesh_file)).reshape(-1, 3) * dims
        if hull and len(verts) >= 4:
            return np.asarray(verts[ConvexHull(verts).vertices])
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


#: Points kept per visual shape's convex hull for shadows (a spread subset of its vertices).
HULL_POINTS = 32
#: Shapes smaller than this across (finger links) cast no shadow of their own: blurred, it
#: would not show, and skipping them halves the work.
MIN_CASTER_M = 0.05
#: Directions a shadow outline is traced in: its vertices are the hull's extreme points.
OUTLINE_DIRECTIONS = 16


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
    def of(cls, client: int, body: int, hull: bool = False) -> BodyBounds:
        """Collect the visual shapes' corners (or convex hull points) from PyBullet."""
        links, corners = [], []
        for shape in p.getVisualShapeData(body, physicsClientId=client):
            link, geometry, dims, mesh, xyz, quat = shape[1:7]
            name = mesh.decode() if isinstance(mesh, bytes) else str(mesh)
            local = _local_bounds(geometry, np.asarray(dims, float), name, hull)
            if hull:
                if np.linalg.norm(np.ptp(local, axis=0)) < MIN_CASTER_M:
                    continue
                # The same count for every shape, so shadow outlines are found in one go.
                pick = np.linspace(0, len(local) - 1, HULL_POINTS).round().astype(int)
                local = local[pick]
            rot = _quat_matrices(np.asarray([quat], float))[0]
            corners.append(local @ rot.T + np.asarray(xyz))
            links.append(np.full(len(local), link))
        if not corners:
            return cls(body, (), np.zeros(0, int), np.zeros((0, 3)))
        ids, row = np.unique(np.concatenate(links), return_inverse=True)
        return cls(body, tuple(int(i) for i in ids), row.ravel(), np.concatenate(corners))

    def link_frames(self, client: int) -> np.ndarray:
        """Return each link's position and xyzw quaternion (n, 7) in the current state."""
        frames: list[tuple[tuple[float, ...], tuple[float, ...]]] = []
        if self.ids and self.ids[0] == -1:
            frames.append(p.getBasePositionAndOrientation(self.body, physicsClientId=client))
        links = [i for i in self.ids if i >= 0]
        if links:
            # The link frame (URDF origin) carries the visuals, not the inertial frame.
            states = p.getLinkStates(self.body, links, computeForwardKinematics=True,
                                     physicsClientId=client)
            frames.extend((s[4], s[5]) for s in states)
        return np.asarray([(*f[0], *f[1]) for f in frames], float).reshape(-1, 7)

    def world(self, client: int) -> np.ndarray:
        """Return the corners in world coordinates in the body's current state."""
        if not self.ids:
            return self.corners
        frames = self.link_frames(client)
        rot = _quat_matrices(frames[:, 3:])
        return np.einsum("nij,nj->ni", rot[self.row], self.corners) + frames[self.row, :3]

    def only(self, links: Collection[int]) -> BodyBounds:
        """Return the bounds of the shapes carried by the given links alone."""
        ids = tuple(i for i in self.ids if i in links)
        keep = np.isin(np.asarray(self.ids, int)[self.row], ids) if ids else np.zeros(
            len(self.row), bool)
        position = np.searchsorted(np.asarray(ids, int), np.asarray(self.ids, int)[self.row])
        return BodyBounds(self.body, ids, position[keep], self.corners[keep])


def _pixels(clip_from_world: np.ndarray, pts: np.ndarray, width: float,
            height: float) -> tuple[np.ndarray, np.ndarray]:
    """Return pixel coordinates (n, 2) of world points and which lie in front of the eye."""
    clip = clip_from_world @ np.c_[pts, np.ones(len(pts))].T
    front = clip[3] > 1e-6
    w = np.where(front, clip[3], 1.0)
    return np.c_[(clip[0] / w + 1) / 2 * width, (1 - clip[1] / w) / 2 * height], front


#: A shadow mask: darkness in 256ths over a region (x0, y0, x1, y1) of the frame.
_Mask = tuple[np.ndarray, tuple[int, int, int, int]]


@dataclass
class Shadows:
    """Soft shadows of bodies on the floor and table top, cast along the key light.

    Each visual shape's convex hull is projected along the light onto each receiving plane,
    seen by the camera at `scale` of the frame size, filled, blurred and darkens the
    background where that plane is what the camera sees.
    """

    clip_from_world: np.ndarray
    width: int
    height: int
    #: Unit vector from a surface towards the key light.
    light: np.ndarray
    #: (plane height, pixels where the camera sees that plane) per receiver.
    planes: tuple[tuple[float, np.ndarray], ...]
    scale: float
    blur_px: float
    strength: float
    casters: tuple[BodyBounds, ...] = ()
    #: While held: the still casters' filled outlines per plane, the moving casters, and the
    #: mask itself when nothing moves.
    _held: tuple[list[Image.Image], tuple[BodyBounds, ...], _Mask | None] | None = field(
        default=None, repr=False)

    def _outlines(self, pts: np.ndarray, z: float, size: tuple[int, int]) -> np.ndarray:
        """Return (shapes, directions, 2) pixel outlines of the shapes' shadows on plane z."""
        # What lies below the plane casts nothing on it: it is moved up onto the plane.
        above = np.maximum(pts[:, 2] - z, 0.0)
        flat = pts - np.outer(above / self.light[2], self.light)
        flat[:, 2] = z
        pix, front = _pixels(self.clip_from_world, flat, *size)
        shapes = pix.reshape(-1, HULL_POINTS, 2)
        keep = (above.reshape(-1, HULL_POINTS).max(axis=1) > 0) & front.reshape(
            -1, HULL_POINTS).all(axis=1)
        shapes = shapes[keep]
        angles = np.linspace(0, 2 * np.pi, OUTLINE_DIRECTIONS, endpoint=False)
        dirs = np.stack([np.cos(angles), np.sin(angles)])
        best = np.argmax(shapes @ dirs, axis=1)
        return np.take_along_axis(shapes, best[:, :, None], axis=1)

    def _size(self) -> tuple[int, int]:
        """Return the size of the image shadows are drawn in."""
        return int(round(self.width * self.scale)), int(round(self.height * self.scale))

    def _draw(self, client: int, casters: Sequence[BodyBounds],
              base: Sequence[Image.Image] | None = None) -> list[Image.Image]:
        """Fill the casters' shadow outlines on each plane (over copies of base if given)."""
        from PIL import Image, ImageDraw

        size = self._size()
        layers = [b.copy() for b in base] if base else [
            Image.new("L", size, 0) for _ in self.planes]
        if casters:
            pts = np.concatenate([b.world(client) for b in casters])
            for img, (z, _) in zip(layers, self.planes, strict=True):
                draw = ImageDraw.Draw(img)
                for ring in self._outlines(pts, z, size):
                    draw.polygon(ring.ravel().tolist(), fill=255)
        return layers

    def hold(self, client: int, still: Mapping[int, Collection[int]]) -> None:
        """Draw the given links' outlines once, as they are; masks then add only the rest's."""
        self.release()
        parts = [(b.only(still.get(b.body, ())),
                  b.only(frozenset(b.ids) - frozenset(still.get(b.body, ()))))
                 for b in self.casters]
        if not any(s.ids for s, _ in parts):
            return
        moving = tuple(m for _, m in parts if m.ids)
        base = self._draw(client, [s for s, _ in parts if s.ids])
        # With nothing moving the mask is the same on every frame: it is made once.
        self._held = (base, moving, None if moving else self._blur(base))

    def release(self) -> None:
        """Draw every caster's outlines on every frame again."""
        self._held = None

    def masks(self, client: int) -> _Mask | None:
        """Return the shadow darkness (uint8, 256ths) of a frame's region and it, or None."""
        if self._held is None:
            return self._blur(self._draw(client, self.casters))
        base, moving, fixed = self._held
        return self._blur(self._draw(client, moving, base)) if moving else fixed

    def _blur(self, layers: Sequence[Image.Image]) -> _Mask | None:
        """Return the blurred, merged darkness of the filled outlines and its region, or None."""
        from PIL import Image, ImageFilter

        sw, sh = self._size()
        boxes = [img.getbbox() for img in layers]
        found = [b for b in boxes if b]
        if not found:
            return None
        pad = int(np.ceil(self.blur_px * self.scale * 2.5)) + 1
        x0, y0 = max(0, min(b[0] for b in found) - pad), max(0, min(b[1] for b in found) - pad)
        x1, y1 = min(sw, max(b[2] for b in found) + pad), min(sh, max(b[3] for b in found) + pad)
        # Frame pixels whose whole extent lies inside the mask's region (the blur has faded to
        # nothing by its padded edge), so the resize box never reaches outside the mask.
        fx0, fy0 = int(np.ceil(x0 / self.scale)), int(np.ceil(y0 / self.scale))
        fx1 = min(self.width, int(np.floor(x1 / self.scale)))
        fy1 = min(self.height, int(np.floor(y1 / self.scale)))
        if fx1 <= fx0 or fy1 <= fy0:
            return None
        out = np.zeros((fy1 - fy0, fx1 - fx0), np.uint8)
        blur = ImageFilter.GaussianBlur(self.blur_px * self.scale)
        for img, box, (_, seen) in zip(layers, boxes, self.planes, strict=True):
            if not box:
                continue
            soft = img.crop((x0, y0, x1, y1)).filter(blur).resize(
                (fx1 - fx0, fy1 - fy0), Image.Resampling.BILINEAR,
                # fx0 >= x0 / scale, so the offsets are >= 0 but for rounding, which Pillow
                # refuses ("box offset can't be negative"): clamp that rounding away.
                box=(max(0.0, fx0 * self.scale - x0), max(0.0, fy0 * self.scale - y0),
                     min(x1 - x0, fx1 * self.scale - x0), min(y1 - y0, fy1 * self.scale - y0)))
            cover = np.asarray(soft, np.uint8)
            np.maximum(out, np.where(seen[fy0:fy1, fx0:fx1], cover, 0), out=out)
        # Darkness in 256ths: full cover darkens by the look's strength.
        return ((out.astype(np.uint16) * int(round(self.strength * 256))) >> 8).astype(
            np.uint8), (fx0, fy0, fx1, fy1)


def _edge_blend(img: np.ndarray, threshold: int = 28) -> None:
    """Soften stair-stepped edges in place: blend high-contrast pixels with their neighbours."""
    if img.shape[0] < 3 or img.shape[1] < 3:
        return
    # Integer luma (weights sum to 256) keeps the test cheap; only edge pixels are blended.
    wide = img.astype(np.uint16)
    luma = ((wide[..., 0] * 77 + wide[..., 1] * 150 + wide[..., 2] * 29) >> 8).astype(np.int16)
    gx = np.abs(luma[1:-1, 2:] - luma[1:-1, :-2])
    gy = np.abs(luma[2:, 1:-1] - luma[:-2, 1:-1])
    edge = np.maximum(gx, gy) > threshold
    # Every inner pixel's blend at once is cheaper than gathering the edge pixels' neighbours.
    total = wide[1:-1, 1:-1] * np.uint16(4)
    for shifted in (wide[:-2, 1:-1], wide[2:, 1:-1], wide[1:-1, :-2], wide[1:-1, 2:]):
        total += shifted
    total += 4
    total >>= 3
    np.copyto(img[1:-1, 1:-1], total, where=np.repeat(edge[:, :, None], 3, axis=2),
              casting="unsafe")


@dataclass
class Fill:
    """A fill light on the moving bodies, shaded from normals the depth buffer gives."""

    #: Unit vector towards the fill light, in camera coordinates.
    direction: np.ndarray
    strength: float
    near: float
    far: float
    #: tan of half the field of view, horizontally and vertically.
    tan_xy: tuple[float, float]

    def apply(self, rgb: np.ndarray, depth: np.ndarray, mask: np.ndarray,
              size: tuple[int, int]) -> None:
        """Brighten the masked pixels of rgb (a crop of a frame of size) in place."""
        h, w = depth.shape
        if h < 6 or w < 6 or not mask.any():
            return
        # Shading varies slowly across a surface: normals at every other pixel suffice.
        near, far = np.float32(self.near), np.float32(self.far)
        z = far * near / (far - (far - near) * depth[::2, ::2])
        zu = np.zeros_like(z)
        zv = np.zeros_like(z)
        zu[:, 1:-1] = (z[:, 2:] - z[:, :-2]) * np.float32(0.25)
        zv[1:-1] = (z[2:] - z[:-2]) * np.float32(0.25)
        # Locally the view is nearly parallel: the normal is (dz/dx, -dz/dy, 1) in camera
        # coordinates, with x and y the metres one pixel spans at that depth.
        a = zu * np.float32(size[0] / (2 * self.tan_xy[0])) / z
        b = zv * np.float32(-size[1] / (2 * self.tan_xy[1])) / z
        d = self.direction.astype(np.float32)
        lit = (a * d[0] + b * d[1] + d[2]) / np.sqrt(a * a + b * b + 1)
        # Steps across a silhouette give no surface: those pixels keep the key light only.
        lit[(np.abs(zu) > 0.015) | (np.abs(zv) > 0.015)] = 0
        # Gain in 128ths, so 255 times it still fits 16 bits (strength up to 1).
        gain = 128 + (np.clip(lit, 0, 1) * np.float32(self.strength * 128)).astype(np.uint16)
        full = np.repeat(np.repeat(gain, 2, axis=0), 2, axis=1)[:h, :w]
        # Gain 128 (x 1) off the mask leaves those pixels exactly as they are.
        full = np.where(mask, full, np.uint16(128))
        lifted = rgb.astype(np.uint16) * full[..., None]
        lifted >>= 7
        np.minimum(lifted, 255, out=lifted)
        rgb[...] = lifted


Rect = tuple[int, int, int, int]
#: Frames one still layer serves at most: over them, the links that stay put are drawn once.
STILL_FRAMES = 30


def _union(a: Rect | None, b: Rect | None) -> Rect | None:
    """Return the rectangle spanning two spans (None: one reaches the eye)."""
    if a is None or b is None:
        return None
    return min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3])


def _settle(span: Rect | None) -> Rect | None:
    """Return a span as a crop: None stays the whole frame, an inverted span draws nothing."""
    if span is None:
        return None
    x0, y0, x1, y1 = span
    return (0, 0, 0, 0) if x1 <= x0 or y1 <= y0 else span


@dataclass
class StillLayer:
    """The moving bodies' links that stay put over a run of frames, drawn once for it."""

    #: The span of the still links (see CompositeCamera.span).
    span: Rect | None
    #: Their colour and depth over the whole frame (depth 1 where they do not cover).
    rgb: np.ndarray = field(repr=False)
    depth: np.ndarray = field(repr=False)
    #: Bounds of the shapes that move during the run.
    moving: tuple[BodyBounds, ...]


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
    #: The look's extras: cast shadows, fill light, edge smoothing.
    shadows: Shadows | None = None
    #: The background before shadows (uint16 values 0..255) and its static shadows' darkness
    #: in 256ths.
    lit: np.ndarray | None = field(default=None, repr=False)
    static: np.ndarray | None = field(default=None, repr=False)
    fill: Fill | None = None
    smooth_edges: bool = False
    #: Every visual shape of the moving bodies: body, link, index on the link, colour.
    visuals: tuple[tuple[int, int, int, tuple[float, ...]], ...] = ()
    #: While set (see `hold`), only the links that move are drawn per frame.
    still: StillLayer | None = field(default=None, repr=False)
    _hidden: set[tuple[int, int, int]] = field(default_factory=set, repr=False)

    @cached_property
    def _clip_from_world(self) -> np.ndarray:
        """Return projection times view, mapping world points to clip space."""
        view = np.asarray(self.fg.view, float).reshape(4, 4).T
        return np.asarray(self.fg.projection, float).reshape(4, 4).T @ view

    def span(self, bounds: Sequence[BodyBounds]) -> Rect | None:
        """Return the clamped pixel span of bounds (inverted off-screen; None: at the eye)."""
        # Spans of parts join with `_union` into exactly the span of the whole: min, max,
        # floor and clamping commute.
        c = self.fg
        if not bounds:
            return (c.width, c.height, 0, 0)
        pts = np.concatenate([b.world(c.client) for b in bounds])
        pix, front = _pixels(self._clip_from_world, pts, c.width, c.height)
        if not front.all():
            return None
        cols, rows = pix[:, 0], pix[:, 1]
        return (max(0, int(np.floor(cols.min())) - CROP_MARGIN_PX),
                max(0, int(np.floor(rows.min())) - CROP_MARGIN_PX),
                min(c.width, int(np.ceil(cols.max())) + CROP_MARGIN_PX),
                min(c.height, int(np.ceil(rows.max())) + CROP_MARGIN_PX))

    def _spans(self) -> tuple[Rect | None, Rect | None]:
        """Return the frame's crop and, while a still layer is held, the moving links' crop."""
        if self.still is None:
            return _settle(self.span(self.bounds)) if self.bounds else None, None
        moving = self.span(self.still.moving)
        return _settle(_union(self.still.span, moving)), _settle(moving)

    def crop(self) -> Rect | None:
        """Return the pixel rectangle (x0, y0, x1, y1) the moving bodies can cover now."""
        return self._spans()[0]

    def _draw(self, rect: Rect) -> tuple[np.ndarray, np.ndarray]:
        """Draw the visible shapes in a rectangle of the frame; return colour and depth."""
        c = self.fg
        x0, y0, x1, y1 = rect
        w, h = x1 - x0, y1 - y0
        # Scale and shift clip space so the rectangle fills a w x h image, which rasterises
        # the same pixels as the full frame would there.
        shift = np.array([[c.width / w, 0, 0, (c.width - 2 * x0 - w) / w],
                          [0, c.height / h, 0, -(c.height - 2 * y0 - h) / h],
                          [0, 0, 1, 0], [0, 0, 0, 1]])
        proj = shift @ np.asarray(c.projection, float).reshape(4, 4).T
        img = p.getCameraImage(w, h, c.view, proj.T.reshape(-1).tolist(),
                               renderer=p.ER_TINY_RENDERER, flags=p.ER_NO_SEGMENTATION_MASK,
                               physicsClientId=c.client, **self.kwargs)
        rgba = np.reshape(np.asarray(img[2], np.uint8), (h, w, 4))
        return rgba[:, :, :3], np.reshape(np.asarray(img[3], np.float32), (h, w))

    def _foreground(self, rect: Rect, moving: Rect | None) -> tuple[np.ndarray, np.ndarray]:
        """Return colour and depth of the moving bodies in rect (a held still layer merged in)."""
        if self.still is None:
            return self._draw(rect)
        x0, y0, x1, y1 = rect
        rgb = self.still.rgb[y0:y1, x0:x1].copy()
        depth = self.still.depth[y0:y1, x0:x1].copy()
        m = moving if moving is not None else (0, 0, self.fg.width, self.fg.height)
        if m[2] > m[0] and m[3] > m[1]:
            m_rgb, m_depth = self._draw(m)
            sub = (slice(m[1] - y0, m[3] - y0), slice(m[0] - x0, m[2] - x0))
            nearer = m_depth < depth[sub]
            np.copyto(rgb[sub], m_rgb, where=nearer[:, :, None])
            np.copyto(depth[sub], m_depth, where=nearer)
        return rgb, depth

    def _show(self, links: Mapping[int, Collection[int]] | None) -> None:
        """Draw only the shapes on the given links of each body (None: every shape)."""
        for body, link, index, rgba in self.visuals:
            key = (body, link, index)
            hide = links is not None and link not in links.get(body, ())
            if hide != (key in self._hidden):
                colour = [*rgba[:3], 0.0] if hide else list(rgba)
                p.changeVisualShape(body, link, shapeIndex=index, rgbaColor=colour,
                                    physicsClientId=self.fg.client)
                (self._hidden.add if hide else self._hidden.discard)(key)

    def hold(self, still: Mapping[int, Collection[int]]) -> None:
        """Draw the given links of each body once, as they are; frames then draw only the rest."""
        self.release()
        parts = [b.only(still.get(b.body, ())) for b in self.bounds]
        if not any(b.ids for b in parts):
            return
        c = self.fg
        rgb = np.zeros((c.height, c.width, 3), np.uint8)
        depth = np.ones((c.height, c.width), np.float32)
        span = self.span([b for b in parts if b.ids])
        rect = _settle(span) or (0, 0, c.width, c.height)
        if rect[2] > rect[0]:
            self._show(still)
            x0, y0, x1, y1 = rect
            rgb[y0:y1, x0:x1], depth[y0:y1, x0:x1] = self._draw(rect)
        moving = {b.body: frozenset(b.ids) - frozenset(still.get(b.body, ()))
                  for b in self.bounds}
        self._show(moving)
        self.still = StillLayer(span, rgb, depth, tuple(
            m for b in self.bounds if (m := b.only(moving[b.body])).ids))
        if self.shadows is not None:
            self.shadows.hold(c.client, still)

    def release(self) -> None:
        """Draw every link on every frame again."""
        self.still = None
        self._show(None)
        if self.shadows is not None:
            self.shadows.release()

    def _backdrop(self) -> np.ndarray:
        """Return the background with the moving bodies' shadows on floor and table."""
        out = self.background.copy()
        if self.shadows is None or self.lit is None or self.static is None:
            return out
        found = self.shadows.masks(self.fg.client)
        if found is None:
            return out
        cover, (x0, y0, x1, y1) = found
        # Integer darkening: (256 - dark) / 256 of the unshadowed background.
        dark = np.maximum(self.static[y0:y1, x0:x1], cover)
        keep = 256 - dark.astype(np.uint16)
        out[y0:y1, x0:x1] = (self.lit[y0:y1, x0:x1] * keep[..., None]) >> 8
        return out

    def frame(self) -> np.ndarray:
        """Render the robot and box and put them in front of the background where nearer."""
        c = self.fg
        rect, moving = self._spans()
        x0, y0, x1, y1 = rect if rect is not None else (0, 0, c.width, c.height)
        out = self._backdrop()
        if x1 == x0 or y1 == y0:
            return out
        rgb, depth = self._foreground((x0, y0, x1, y1), moving)
        near = depth < self.depth[y0:y1, x0:x1]
        if self.fill is not None:
            self.fill.apply(rgb, depth, near, (c.width, c.height))
        np.copyto(out[y0:y1, x0:x1], rgb, where=near[:, :, None])
        if self.smooth_edges:
            # One pixel beyond the rectangle, so the silhouette's outer edge is included.
            a, b = max(0, y0 - 1), min(c.height, y1 + 1)
            _edge_blend(out[a:b, max(0, x0 - 1):min(c.width, x1 + 1)])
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

    def frames(self, positions: np.ndarray, object_poses: np.ndarray,
               indices: Sequence[int]) -> Iterator[np.ndarray]:
        """Yield the frame of each sample index in turn (a repeated index repeats its frame)."""
        cam = self.camera if isinstance(self.camera, CompositeCamera) else None
        frame: np.ndarray | None = None
        last = -1
        try:
            for start in range(0, len(indices), STILL_FRAMES):
                run = indices[start:start + STILL_FRAMES]
                if cam is not None and cam.bounds:
                    # Links that stay put over the run are drawn once for all of its frames.
                    still = self._still_links(cam.bounds, positions, object_poses, run)
                    self.kin.set_state(positions[run[0]])
                    self.kin.set_object(object_poses[run[0]])
                    cam.hold(still)
                for i in run:
                    if i != last or frame is None:
                        frame, last = self.show(positions[i], object_poses[i]), i
                    yield frame
        finally:
            if cam is not None:
                cam.release()

    def _link_frames(self) -> np.ndarray:
        """Return the position and quaternion (n, 7) of every robot link in the current state."""
        body, client = self.kin.robot.body, self.kin.client
        links = list(range(p.getNumJoints(body, physicsClientId=client)))
        states = p.getLinkStates(body, links, computeForwardKinematics=True,
                                 physicsClientId=client)
        return np.asarray([(*s[4], *s[5]) for s in states], float).reshape(-1, 7)

    @cached_property
    def _moved_by(self) -> tuple[frozenset[int], ...]:
        """Return, per configuration entry, the robot links whose pose changes with it."""
        q = self.kin.neutral()
        self.kin.set_state(q)
        rest = self._link_frames()
        moved = []
        for k in range(len(q)):
            nudged = q.copy()
            nudged[k] += 0.1
            self.kin.set_state(nudged)
            changed = np.any(self._link_frames() != rest, axis=1)
            moved.append(frozenset(int(i) for i in np.flatnonzero(changed)))
        return tuple(moved)

    def _still_links(self, bounds: Sequence[BodyBounds], positions: np.ndarray,
                     object_poses: np.ndarray, run: Sequence[int]) -> dict[int, frozenset[int]]:
        """Return, per body, the links whose pose is the same in every state of the run."""
        rows = np.unique(np.asarray(run, int))
        changing = np.flatnonzero(np.ptp(positions[rows], axis=0) > 0)
        moved = frozenset().union(*(self._moved_by[k] for k in changing))
        box_still = not np.ptp(object_poses[rows], axis=0).any()
        still = {}
        for b in bounds:
            if b.body == self.kin.robot.body:
                still[b.body] = frozenset(b.ids) - moved
            else:
                still[b.body] = frozenset(b.ids) if b.body == self.kin.world.obj and box_still \
                    else frozenset()
        return still

    def close(self) -> None:
        """Disconnect every client."""
        for c in self.clients:
            p.disconnect(c)


def _robot_client(scene: Scene, look: Look, model_dir: Path, egl: bool,
                  part: str = "all") -> tuple[Kinematics, bool]:
    """Connect a client with the simplified robot and the scene (EGL loaded first if asked)."""
    client = p.connect(p.DIRECT)
    # The EGL plugin only draws bodies created after it is loaded.
    loaded = enable_egl(client) if egl else False
    robot = load_render_robot(client, model_dir, part=part)
    world = build_world(client, scene, look, model_dir)
    return Kinematics(scene, client, robot, world, frozenset(), loaded), loaded


def _draw(camera: Camera, kwargs: dict[str, object], scale: int = 1,
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return colour (float, box-filtered down from `scale` times the size), depth and ids."""
    w, h = camera.width * scale, camera.height * scale
    img = p.getCameraImage(w, h, camera.view, camera.projection, renderer=p.ER_TINY_RENDERER,
                           physicsClientId=camera.client, **kwargs)
    rgb = np.reshape(np.asarray(img[2], np.uint8), (h, w, 4))[:, :, :3].astype(np.float32)
    rgb = rgb.reshape(camera.height, scale, camera.width, scale, 3).mean(axis=(1, 3))
    depth = np.reshape(np.asarray(img[3], np.float32), (h, w))[::scale, ::scale].copy()
    ids = np.reshape(np.asarray(img[4], np.int32), (h, w))[::scale, ::scale].copy()
    return rgb, depth, ids


def _world_z(camera: Camera, depth: np.ndarray) -> np.ndarray:
    """Return the world height of the surface each pixel of a depth image shows."""
    h, w = depth.shape
    clip_from_world = (np.asarray(camera.projection, float).reshape(4, 4).T
                       @ np.asarray(camera.view, float).reshape(4, 4).T)
    xs = 2 * (np.arange(w) + 0.5) / w - 1
    ys = 1 - 2 * (np.arange(h) + 0.5) / h
    ndc = np.stack(np.broadcast_arrays(xs[None, :], ys[:, None], 2 * depth - 1.0,
                                       np.ones_like(depth)), axis=-1)
    world = ndc.reshape(-1, 4) @ np.linalg.inv(clip_from_world).T
    return (world[:, 2] / world[:, 3]).reshape(h, w)


def _background(scene: Scene, look: Look, width: int, height: int, model_dir: Path,
                ) -> tuple[Camera, np.ndarray, np.ndarray, np.ndarray, World, int]:
    """Draw the static scene (with the fill light if any); return colour, depth and ids."""
    back = p.connect(p.DIRECT)
    world = build_world(back, scene, look, model_dir)
    p.removeBody(world.obj, physicsClientId=back)
    # The base, wheels and lower torso never move: they belong to the background.
    static = load_render_robot(back, model_dir, part="static")
    cam = make_camera(back, look, width, height, False)
    # Cast shadows come from the look's own pass (TinyRenderer's would miss the robot).
    kwargs = _light_kwargs(cam, shadow=False)
    aa = look.antialias or {}
    scale = int(aa.get("background_supersample", 1))
    rgb, depth, ids = _draw(cam, kwargs, scale)
    if scale > 1:
        # The merge compares depths pixel by pixel with the moving parts drawn at 1x.
        _, depth, ids = _draw(cam, kwargs)
    fill = look.fill
    if fill:
        only = {**kwargs, "lightDirection": fill["direction"], "lightAmbientCoeff": 0.0,
                "lightDiffuseCoeff": 1.0, "lightSpecularCoeff": 0.0}
        rgb = rgb + float(fill["strength"]) * _draw(cam, only, scale)[0]
    return cam, rgb, depth, ids, world, static.body


def _shadows(look: Look, scene: Scene, cam: Camera, depth: np.ndarray, ids: np.ndarray,
             world: World) -> Shadows | None:
    """Return the look's shadow caster over a background's depth and body ids, or None."""
    conf = look.shadows
    if not conf:
        return None
    z = _world_z(cam, depth)
    top = float(scene.data["table"]["height"])
    seen = {"floor": (0.0, (ids == world.floor) & (np.abs(z) < 0.02)),
            "table": (top, (ids == world.table) & (np.abs(z - top) < 0.01))}
    light = np.asarray(look.key["direction"], float)
    return Shadows(_clip(cam), cam.width, cam.height, light / np.linalg.norm(light),
                   tuple((seen[r][0], seen[r][1]) for r in conf["receivers"]),
                   float(conf["scale"]), float(conf["softness_px"]), float(conf["strength"]))


def _clip(cam: Camera) -> np.ndarray:
    """Return a camera's projection times view."""
    return (np.asarray(cam.projection, float).reshape(4, 4).T
            @ np.asarray(cam.view, float).reshape(4, 4).T)


def _fill(look: Look, cam: Camera) -> Fill | None:
    """Return the look's fill light on the moving bodies, in camera coordinates, or None."""
    fill = look.fill
    if not fill:
        return None
    view = np.asarray(cam.view, float).reshape(4, 4).T
    d = view[:3, :3] @ np.asarray(fill["direction"], float)
    proj = np.asarray(cam.projection, float).reshape(4, 4).T
    c = look.camera
    return Fill(d / np.linalg.norm(d), float(fill["strength"]), float(c["near"]),
                float(c["far"]), (1 / proj[0, 0], 1 / proj[1, 1]))


def _visuals(client: int, bodies: Sequence[int],
             ) -> tuple[tuple[int, int, int, tuple[float, ...]], ...]:
    """Return every visual shape of the bodies: body, link, index on the link and colour."""
    out = []
    for body in bodies:
        count: dict[int, int] = {}
        for shape in p.getVisualShapeData(body, physicsClientId=client):
            link = int(shape[1])
            out.append((body, link, count.get(link, 0), tuple(float(v) for v in shape[7])))
            count[link] = count.get(link, 0) + 1
    return tuple(out)


def open_view(scene: Scene, width: int, height: int, renderer: str,
              model_dir: Path, look: str | None = None) -> View:
    """Open the clients a renderer needs; an EGL plugin that fails to load falls back to tiny."""
    chosen = scene.look(look)
    if renderer in ("egl", "tiny"):
        kin, loaded = _robot_client(scene, chosen, model_dir, renderer == "egl")
        cam = make_camera(kin.client, chosen, width, height, loaded)
        return View(cam.renderer_name, kin, cam, (kin.client,))
    if renderer != "fast":
        raise ValueError(f"unknown renderer {renderer!r}; valid: {', '.join(RENDERERS)}")
    bg_cam, lit, depth, ids, back_world, static_robot = _background(
        scene, chosen, width, height, model_dir)
    shadows = _shadows(chosen, scene, bg_cam, depth, ids, back_world)
    static = np.zeros((height, width), np.uint8)
    if shadows is not None:
        shadows.casters = tuple(BodyBounds.of(bg_cam.client, b, hull=True)
                                for b in (back_world.table, *back_world.scenery, static_robot))
        found = shadows.masks(bg_cam.client)
        if found is not None:
            cover, (x0, y0, x1, y1) = found
            static[y0:y1, x0:x1] = cover
    p.disconnect(bg_cam.client)
    lit8 = np.clip(lit + 0.5, 0, 255).astype(np.uint16)
    background = ((lit8 * (256 - static[..., None].astype(np.uint16))) >> 8).astype(np.uint8)
    kin, _ = _robot_client(scene, chosen, model_dir, False, part="moving")
    w = kin.world
    # Keep only the box: floor, walls, table and legs are in the background image.
    for body in (w.floor, w.table, *w.scenery):
        p.removeBody(body, physicsClientId=kin.client)
    kin.world = World(kin.client, -1, -1, w.obj)
    fg = make_camera(kin.client, chosen, width, height, False)
    bounds = (BodyBounds.of(kin.client, kin.robot.body), BodyBounds.of(kin.client, w.obj))
    if shadows is not None:
        # Per frame only what moves casts: the robot's moving links and the box.
        shadows.casters = tuple(BodyBounds.of(kin.client, b, hull=True)
                                for b in (kin.robot.body, w.obj))
    aa = chosen.antialias or {}
    camera = CompositeCamera(fg, background, depth, _light_kwargs(bg_cam, shadow=False), bounds,
                             shadows, lit8, static, _fill(chosen, fg), bool(aa.get("edges")),
                             _visuals(kin.client, (kin.robot.body, w.obj)))
    return View("fast", kin, camera, (kin.client,))
