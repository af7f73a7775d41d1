"""Import a lab's own filmed clips: probe, check against the plan, transcode, write a manifest."""

from __future__ import annotations

import csv
import re
import shutil
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import click
import imageio_ffmpeg

from planner.common.files import sha256_file
from sim.clips import ClipJob, CompositionError, familiarisation_job, rating_jobs, recognition_job
from sim.manifest import ClipRecord, write_manifest

#: How far a filmed clip's length may be from the plan's, as a fraction of the plan's.
LENGTH_TOLERANCE = 0.15
COLUMNS = ("file", "kind", "property", "element", "repetitions", "time_ratio")
KINDS = ("rating", "recognition", "familiarisation")


class FilmImportError(ValueError):
    """A row of the map cannot be imported; the message names the file and what is wrong."""


@dataclass(frozen=True)
class Probe:
    """What ffmpeg reports about a video file."""

    duration_s: float
    width: int
    height: int


@dataclass(frozen=True)
class Row:
    """One checked row of the map: the source video and the clip it is."""

    line: int
    video: Path
    job: ClipJob
    expected_s: float
    probe: Probe
    #: Planned seconds of each segment, in order (to place the rated element in the film).
    segment_s: tuple[float, ...]


def probe(path: Path) -> Probe:
    """Return a video's duration and frame size, or raise naming the file."""
    if not path.is_file():
        raise FilmImportError(f"{path}: no such video file")
    out = subprocess.run([imageio_ffmpeg.get_ffmpeg_exe(), "-hide_banner", "-i", str(path)],
                         capture_output=True, text=True)
    length = re.search(r"Duration: (\d+):(\d\d):(\d\d(?:\.\d+)?)", out.stderr)
    stream = re.search(r"Stream #.*Video: .*?(\d{2,5})x(\d{2,5})", out.stderr)
    if not length or not stream:
        detail = out.stderr.strip().splitlines()[-1] if out.stderr.strip() else "no output"
        raise FilmImportError(f"{path}: not a readable video ({detail})")
    h, m, s = length.groups()
    seconds = int(h) * 3600 + int(m) * 60 + float(s)
    if seconds <= 0:
        raise FilmImportError(f"{path}: the video has no length")
    return Probe(seconds, int(stream.group(1)), int(stream.group(2)))


def _number(text: str, what: str, where: str, kind: type) -> Any:
    """Parse a number cell, naming the row on failure."""
    try:
        return kind(text)
    except ValueError:
        raise FilmImportError(f"{where}: {what} must be a number, got {text!r}") from None


def _job(cells: dict[str, str], where: str, folder: Path, context: Any) -> ClipJob:
    """Return the clip a row describes, checked against the catalogue and utility table."""
    from planner.common.method import PROPERTIES
    from planner.generator import plan_sequence
    from planner.plan import load_plan

    catalogue, timings, table = context
    kind, prop = cells.get("kind", "").strip(), cells.get("property", "").strip()
    if kind not in KINDS:
        raise FilmImportError(f"{where}: kind must be one of {', '.join(KINDS)}, got {kind!r}")
    if kind == "familiarisation":
        return familiarisation_job(catalogue, timings)
    if prop not in PROPERTIES:
        raise FilmImportError(f"{where}: unknown property {prop!r}; valid: {', '.join(PROPERTIES)}")
    if kind == "rating":
        element = cells.get("element", "").strip()
        reps = _number(cells.get("repetitions", "").strip(), "repetitions", where, int)
        try:
            jobs = rating_jobs(catalogue, table, timings, [prop], [element], [reps])
        except (CompositionError, ValueError) as exc:
            raise FilmImportError(f"{where}: {exc}") from None
        return jobs[0]
    ratio = _number(cells.get("time_ratio", "").strip(), "time_ratio", where, float)
    plan_cell = (cells.get("plan") or "").strip()
    try:
        if plan_cell:
            plan = load_plan(folder / plan_cell, catalogue)
            if plan.property != prop or abs(plan.time_ratio - ratio) > 1e-9:
                raise FilmImportError(f"{where}: plan {plan_cell} is for {plan.property} at ratio "
                                   f"{plan.time_ratio:g}, the row says {prop} at {ratio:g}")
        else:
            plan = plan_sequence(prop, ratio, catalogue=catalogue, timings=timings,
                                 utilities=table)
        return recognition_job(catalogue, plan)
    except FilmImportError:
        raise
    except ValueError as exc:
        raise FilmImportError(f"{where}: {exc}") from None


def read_map(path: Path, utilities: str | None = None) -> list[Row]:
    """Read and check every row of the map (videos probed), before anything is written."""
    from sim.clipset import _inputs, segment_cost

    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise FilmImportError(f"{path}: cannot read the map: {exc}") from None
    reader = csv.DictReader(text.splitlines())
    missing = [c for c in ("file", "kind", "property") if c not in (reader.fieldnames or [])]
    if missing:
        raise FilmImportError(f"{path}: missing column(s) {', '.join(missing)}; the map has "
                           f"{', '.join(COLUMNS)} (and optionally plan)")
    context = _inputs(utilities)
    catalogue, timings, _ = context
    cost = segment_cost(timings, catalogue)
    rows: list[Row] = []
    seen: dict[str, int] = {}
    for line, cells in enumerate(reader, start=2):
        name = (cells.get("file") or "").strip()
        where = f"{path}:{line} ({name or 'no file'})"
        if not name:
            raise FilmImportError(f"{where}: the file cell is empty")
        video = (path.parent / name).resolve()
        job = _job(cells, where, path.parent, context)
        if job.id in seen:
            raise FilmImportError(f"{where}: the same clip as line {seen[job.id]} ({job.id})")
        seen[job.id] = line
        parts = tuple(cost(s) for s in job.segments)
        info = probe(video)
        expected = sum(parts)
        off = abs(info.duration_s - expected) / expected
        if off > LENGTH_TOLERANCE:
            what = "the element's full pick-and-move" if job.kind == "rating" else "the plan"
            raise FilmImportError(
                f"{video}: {info.duration_s:.2f} s long, {off:.0%} off {what} "
                f"({expected:.2f} s for {job.id}); at most {LENGTH_TOLERANCE:.0%} is accepted")
        rows.append(Row(line, video, job, expected, info, parts))
    if not rows:
        raise FilmImportError(f"{path}: the map lists no clips")
    return rows


def transcode(src: Path, dst: Path, width: int, height: int, fps: int) -> None:
    """Write src as H.264 yuv420p with faststart at width x height (letterboxed) and fps."""
    scale = (f"scale={width}:{height}:force_original_aspect_ratio=decrease,"
             f"pad={width}:{height}:(ow-iw)/2:(oh-ih)/2,setsar=1,fps={fps},format=yuv420p")
    cmd = [imageio_ffmpeg.get_ffmpeg_exe(), "-y", "-v", "error", "-i", str(src), "-vf", scale,
           "-c:v", "libx264", "-preset", "veryfast", "-crf", "20", "-pix_fmt", "yuv420p",
           "-movflags", "+faststart", "-an", str(dst)]
    out = subprocess.run(cmd, capture_output=True, text=True)
    if out.returncode:
        raise FilmImportError(f"{src}: cannot transcode: {out.stderr.strip()[-300:]}")


def poster(video: Path, dst: Path) -> None:
    """Write a video's first frame as PNG (the frame the participant sees before playing)."""
    cmd = [imageio_ffmpeg.get_ffmpeg_exe(), "-y", "-v", "error", "-i", str(video),
           "-frames:v", "1", str(dst)]
    out = subprocess.run(cmd, capture_output=True, text=True)
    if out.returncode or not dst.is_file():
        raise FilmImportError(f"{video}: cannot write a poster: {out.stderr.strip()[-300:]}")


def _span(row: Row, frames: int, catalogue: Any) -> tuple[int, int] | None:
    """Return the frames of a filmed rating clip's element, placed by the planned timing."""
    if row.job.kind != "rating" or row.job.element is None:
        return None
    motion = catalogue.motion(row.job.element).id
    start = 0.0
    for spec, seconds in zip(row.job.segments, row.segment_s, strict=True):
        if spec.motion == motion and not spec.transition:
            a = int(round(start / row.expected_s * frames))
            b = int(round((start + seconds) / row.expected_s * frames))
            return (min(a, frames - 1), max(min(b, frames), min(a, frames - 1) + 1))
        start += seconds
    return None


def import_clips(map_path: Path, out: Path, width: int, height: int, fps: int,
                 utilities: str | None = None, set_name: str | None = None) -> Path:
    """Import every clip the map lists into out/ and write out/manifest.json; return it."""
    from planner.catalogue import load_catalogue

    rows = read_map(map_path, utilities)
    catalogue = load_catalogue()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    work = out / ".import"
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir()
    records = []
    try:
        for row in rows:
            video, still = work / f"{row.job.id}.mp4", work / f"{row.job.id}.png"
            transcode(row.video, video, width, height, fps)
            poster(video, still)
            frames, seconds = imageio_ffmpeg.count_frames_and_secs(str(video))
            records.append((row, frames, seconds))
        for made in work.iterdir():
            made.replace(out / made.name)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    clips = [_record(row, frames, seconds, out, width, height, fps, catalogue)
             for row, frames, seconds in records]
    kinds = {r.job.kind for r in rows} - {"familiarisation"}
    name = set_name or (kinds.pop() if len(kinds) == 1 else "filmed")
    return write_manifest(out / "manifest.json", name, clips)


def _record(row: Row, frames: int, seconds: float, out: Path, width: int, height: int,
            fps: int, catalogue: Any) -> ClipRecord:
    """Return the manifest record of an imported clip."""
    job = row.job
    return ClipRecord(
        id=job.id, kind=job.kind, property=job.property, element=job.element,
        repetitions=job.repetitions, time_ratio=job.time_ratio, plan=job.plan,
        duration_s=round(frames / fps, 4) if frames else round(seconds, 4), width=width,
        height=height, fps=fps, sha256=sha256_file(out / f"{job.id}.mp4"),
        path=f"{job.id}.mp4", poster=f"{job.id}.png", frames=frames or None,
        element_span=_span(row, frames, catalogue) if frames else None, source="filmed")


@click.group()
def clips() -> None:
    """Bring a lab's own filmed clips into a clip set a study runs on."""


@clips.command("import")
@click.option("--map", "map_path", required=True,
              type=click.Path(dir_okay=False, exists=True, path_type=Path),
              help="CSV with file, kind, property, element, repetitions, time_ratio "
                   "(and optionally plan); files are relative to the CSV.")
@click.option("--out", "out", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Folder for the transcoded clips, posters and manifest.json.")
@click.option("--width", type=int, help="Frame width (default: the scene's, 640).")
@click.option("--height", type=int, help="Frame height (default: the scene's, 360).")
@click.option("--fps", type=int, help="Frames per second (default: the scene's, 30).")
@click.option("--utilities", metavar="FILE",
              help="Utility table naming the rated elements and planning the recognition "
                   "rows (default: active, else Table II).")
def import_cmd(map_path: Path, out: Path, width: int | None, height: int | None,
               fps: int | None, utilities: str | None) -> None:
    """Probe, check and transcode filmed clips and write a clip manifest for a study."""
    from sim.segments import default_settings

    try:
        s = default_settings(width, height, fps)
        manifest = import_clips(map_path, out, s.width, s.height, s.fps, utilities)
    except ValueError as exc:
        raise click.ClickException(f"nothing imported: {exc}") from None
    click.echo(f"{manifest}: imported {sum(1 for _ in _lines(map_path))} filmed clips at "
               f"{s.width}x{s.height}, {s.fps} fps")


def _lines(path: Path) -> Sequence[dict[str, str]]:
    """Return the map's rows."""
    return list(csv.DictReader(path.read_text(encoding="utf-8-sig").splitlines()))
