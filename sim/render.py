"""Render frames with PyBullet (EGL plugin, else TinyRenderer) and encode H.264 MP4 files."""

from __future__ import annotations

import os
import pkgutil
import subprocess
import tempfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import imageio_ffmpeg
import numpy as np
import pybullet as p

from sim.robot import quiet_stdout
from sim.scene import Look, Scene


@dataclass
class Camera:
    """Camera and light settings for getCameraImage, plus the chosen renderer."""

    client: int
    width: int
    height: int
    view: list[float]
    projection: list[float]
    renderer: int
    renderer_name: str
    light: dict[str, object]

    def frame(self) -> np.ndarray:
        """Render the current state to an RGB uint8 array (height, width, 3)."""
        kwargs: dict[str, object] = {}
        if self.renderer == p.ER_TINY_RENDERER or self.renderer_name == "egl":
            light = self.light
            kwargs = {
                "lightDirection": light["direction"], "lightColor": light["color"],
                "lightDistance": light["distance"], "shadow": int(bool(light["shadow"])),
                "lightAmbientCoeff": light["ambient"], "lightDiffuseCoeff": light["diffuse"],
                "lightSpecularCoeff": light["specular"],
            }
        img = p.getCameraImage(self.width, self.height, self.view, self.projection,
                               renderer=self.renderer, flags=p.ER_NO_SEGMENTATION_MASK,
                               physicsClientId=self.client, **kwargs)
        rgba = np.reshape(np.asarray(img[2], dtype=np.uint8), (self.height, self.width, 4))
        return np.ascontiguousarray(rgba[:, :, :3])


def enable_egl(client: int) -> bool:
    """Load PyBullet's EGL renderer plugin into the client; return whether it loaded."""
    if os.environ.get("PROPCOMM_RENDERER", "") == "tiny":
        return False
    loader = pkgutil.get_loader("eglRenderer")
    if loader is None:
        return False
    with quiet_stdout():
        plugin = p.loadPlugin(loader.get_filename(), "_eglRendererPlugin",  # type: ignore[attr-defined]
                              physicsClientId=client)
    return bool(plugin >= 0)


def make_camera(client: int, look: Look, width: int, height: int, egl: bool) -> Camera:
    """Set up the look's participant's-eye camera on EGL if loaded, else TinyRenderer."""
    cam = look.camera
    view = p.computeViewMatrix(cam["eye"], cam["target"], cam["up"], physicsClientId=client)
    proj = p.computeProjectionMatrixFOV(cam["fov_deg"], width / height, cam["near"], cam["far"],
                                        physicsClientId=client)
    renderer = p.ER_BULLET_HARDWARE_OPENGL if egl else p.ER_TINY_RENDERER
    return Camera(client, width, height, list(view), list(proj), renderer,
                  "egl" if egl else "tiny", look.key)


def encoder_params(scene: Scene) -> list[str]:
    """Return the ffmpeg output options every segment shares, so segments concatenate."""
    r = scene.render
    return ["-preset", str(r["preset"]), "-crf", str(r["crf"]), "-g", "60",
            "-bf", "0", "-movflags", "+faststart"]


def write_mp4(path: Path, frames: Iterator[np.ndarray] | Sequence[np.ndarray], width: int,
              height: int, fps: int, scene: Scene) -> int:
    """Encode RGB frames into an H.264 yuv420p MP4 and return the frame count."""
    if width % 2 or height % 2:
        raise ValueError(f"{path}: H.264 yuv420p needs an even width and height, "
                         f"got {width}x{height}")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.mp4")
    writer = imageio_ffmpeg.write_frames(
        str(tmp), (width, height), fps=fps, codec=scene.render["codec"],
        pix_fmt_out=scene.render["pixelformat"], quality=None,
        macro_block_size=macro_block(width, height, int(scene.render["macro_block_size"])),
        output_params=encoder_params(scene), ffmpeg_log_level="error",
    )
    writer.send(None)
    count = 0
    try:
        for frame in frames:
            writer.send(frame)
            count += 1
    finally:
        writer.close()
    if count == 0:
        tmp.unlink(missing_ok=True)
        raise ValueError(f"{path}: no frames to encode")
    tmp.replace(path)
    return count


def macro_block(width: int, height: int, preferred: int) -> int:
    """Return the scene's macro block size if the frame fits it, else 2 (never resize)."""
    # imageio scales frames up to a multiple of the block; yuv420p itself only needs 2.
    return preferred if width % preferred == 0 and height % preferred == 0 else 2


def concat_mp4(parts: Sequence[Path], out: Path) -> None:
    """Join MP4 segments with ffmpeg's concat demuxer without re-encoding."""
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile("w", suffix=".txt", delete=False) as listing:
        for part in parts:
            escaped = str(Path(part).resolve()).replace("'", "'\\''")
            listing.write(f"file '{escaped}'\n")
    tmp = out.with_name(f".{out.stem}.{os.getpid()}.tmp.mp4")
    try:
        cmd = [imageio_ffmpeg.get_ffmpeg_exe(), "-y", "-loglevel", "error", "-f", "concat",
               "-safe", "0", "-i", listing.name, "-c", "copy", "-movflags", "+faststart",
               str(tmp)]
        subprocess.run(cmd, check=True, capture_output=True)
        tmp.replace(out)
    except subprocess.CalledProcessError as exc:
        detail = exc.stderr.decode()[-400:]
        raise RuntimeError(f"ffmpeg concat into {out} failed: {detail}") from exc
    finally:
        Path(listing.name).unlink(missing_ok=True)


def write_png(path: Path, frame: np.ndarray) -> None:
    """Write an RGB frame as PNG."""
    import matplotlib.image

    path.parent.mkdir(parents=True, exist_ok=True)
    matplotlib.image.imsave(path, frame)


def probe(path: Path) -> dict[str, object]:
    """Decode an MP4 and return frame count, size, fps and codec from ffmpeg's metadata."""
    reader = imageio_ffmpeg.read_frames(str(path))
    meta = next(reader)
    frames = sum(1 for _ in reader)
    out = subprocess.run([imageio_ffmpeg.get_ffmpeg_exe(), "-hide_banner", "-i", str(path)],
                         capture_output=True, text=True)
    stream = next((ln for ln in out.stderr.splitlines() if "Video:" in ln), "")
    return {"frames": frames, "size": tuple(meta["size"]), "fps": meta["fps"],
            "codec": meta.get("codec", ""), "stream": stream.strip()}
