"""Build a clip set: render missing segments, join them into clips, write the manifest."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from tqdm import tqdm

from planner.common.files import sha256_file
from planner.common.method import DEFAULT_RATIOS
from sim.clips import ClipJob
from sim.manifest import ClipRecord, ManifestError, load_manifest, write_manifest
from sim.parallel import RenderReport, describe_failures, ensure_segments
from sim.render import concat_mp4, write_mp4
from sim.segments import KeyContext, RenderSettings, Segment, SegmentCache, SegmentSpec

if TYPE_CHECKING:
    from planner.catalogue import Catalogue
    from planner.plan import Plan
    from planner.recognition import RecognitionModel
    from planner.timings import Timings
    from planner.utilities import UtilityTable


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
    #: For a recognition set: the plans its clips show.
    plans: tuple[Plan, ...] = ()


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


def _blind_padding(jobs: Sequence[ClipJob], frames: dict[str, int]) -> dict[str, int]:
    """Return the still frames each recognition clip needs to last as long as its ratio's longest.

    A plan's length is a public function of the property and the time ratio (anyone can run
    the planner), so clips of one ratio that differ in length would tell a participant which
    property each shows; held on their final state to one length, they tell nothing.
    """
    longest: dict[float, int] = {}
    for job in jobs:
        if job.kind == "recognition" and job.time_ratio is not None:
            longest[job.time_ratio] = max(longest.get(job.time_ratio, 0), frames[job.id])
    return {job.id: longest[job.time_ratio] - frames[job.id] for job in jobs
            if job.kind == "recognition" and job.time_ratio is not None
            and longest[job.time_ratio] > frames[job.id]}


def _still(cache: SegmentCache, last: Segment, count: int, settings: RenderSettings,
           ctx: KeyContext) -> Path:
    """Return a cached MP4 of `count` copies of segment `last`'s final frame."""
    path = cache.root / "stills" / f"still-{last.key}-{count}.mp4"
    if not path.is_file():
        import imageio_ffmpeg

        final = None
        reader = imageio_ffmpeg.read_frames(str(last.path))
        meta = next(reader)
        for raw in reader:
            final = raw
        if final is None:
            raise RenderFailed(f"segment {last.path} has no frames to hold")
        w, h = meta["size"]
        frame = np.frombuffer(final, dtype=np.uint8).reshape(h, w, 3)
        write_mp4(path, [frame] * count, settings.width, settings.height, settings.fps,
                  ctx.scene)
    return path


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


@dataclass
class _Assembly:
    """Writes a set's clips from rendered segments, reusing clips that have not changed."""

    out: Path
    report: RenderReport
    cache: SegmentCache
    settings: RenderSettings
    ctx: KeyContext
    old: dict[str, ClipRecord]
    #: Clips written in this build by segment sequence: a second clip of the same is a copy.
    made: dict[tuple[str, ...], Path] = field(default_factory=dict)
    joined: int = 0
    reused: int = 0

    def clip(self, job: ClipJob, keys: Sequence[str], pad: int) -> ClipRecord:
        """Write (or keep) one clip's video and poster and return its record."""
        seq = tuple(keys)
        segs = [self.report.segments[k] for k in seq]
        parts = [s.path for s in segs]
        if pad:
            still = _still(self.cache, segs[-1], pad, self.settings, self.ctx)
            seq, parts = (*seq, still.stem), [*parts, still]
        video, poster = self.out / f"{job.id}.mp4", self.out / f"{job.id}.png"
        prev = self.old.get(job.id)
        if (prev is not None and prev.segments == seq and video.is_file()
                and poster.is_file()):
            digest = prev.sha256
            self.reused += 1
        else:
            if seq in self.made:
                shutil.copyfile(self.made[seq], video)
            else:
                _join(parts, video)
                self.joined += 1
            shutil.copyfile(segs[0].poster, poster)
            digest = sha256_file(video)
        self.made.setdefault(seq, video)
        frames = sum(s.frames for s in segs) + pad
        s = self.settings
        return ClipRecord(
            id=job.id, kind=job.kind, property=job.property, element=job.element,
            repetitions=job.repetitions, time_ratio=job.time_ratio, plan=job.plan,
            duration_s=round(frames / s.fps, 4), width=s.width, height=s.height, fps=s.fps,
            sha256=digest, path=video.name, poster=poster.name, segments=seq, frames=frames,
            element_span=_element_span(self.ctx, job, [g.frames for g in segs]),
            playback_speed=s.playback_speed)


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
    todo = [j for j in jobs if j.id not in skipped]
    if not todo:
        raise RenderFailed(f"no clip could be made:\n{describe_failures(report)}")
    pads = _blind_padding(todo, {j.id: sum(report.segments[k].frames for k in keys[j.id])
                                 for j in todo})
    assembly = _Assembly(out, report, cache, settings, ctx, old)
    records = [assembly.clip(job, keys[job.id], pads.get(job.id, 0))
               for job in tqdm(todo, desc="clips", unit="clip", disable=not progress)]
    manifest = write_manifest(out / "manifest.json", set_name, records)
    _remove_stale(out, old, records)
    return SetResult(manifest, len(records), assembly.joined, assembly.reused, report,
                     skipped)


# --- whole sets from the planner's data, for the CLI and the loop ---------------------------

def segment_cost(timings: Timings, catalogue: Catalogue) -> Callable[[SegmentSpec], float]:
    """Return a segment's expected duration from the timings, for scheduling."""
    def cost(spec: SegmentSpec) -> float:
        try:
            if spec.transition:
                return float(timings.transition(spec.hold_in, spec.hold_out))
            return float(timings.duration(catalogue.motion(spec.motion).name, spec.repetitions))
        except ValueError:
            return 0.0
    return cost


def _inputs(utilities: UtilityTable | Path | str | None,
            ) -> tuple[Catalogue, Timings, UtilityTable]:
    """Load catalogue, timings and the utility table (given, FILE, else active/Table II)."""
    from planner.catalogue import load_catalogue
    from planner.timings import load_timings
    from planner.utilities import UtilityTable, load_utilities

    catalogue = load_catalogue()
    table = utilities if isinstance(utilities, UtilityTable) \
        else load_utilities(utilities, catalogue)
    return catalogue, load_timings(), table


def rating_set(out: Path | str, *, properties: Sequence[str] | None = None,
               elements: Sequence[str] | None = None,
               repetitions: Sequence[int] | None = None,
               utilities: UtilityTable | Path | str | None = None,
               settings: RenderSettings | None = None, workers: int | None = None,
               scheduler: str | None = None, cache: SegmentCache | None = None,
               allow_missing: bool = False, progress: bool = True) -> SetResult:
    """Render the rating set (one clip per property x element x repetitions) into `out`."""
    from sim.clips import rating_jobs
    from sim.segments import default_settings

    catalogue, timings, table = _inputs(utilities)
    jobs = rating_jobs(catalogue, table, timings, properties or None, elements or None,
                       repetitions or None)
    return build_set(jobs, Path(out), "rating", settings or default_settings(), workers,
                     scheduler, cache, allow_missing, segment_cost(timings, catalogue),
                     progress)


def recognition_set(out: Path | str, *, ratios: Sequence[float] = DEFAULT_RATIOS,
                    properties: Sequence[str] | None = None,
                    utilities: UtilityTable | Path | str | None = None,
                    transitions: str = "measured", algorithm: str = "exact",
                    objective: str = "utility",
                    model: RecognitionModel | Path | str | None = None,
                    plans: Sequence[Plan] | None = None,
                    settings: RenderSettings | None = None, workers: int | None = None,
                    scheduler: str | None = None, cache: SegmentCache | None = None,
                    allow_missing: bool = False, progress: bool = True) -> SetResult:
    """Render the familiarisation clip and each planned sequence into `out`.

    The plans are made for every property x ratio (or given as `plans`) under `objective`
    ("recognition" needs `model`, a recognition model or its file); the result carries
    them, so a caller can see which properties share a sequence.
    """
    from planner.plan import plan_all
    from planner.recognition import RecognitionModel, load_recognition_model
    from sim.clips import familiarisation_job, recognition_job
    from sim.segments import default_settings

    catalogue, timings, table = _inputs(utilities)
    if model is not None and not isinstance(model, RecognitionModel):
        model = load_recognition_model(model, catalogue)
    if plans is None:
        plans = plan_all(properties, ratios, table, transitions, algorithm,
                         catalogue=catalogue, timings=timings, objective=objective,
                         model=model)
    jobs = [familiarisation_job(catalogue, timings),
            *(recognition_job(catalogue, plan) for plan in plans)]
    result = build_set(jobs, Path(out), "recognition", settings or default_settings(), workers,
                       scheduler, cache, allow_missing, segment_cost(timings, catalogue),
                       progress)
    return SetResult(result.manifest, result.clips, result.clips_joined, result.clips_reused,
                     result.report, result.skipped, tuple(plans))


def render_rating_set(out: Path | str, **options: Any) -> Path:
    """Render the rating set into `out` (options as `rating_set`); return the manifest path."""
    return rating_set(out, **options).manifest


def render_recognition_set(out: Path | str, **options: Any) -> Path:
    """Render the recognition set into `out` (see `recognition_set`); return its manifest."""
    return recognition_set(out, **options).manifest
