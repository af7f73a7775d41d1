"""Contact sheets: one labelled row of sampled frames per clip, to check motions at a glance."""

from __future__ import annotations

import subprocess
from pathlib import Path

import imageio_ffmpeg
import numpy as np
from PIL import Image, ImageDraw, ImageFont

from sim.manifest import ClipRecord, load_manifest

LABEL_WIDTH = 300
LINE = 14
PAD = 4
BACKGROUND = (36, 38, 46)
INK = (235, 235, 235)


def frame_picks(total: int, count: int, span: tuple[int, int] | None = None) -> list[int]:
    """Return up to `count` frame numbers spread evenly over a clip or a span [start, end)."""
    first, end = span or (0, total)
    last = max(first, min(end, total) - 1)
    return sorted({first + round(i * (last - first) / max(count - 1, 1)) for i in range(count)})


def sample_frames(video: Path, total: int, count: int, width: int,
                  span: tuple[int, int] | None = None) -> list[np.ndarray]:
    """Decode `count` frames spread evenly over a clip (or a span of it), `width` px wide."""
    picks = frame_picks(total, count, span)
    select = "+".join(f"eq(n\\,{n})" for n in picks)
    cmd = [imageio_ffmpeg.get_ffmpeg_exe(), "-v", "error", "-i", str(video), "-vf",
           f"select={select},scale={width}:-2", "-fps_mode", "passthrough", "-f", "rawvideo",
           "-pix_fmt", "rgb24", "pipe:1"]
    out = subprocess.run(cmd, capture_output=True, check=False)
    if out.returncode:
        raise ValueError(f"{video}: cannot decode: {out.stderr.decode()[-300:]}")
    probe = subprocess.run([imageio_ffmpeg.get_ffmpeg_exe(), "-hide_banner", "-i", str(video)],
                           capture_output=True, text=True).stderr
    w, h = _scaled_size(probe, width)
    raw = np.frombuffer(out.stdout, dtype=np.uint8)
    n = raw.size // (w * h * 3)
    if n == 0:
        raise ValueError(f"{video}: no frames decoded")
    return list(raw[: n * w * h * 3].reshape(n, h, w, 3))


def _scaled_size(probe: str, width: int) -> tuple[int, int]:
    """Return the size ffmpeg's scale=width:-2 gives for the stream ffmpeg -i printed."""
    import re

    match = re.search(r"Video:.*?(\d{2,5})x(\d{2,5})", probe)
    if not match:
        raise ValueError("no video stream found")
    sw, sh = int(match.group(1)), int(match.group(2))
    h = int(round(sh * width / sw / 2)) * 2
    return width, max(h, 2)


def _label(clip: ClipRecord) -> list[str]:
    """Return the text lines that name a clip, most telling first."""
    if clip.kind == "rating":
        lines = [clip.id, f"{clip.property}: {clip.element} x{clip.repetitions}",
                 f"{clip.duration_s:.1f} s"]
        if clip.element_span is not None:
            a, b = clip.element_span
            lines.append(f"element only: {a / clip.fps:.1f}-{b / clip.fps:.1f} s")
        return lines
    if clip.kind == "recognition" and clip.plan:
        steps = [e["element"] + (f" x{e['repetitions']}" if e["repetitions"] > 1 else "")
                 for e in clip.plan.get("elements", []) if e.get("stage") != "transition"]
        return [clip.id, f"{clip.property}, ratio {clip.time_ratio:g}, {clip.duration_s:.1f} s",
                *_wrap(" > ".join(steps), 38)]
    return [clip.id, "default sequence", f"{clip.duration_s:.1f} s"]


def _wrap(text: str, width: int) -> list[str]:
    """Wrap text on spaces to lines of at most `width` characters."""
    lines, cur = [], ""
    for word in text.split(" "):
        if cur and len(cur) + 1 + len(word) > width:
            lines.append(cur)
            cur = word
        else:
            cur = f"{cur} {word}".strip()
    return [*lines, cur] if cur else lines


def contact_sheet(manifest_path: Path, output: Path, frames: int = 6,
                  thumb_width: int = 160) -> int:
    """Write a PNG with one row per clip of the manifest; return the row count."""
    manifest = load_manifest(manifest_path)
    font = ImageFont.load_default(size=12)
    rows: list[tuple[ClipRecord, list[np.ndarray]]] = []
    for clip in manifest.clips:
        total = clip.frames or max(1, int(round(clip.duration_s * clip.fps)))
        # A rating clip's pick and move look alike across clips: show its element.
        rows.append((clip, sample_frames(manifest.folder / clip.path, total, frames,
                                         thumb_width, clip.element_span)))
    thumb_h = max(f.shape[0] for _, fs in rows for f in fs)
    row_h = max(thumb_h, LINE * 4) + PAD
    sheet = Image.new("RGB", (LABEL_WIDTH + frames * (thumb_width + PAD) + PAD,
                              len(rows) * row_h + PAD), BACKGROUND)
    draw = ImageDraw.Draw(sheet)
    for r, (clip, fs) in enumerate(rows):
        y = PAD + r * row_h
        for i, line in enumerate(_label(clip)[: (row_h - PAD) // LINE]):
            draw.text((PAD, y + 1 + LINE * i), line, fill=INK, font=font)
        for i, f in enumerate(fs):
            sheet.paste(Image.fromarray(f), (LABEL_WIDTH + i * (thumb_width + PAD), y))
    output = Path(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(output)
    return len(rows)


def _clip_frames(manifest_folder: Path, clip: ClipRecord, frames: int,
                 thumb_width: int) -> list[np.ndarray]:
    """Return a clip's sampled frames (a rating clip's element only, when its span is known)."""
    total = clip.frames or max(1, int(round(clip.duration_s * clip.fps)))
    return sample_frames(manifest_folder / clip.path, total, frames, thumb_width,
                         clip.element_span)


def compare_sheet(left: Path, right: Path, output: Path, frames: int = 4,
                  thumb_width: int = 160, names: tuple[str, str] | None = None) -> int:
    """Write a PNG with, per clip both manifests hold, its frames from each side by side."""
    a, b = load_manifest(left), load_manifest(right)
    others = {c.id: c for c in b.clips}
    pairs = [(c, others[c.id]) for c in a.clips if c.id in others]
    if not pairs:
        raise ValueError(f"{left} and {right} share no clip id")
    names = names or (a.folder.name, b.folder.name)
    font = ImageFont.load_default(size=12)
    rows = [(x, _clip_frames(a.folder, x, frames, thumb_width),
             _clip_frames(b.folder, y, frames, thumb_width)) for x, y in pairs]
    thumb_h = max(f.shape[0] for _, fa, fb in rows for f in (*fa, *fb))
    row_h, gap = max(thumb_h, LINE * 4) + PAD, 3 * PAD
    half = frames * (thumb_width + PAD)
    sheet = Image.new("RGB", (LABEL_WIDTH + 2 * half + gap + PAD,
                              LINE + PAD + len(rows) * row_h + PAD), BACKGROUND)
    draw = ImageDraw.Draw(sheet)
    for i, name in enumerate(names):
        draw.text((LABEL_WIDTH + i * (half + gap), PAD), name, fill=INK, font=font)
    for r, (clip, fa, fb) in enumerate(rows):
        y = LINE + 2 * PAD + r * row_h
        for i, line in enumerate(_label(clip)[: (row_h - PAD) // LINE]):
            draw.text((PAD, y + 1 + LINE * i), line, fill=INK, font=font)
        for side, fs in enumerate((fa, fb)):
            for i, f in enumerate(fs):
                x = LABEL_WIDTH + side * (half + gap) + i * (thumb_width + PAD)
                sheet.paste(Image.fromarray(f), (x, y))
    output = Path(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(output)
    return len(rows)
