"""Build a clip set: render missing segments, join them into clips, write the manifest."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from sim.clips import ClipJob
from sim.manifest import ClipRecord, ManifestError, load_manifest, write_manifest
from sim.parallel import RenderReport, describe_failures, ensure_segments
from sim.render import concat_mp4, sha256_file
from sim.segments import KeyContext, RenderSettings, SegmentCache, SegmentSpec


class RenderFailed(RuntimeError):
    """Some segments could not be rendered; the message lists them."""


@dataclass(frozen=True)
class SetResult:
    """What building a set did."""

    manifest: Path
    clips: int
    clips_joined: int
    clips_reused: int
    report: RenderReport
    skipped: tuple[str, ...]


def _previous(out: Path) -> dict[str, ClipRecord]:
    """Return the clips of an existing, still valid manifest in out (else nothing)."""
    path = out / "manifest.json"
    if not path.exists():
        return {}
    try:
        return {c.id: c for c in load_manifest(path).clips}
    except (ManifestError, OSError, json.JSONDecodeError):
        return {}


def _remove_stale(out: Path, old: dict[str, ClipRecord], new: list[ClipRecord]) -> None:
    """Delete the files of clips the previous manifest listed and the new one does not."""
    keep = {name for c in new for name in (c.path, c.poster) if name}
    for clip in old.values():
        for name in (clip.path, clip.poster):
            if name and name not in keep:
                (out / name).unlink(missing_ok=True)


def _join(parts: Sequence[Path], target: Path) -> None:
    """Concatenate segments without re-encoding (a single segment is copied)."""
    if len(parts) == 1:
        tmp = target.with_name(f".{target.name}.tmp")
        shutil.copyfile(parts[0], tmp)
        tmp.replace(target)
    else:
        concat_mp4(parts, target)


def _element_span(ctx: KeyContext, job: ClipJob,
                  frames: Sequence[int]) -> tuple[int, int] | None:
    """Return the frames [start, end) of a rating clip's rated element, else None."""
    if job.kind != "rating" or job.element is None:
        return None
    motion = ctx.catalogue.motion(job.element).id
    start = 0
    for spec, n in zip(job.segments, frames, strict=True):
        # The defaults (grasp from middle, move) are rated in place of their own stage.
        if spec.motion == motion and not spec.transition:
            return (start, start + n)
        start += n
    return None


def build_set(jobs: Sequence[ClipJob], out: Path, set_name: str, settings: RenderSettings,
              workers: int | None = None, scheduler: str | None = None,
              cache: SegmentCache | None = None, allow_missing: bool = False,
              cost: Callable[[SegmentSpec], float] | None = None,
              progress: bool = True) -> SetResult:
    """Render and assemble every job into out/<id>.mp4 + .png and out/manifest.json."""
    out = Path(out)
    cache = cache or SegmentCache()
    ctx = KeyContext(settings)
    keys = {job.id: [ctx.key(s) for s in job.segments] for job in jobs}
    specs = [s for job in jobs for s in job.segments]
    report = ensure_segments(specs, settings, cache, workers, scheduler, cost, progress)
    skipped = tuple(j.id for j in jobs if any(k in report.failed for k in keys[j.id]))
    if report.failed and not allow_missing:
        raise RenderFailed(f"{len(report.failed)} segment(s) could not be rendered, so "
                           f"{len(skipped)} clip(s) cannot be made; nothing was written to "
                           f"{out}:\n{describe_failures(report)}")
    old = _previous(out)
    out.mkdir(parents=True, exist_ok=True)
    records: list[ClipRecord] = []
    joined = reused = 0
    made: dict[tuple[str, ...], Path] = {}
    todo = [j for j in jobs if j.id not in skipped]
    if not todo:
        raise RenderFailed(f"no clip could be made:\n{describe_failures(report)}")
    for job in tqdm(todo, desc="clips", unit="clip", disable=not progress):
        seq = tuple(keys[job.id])
        segs = [report.segments[k] for k in seq]
        video, poster = out / f"{job.id}.mp4", out / f"{job.id}.png"
        prev = old.get(job.id)
        if (prev is not None and prev.segments == seq and video.is_file()
                and poster.is_file()):
            digest = prev.sha256
            reused += 1
        else:
            if seq in made:
                shutil.copyfile(made[seq], video)
            else:
                _join([s.path for s in segs], video)
                joined += 1
            shutil.copyfile(segs[0].poster, poster)
            digest = sha256_file(video)
        made.setdefault(seq, video)
        frames = sum(s.frames for s in segs)
        span = _element_span(ctx, job, [s.frames for s in segs])
        records.append(ClipRecord(
            id=job.id, kind=job.kind, property=job.property, element=job.element,
            repetitions=job.repetitions, time_ratio=job.time_ratio, plan=job.plan,
            duration_s=round(frames / settings.fps, 4), width=settings.width,
            height=settings.height, fps=settings.fps, sha256=digest, path=video.name,
            poster=poster.name, segments=seq, frames=frames, element_span=span))
    manifest = write_manifest(out / "manifest.json", set_name, records)
    _remove_stale(out, old, records)
    return SetResult(manifest, len(records), joined, reused, report, skipped)
