"""Time the looks and renderers, the segment pipeline, both clip sets cold, and a warm rebuild."""

from __future__ import annotations

import argparse
import os
import resource
import tempfile
import time
from pathlib import Path

from planner.catalogue import load_catalogue
from planner.common.files import write_json
from planner.generator import PlanningError, plan_sequence
from planner.timings import load_timings
from planner.utilities import load_utilities, utilities_to_dict
from sim.clips import ClipJob
from sim.clipset import SetResult
from sim.segments import RenderSettings

SETS_TARGET_S = 600.0
#: The room may cost at most this many times the plain look's frame.
LOOK_BUDGET = 1.5
REBUILD_TARGET_S = 30.0
RATIOS = (1.0, 1.5, 2.0, 2.5, 3.0)


def raw_fps(settings: RenderSettings, frames: int = 60) -> tuple[float, float, float, str]:
    """Return frames/s of one pose (wall, per CPU s), per CPU s of a planned segment, renderer."""
    from sim.segments import SegmentRenderer, SegmentSpec, frame_indices

    r = SegmentRenderer(settings)
    try:
        home = r.executor.canonical("both_middle")
        r.view.show(home.q, home.obj)
        wall, cpu = time.perf_counter(), time.process_time()
        for _ in range(frames):
            r.view.camera.frame()
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
        # A segment's frames, where links that stay put are drawn once per run of frames.
        ex = r.execute(SegmentSpec("rotate", 1, "left", "left"))
        traj = ex.trajectory
        idx = frame_indices(ex.duration_s, len(traj.times), 1.0 / traj.dt, settings.fps,
                            False)
        moving = time.process_time()
        count = sum(1 for _ in r.view.frames(traj.positions, ex.object_poses, idx))
        moving = time.process_time() - moving
        return frames / wall, frames / max(cpu, 1e-9), count / max(moving, 1e-9), \
            r.renderer_name
    finally:
        r.close()


def compare_looks(width: int, height: int, fps: int) -> None:
    """Print frames per CPU second of the default room, of plain, of EGL and TinyRenderer."""
    size = f"{width}x{height}@{fps}"
    per_cpu: dict[str, float] = {}
    per_seg: dict[str, float] = {}
    # The default (room on the fast renderer), today's plain look, and EGL drawing the room.
    for label, renderer, look in (("room (default)", "fast", "room"),
                                  ("plain", "fast", "plain"), ("egl room", "egl", "room"),
                                  ("tiny room", "tiny", "room")):
        wall, cpu, seg, actual = raw_fps(RenderSettings(width, height, fps,
                                                        renderer, look=look))
        per_cpu[label], per_seg[label] = cpu, seg
        print(f"raw frames, {label} (drawn by {actual}, {size}): {wall:.1f} frames/s wall, "
              f"{cpu:.1f} frames per CPU second; a moving segment (rotate x1): {seg:.1f}")
    cost = per_cpu["plain"] / per_cpu["room (default)"]
    print(f"room frame costs {cost:.2f} x plain's (budget {LOOK_BUDGET:.1f} x), "
          f"{per_seg['plain'] / per_seg['room (default)']:.2f} x in a moving segment; EGL draws "
          f"{per_cpu['egl room'] / per_cpu['room (default)']:.2f} x the default's frames "
          f"per CPU second ({per_seg['egl room'] / per_seg['room (default)']:.2f} x moving)")


def pipeline_fps(settings: RenderSettings, root: Path) -> tuple[float, int]:
    """Return frames/s of one segment planned, rendered and encoded in this process."""
    from sim.segments import SegmentCache, SegmentRenderer, SegmentSpec

    r = SegmentRenderer(settings)
    try:
        spec = SegmentSpec("rotate", 2, "left", "left")
        start = time.perf_counter()
        seg = r.render_into(SegmentCache(root / "pipeline"), spec, r.ctx.key(spec))
        return seg.frames / (time.perf_counter() - start), seg.frames
    finally:
        r.close()


def jobs(table_path: Path | None) -> tuple[list[ClipJob], list[ClipJob]]:
    """Return the full rating jobs and recognition jobs (plans that cannot be made skipped)."""
    from sim.clips import familiarisation_job, rating_jobs, recognition_job

    cat, timings = load_catalogue(), load_timings()
    table = load_utilities(table_path, cat)
    rating = rating_jobs(cat, table, timings)
    recog = [familiarisation_job(cat, timings)]
    for prop in table.properties:
        for ratio in RATIOS:
            try:
                plan = plan_sequence(prop, ratio, catalogue=cat, timings=timings,
                                     utilities=table)
            except PlanningError:
                continue
            recog.append(recognition_job(cat, plan))
    return rating, recog


def changed_table(folder: Path) -> Path:
    """Write Table II with every utility of a few elements changed, so some plans change."""
    data = utilities_to_dict(load_utilities())
    for entry in data["utilities"]:
        if entry["element"] in ("rotate", "raise and lower", "tap", "fan"):
            entry["utility"] = round(max(-3.0, entry["utility"] - 1.0), 3)
    data["provenance"]["source"] = "bench: changed utilities"
    path = write_json(folder / "changed.json", data)
    load_utilities(path)  # the changed table must still be a valid one
    return path


def _cpu() -> float:
    """Return CPU seconds used by this process and its finished children (workers, ffmpeg)."""
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def build(jobs_: list[ClipJob], out: Path, name: str, settings: RenderSettings,
          workers: int) -> tuple[float, float, SetResult]:
    """Build one set (allowing motions that do not execute) and return wall and CPU seconds."""
    from sim.clipset import build_set

    start, cpu = time.perf_counter(), _cpu()
    result = build_set(jobs_, out, name, settings, workers=workers, allow_missing=True,
                       progress=True)
    return time.perf_counter() - start, _cpu() - cpu, result


def main() -> None:
    """Run the render benchmark and print figures and ratios."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=360)
    parser.add_argument("--fps", type=int, default=30)
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--renderer", default="fast", choices=("fast", "egl", "tiny"))
    parser.add_argument("--look", default="room", help="Look of the pipeline and clip sets.")
    parser.add_argument("--skip-sets", action="store_true",
                        help="Only the renderer and pipeline figures.")
    parser.add_argument("--every", type=int, default=1, metavar="N",
                        help="Build every Nth clip of each set only (a subset whose CPU per "
                             "frame can be scaled to the whole sets' frames).")
    parser.add_argument("--keep", type=Path, metavar="DIR",
                        help="Work in DIR and keep it (clip sets, segment cache) instead of a "
                             "temporary folder; a second run there measures a warm cache.")
    args = parser.parse_args()
    load = os.getloadavg()[0]
    print(f"machine: {os.cpu_count()} CPUs, load average {load:.1f} at start "
          f"(a shared machine inflates every wall-clock figure)")
    with tempfile.TemporaryDirectory(prefix="propcomm-bench-") as tmp:
        root = args.keep.resolve() if args.keep else Path(tmp)
        os.environ["PROPCOMM_INSTANCE"] = str(root / "instance")
        compare_looks(args.width, args.height, args.fps)
        settings = RenderSettings(args.width, args.height, args.fps, args.renderer,
                                  look=args.look)
        pipe, frames = pipeline_fps(settings, root)
        print(f"pipeline ({args.renderer}, {args.look}), one process (plan + render + encode "
              f"{frames} frames): {pipe:.1f} frames/s")
        if args.skip_sets:
            return
        rating, recog = (j[::args.every] for j in jobs(None))
        t_rating, c_rating, r_rating = build(rating, root / "rating", "rating", settings,
                                             args.workers)
        t_recog, c_recog, r_recog = build(recog, root / "recognition", "recognition", settings,
                                          args.workers)
        total, cpu = t_rating + t_recog, c_rating + c_recog
        for name, t, c, r, n in (("rating", t_rating, c_rating, r_rating, len(rating)),
                                 ("recognition", t_recog, c_recog, r_recog, len(recog))):
            rep = r.report
            frames = sum(s.frames for s in rep.segments.values())
            print(f"{name} set cold ({args.workers} workers): {t:.1f} s wall, {c:.1f} CPU s, "
                  f"{r.clips}/{n} clips, {frames} frames in its segments, {rep.rendered} rendered, "
                  f"{rep.reused} reused, {len(rep.failed)} do not execute; "
                  f"{frames / max(c, 1e-9):.1f} frames per CPU second")
        idle = cpu / (os.cpu_count() or 1)
        print(f"both sets: {total:.1f} s wall = {total / SETS_TARGET_S:.2f} x the "
              f"{SETS_TARGET_S:.0f} s target; {cpu:.1f} CPU s, i.e. about {idle:.0f} s on an "
              f"idle {os.cpu_count()}-core machine = {idle / SETS_TARGET_S:.2f} x the target")
        _, changed = jobs(changed_table(root))
        t_re, c_re, r_re = build(changed, root / "recognition", "recognition", settings,
                                 args.workers)
        rep = r_re.report
        print(f"recognition rebuild after a utility change (warm cache): {t_re:.1f} s wall, "
              f"{c_re:.1f} CPU s = {t_re / REBUILD_TARGET_S:.2f} x the "
              f"{REBUILD_TARGET_S:.0f} s target; "
              f"segments {rep.rendered} rendered, {rep.reused} reused; clips "
              f"{r_re.clips_joined} joined, {r_re.clips_reused} unchanged")


if __name__ == "__main__":
    main()
