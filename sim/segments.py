"""Render each motion, repetition count and transition once, as a content-keyed MP4 segment."""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from planner.catalogue import Catalogue, load_catalogue
from planner.common.files import atomic_write_bytes, atomic_write_text
from planner.common.instance import instance_dir
from sim.motions import MotionData, load_motion_data
from sim.render_model import CELL_M, MESH_VERSION
from sim.scene import Scene, load_scene

#: Bump when the way frames are sampled or encoded changes, so old segments are not reused.
RENDER_VERSION = 1
#: Seconds the last frame of a clip is held, so the box is seen resting at the goal.
TAIL_S = 0.5
#: Fastest playback a clip may be rendered at (simulated participants watch at this pace).
MAX_PLAYBACK_SPEED = 100.0
_ROOT = Path(__file__).resolve().parent.parent
#: sim modules that only compose, check or write clips and never change a segment's frames;
#: every other module (execution, kinematics, trajectories, view, scene) enters the key, so
#: a new module that moves the robot is covered without being listed.
_NOT_FRAMES = frozenset({"__init__", "cli", "clips", "clipset", "contact_sheet", "filmed",
                         "manifest", "measure", "parallel", "render_cli", "export_motion",
                         "segments"})
_CODE = tuple(sorted(f"sim/{f.name}" for f in (_ROOT / "sim").glob("*.py")
                     if f.stem not in _NOT_FRAMES))


@dataclass(frozen=True)
class SegmentSpec:
    """One piece of a clip: a motion at a repetition count, or a regrasp, from a hold."""

    motion: str
    repetitions: int
    hold_in: str
    hold_out: str
    transition: bool = False
    terminal: bool = False

    @property
    def label(self) -> str:
        """Return a short human-readable name."""
        reps = "" if self.transition else f" x{self.repetitions}"
        tail = " (end)" if self.terminal else ""
        return f"{self.motion}{reps} from {self.hold_in}{tail}"


@dataclass(frozen=True)
class RenderSettings:
    """Everything a render depends on that is not motion data: files, size and rate."""

    width: int
    height: int
    fps: int
    renderer: str = "fast"
    scene_path: str | None = None
    motions_path: str | None = None
    catalogue_path: str | None = None
    #: Clip seconds per motion second, inverted: 2 shows the same motion in half the time.
    playback_speed: float = 1.0
    #: The scene's look (room, camera, lights); None: the scene's default.
    look: str | None = None

    def __post_init__(self) -> None:
        for name in ("width", "height", "fps"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"render setting {name!r} must be a positive integer, "
                                 f"got {value!r}")
        if self.width % 2 or self.height % 2:
            raise ValueError(f"H.264 yuv420p needs an even width and height, got "
                             f"{self.width}x{self.height}")
        if self.fps > 120:
            raise ValueError(f"render setting 'fps' must be at most 120, got {self.fps}")
        speed = self.playback_speed
        if isinstance(speed, bool) or not isinstance(speed, int | float) or not (
                math.isfinite(speed) and 0 < speed <= MAX_PLAYBACK_SPEED):
            raise ValueError(f"render setting 'playback_speed' must be a number in "
                             f"(0, {MAX_PLAYBACK_SPEED:g}], got {speed!r}")
        from sim.view import RENDERERS

        if self.renderer not in RENDERERS[1:]:
            raise ValueError(f"render setting 'renderer' must be one of {list(RENDERERS[1:])}, "
                             f"got {self.renderer!r}")


def default_settings(width: int | None = None, height: int | None = None,
                     fps: int | None = None, renderer: str | None = None,
                     scene: Scene | None = None,
                     playback_speed: float = 1.0, look: str | None = None) -> RenderSettings:
    """Return render settings, filling what is not given from the scene's render section."""
    from sim.view import chosen_renderer

    scene = scene or load_scene()
    r = scene.render
    return RenderSettings(int(width or r["width"]), int(height or r["height"]),
                          int(fps or r["fps"]), chosen_renderer(scene, renderer),
                          playback_speed=float(playback_speed), look=scene.look(look).name)


def _sha(obj: Any) -> str:
    """Return the sha256 of an object's canonical JSON."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


@dataclass
class KeyContext:
    """The loaded inputs segment keys are computed from (cheap: no simulator is started)."""

    settings: RenderSettings
    scene: Scene = field(init=False)
    motions: MotionData = field(init=False)
    catalogue: Catalogue = field(init=False)

    def __post_init__(self) -> None:
        s = self.settings
        self.scene = load_scene(Path(s.scene_path) if s.scene_path else None)
        self.motions = load_motion_data(Path(s.motions_path) if s.motions_path else None)
        self.catalogue = load_catalogue(s.catalogue_path)

    @cached_property
    def shared(self) -> str:
        """Return the hash of the inputs every segment shares."""
        from sim.robot import urdf_hash

        code = {name: hashlib.sha256((_ROOT / name).read_bytes()).hexdigest()
                for name in _CODE if (_ROOT / name).exists()}
        s = self.settings
        # The look (room, lights, camera, shadows) decides every pixel: it is in the key.
        shared = {"version": RENDER_VERSION, "robot": urdf_hash(),
                  "scene": self.scene.digest(), "look": self.scene.look(s.look).digest(),
                  "code": code,
                  "size": [s.width, s.height], "fps": s.fps, "renderer": s.renderer,
                  "mesh": [MESH_VERSION, CELL_M]}
        # Only a changed speed enters the key, so segments cached at normal speed stay valid.
        if s.playback_speed != 1:
            shared["playback_speed"] = s.playback_speed
        return _sha(shared)

    def key(self, spec: SegmentSpec) -> str:
        """Return the content hash of a segment."""
        if spec.transition:
            t = next((t for t in self.catalogue.transitions if t.id == spec.motion), None)
            if t is None:
                raise ValueError(f"unknown transition {spec.motion!r}")
            entry: dict[str, Any] = {"from": t.from_hold, "to": t.to_hold}
            names: list[str] = []
        else:
            m = self.catalogue.motion(spec.motion)
            entry = {"stage": m.stage, "hold_in": m.hold_in, "hold_out": m.hold_out,
                     "subgoals": asdict(m.subgoals)}
            names = [n for n, _, _ in m.subgoals.expand(spec.repetitions)]
        return _sha({"shared": self.shared, "spec": asdict(spec), "catalogue": entry,
                     "data": self.motions.digest_for(spec.motion, names)})


@dataclass(frozen=True)
class Segment:
    """A rendered segment in the cache."""

    key: str
    path: Path
    poster: Path
    frames: int
    duration_s: float


class SegmentCache:
    """Segments stored as <key>.mp4 + <key>.png + <key>.json under one folder."""

    def __init__(self, root: Path | None = None) -> None:
        self.root = Path(root) if root else instance_dir() / "cache" / "segments"

    def paths(self, key: str) -> tuple[Path, Path, Path]:
        """Return the video, poster and metadata paths of a key."""
        folder = self.root / key[:2]
        return folder / f"{key}.mp4", folder / f"{key}.png", folder / f"{key}.json"

    def get(self, key: str) -> Segment | None:
        """Return the cached segment, or None if any of its files is missing or unreadable."""
        video, poster, meta = self.paths(key)
        try:
            info = json.loads(meta.read_text())
        except (OSError, json.JSONDecodeError):
            return None
        if not (video.is_file() and poster.is_file()):
            return None
        if info.get("size") != video.stat().st_size:
            return None
        return Segment(key, video, poster, int(info["frames"]), float(info["duration_s"]))

    def put_meta(self, key: str, spec: SegmentSpec, frames: int, fps: int,
                 sim_duration_s: float) -> Segment:
        """Record a segment whose video and poster were written; the metadata goes last."""
        video, poster, meta = self.paths(key)
        info = {"spec": asdict(spec), "frames": frames, "fps": fps,
                "duration_s": frames / fps, "sim_duration_s": sim_duration_s,
                "size": video.stat().st_size}
        atomic_write_text(meta, json.dumps(info, indent=1))
        return Segment(key, video, poster, frames, frames / fps)

    def put_bytes(self, key: str, spec: SegmentSpec, video_bytes: bytes, poster_bytes: bytes,
                  frames: int, fps: int, sim_duration_s: float) -> Segment:
        """Store a segment rendered elsewhere (a Dask worker) from its bytes."""
        video, poster, _ = self.paths(key)
        for path, data in ((video, video_bytes), (poster, poster_bytes)):
            atomic_write_bytes(path, data)
        return self.put_meta(key, spec, frames, fps, sim_duration_s)


def frame_indices(duration_s: float, samples: int, sim_fps: float, fps: int,
                  terminal: bool, playback_speed: float = 1.0) -> list[int]:
    """Return which trajectory samples to show at the output rate.

    A segment shows [0, duration) so the next one starts with its end state; the last
    segment of a clip also shows its final state and holds it for TAIL_S. At a playback
    speed S, frame k shows motion time k * S / fps, so the clip (tail included) takes 1/S
    of the time.
    """
    n = max(1, int(np.ceil(duration_s * fps / playback_speed - 1e-9)))
    idx = [min(int(round(k * playback_speed / fps * sim_fps)), samples - 1) for k in range(n)]
    if terminal:
        idx += [samples - 1] * (1 + int(round(TAIL_S * fps / playback_speed)))
    return idx


class SegmentRenderer:
    """A planning client with the Executor plus a render view: renders segments."""

    def __init__(self, settings: RenderSettings) -> None:
        from sim.execute import Executor
        from sim.kinematics import Kinematics
        from sim.view import open_view

        self.settings = settings
        self.ctx = KeyContext(settings)
        models = instance_dir() / "cache" / "models"
        # Planning runs on the full model; the view shows a copy with pixel-sized meshes.
        self.kin = Kinematics.create(models, self.ctx.scene)
        self.executor = Executor(self.kin, self.ctx.motions, self.ctx.catalogue)
        self.view = open_view(self.ctx.scene, settings.width, settings.height,
                              settings.renderer, models, settings.look)

    @property
    def renderer_name(self) -> str:
        """Return the renderer actually drawing: fast, egl or tiny."""
        return self.view.name

    def close(self) -> None:
        """Disconnect the PyBullet clients."""
        self.view.close()
        self.kin.close()

    def execute(self, spec: SegmentSpec) -> Any:
        """Plan the segment's motion from its canonical start state."""
        if spec.transition:
            t = next(t for t in self.ctx.catalogue.transitions if t.id == spec.motion)
            return self.executor.run_transition(t.from_hold, t.to_hold)
        return self.executor.run_motion(spec.motion, spec.repetitions, spec.hold_in)

    def frames(self, spec: SegmentSpec) -> tuple[Iterator[np.ndarray], int, float]:
        """Return a frame iterator, its length and the simulated duration of a segment."""
        ex = self.execute(spec)
        traj = ex.trajectory
        idx = frame_indices(ex.duration_s, len(traj.times), 1.0 / traj.dt,
                            self.settings.fps, spec.terminal, self.settings.playback_speed)

        frames = self.view.frames(traj.positions, ex.object_poses, idx)
        return frames, len(idx), float(ex.duration_s)

    def render(self, spec: SegmentSpec, video: Path, poster: Path) -> tuple[int, float]:
        """Render a segment into a video and its first frame into a poster PNG."""
        from sim.render import write_mp4, write_png

        frames, _, sim_s = self.frames(spec)
        first: list[np.ndarray] = []

        def keep_first() -> Iterator[np.ndarray]:
            for f in frames:
                if not first:
                    first.append(f)
                yield f

        s = self.settings
        count = write_mp4(video, keep_first(), s.width, s.height, s.fps, self.ctx.scene)
        write_png(poster, first[0])
        return count, sim_s

    def render_into(self, cache: SegmentCache, spec: SegmentSpec, key: str) -> Segment:
        """Render a segment straight into the cache."""
        video, poster, _ = cache.paths(key)
        count, sim_s = self.render(spec, video, poster)
        return cache.put_meta(key, spec, count, self.settings.fps, sim_s)
