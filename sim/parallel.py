"""Render missing segments: in this process, on a local process pool, or on a Dask cluster."""

from __future__ import annotations

import multiprocessing
import os
import tempfile
import threading
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path

from tqdm import tqdm

from sim.segments import (
    KeyContext,
    RenderSettings,
    Segment,
    SegmentCache,
    SegmentRenderer,
    SegmentSpec,
)


@dataclass
class RenderReport:
    """What ensure_segments did: every segment by key, and the counts."""

    segments: dict[str, Segment] = field(default_factory=dict)
    rendered: int = 0
    reused: int = 0
    failed: dict[str, tuple[SegmentSpec, str]] = field(default_factory=dict)
    renderer: str = ""


# -- worker side --------------------------------------------------------------------------
_WORKER: dict[RenderSettings, SegmentRenderer] = {}
_LOCK = threading.Lock()


def _renderer(settings: RenderSettings) -> SegmentRenderer:
    """Return this process's renderer for the settings, opening it on first use."""
    if settings not in _WORKER:
        for old in _WORKER.values():
            old.close()
        _WORKER.clear()
        _WORKER[settings] = SegmentRenderer(settings)
    return _WORKER[settings]


def _init_pool(settings: RenderSettings) -> None:
    """Open the worker's PyBullet client and Executor once, before its first task."""
    _renderer(settings)


def _pool_task(settings: RenderSettings, root: str, spec: SegmentSpec,
               key: str) -> tuple[str, Segment | None, str, str]:
    """Render one segment into the shared cache; report errors as text."""
    try:
        r = _renderer(settings)
        return key, r.render_into(SegmentCache(Path(root)), spec, key), "", r.renderer_name
    except Exception as exc:  # noqa: BLE001 - reported per segment, the rest goes on
        return key, None, f"{type(exc).__name__}: {exc}", ""


def dask_task(settings: RenderSettings, spec: SegmentSpec,
              key: str) -> tuple[str, bytes, bytes, int, float, str]:
    """Render one segment on a Dask worker and return its files' bytes."""
    # One PyBullet client per worker process, so threads of a worker take turns.
    with _LOCK:
        r = _renderer(settings)
        with tempfile.TemporaryDirectory() as tmp:
            video, poster = Path(tmp) / "s.mp4", Path(tmp) / "s.png"
            frames, sim_s = r.render(spec, video, poster)
            return key, video.read_bytes(), poster.read_bytes(), frames, sim_s, r.renderer_name


# -- client side --------------------------------------------------------------------------
def plan_work(specs: Iterable[SegmentSpec], ctx: KeyContext,
              cache: SegmentCache) -> tuple[RenderReport, dict[str, SegmentSpec]]:
    """Return the report with cached segments filled in, and the missing ones by key."""
    report = RenderReport()
    missing: dict[str, SegmentSpec] = {}
    for spec in specs:
        key = ctx.key(spec)
        if key in report.segments or key in missing:
            continue
        hit = cache.get(key)
        if hit is not None:
            report.segments[key] = hit
            report.reused += 1
        else:
            missing[key] = spec
    return report, missing


def ensure_segments(specs: Iterable[SegmentSpec], settings: RenderSettings,
                    cache: SegmentCache | None = None, workers: int | None = None,
                    scheduler: str | None = None,
                    cost: Callable[[SegmentSpec], float] | None = None,
                    progress: bool = True) -> RenderReport:
    """Render every segment not in the cache; return all of them with counts."""
    cache = cache or SegmentCache()
    ctx = KeyContext(settings)
    report, missing = plan_work(specs, ctx, cache)
    if not missing:
        return report
    # Longest first, so the pool does not end waiting on one long segment.
    order = sorted(missing.items(), key=lambda kv: -(cost or _reps)(kv[1]))
    bar = tqdm(total=len(order), desc="segments", unit="seg", disable=not progress)
    try:
        if scheduler:
            _run_dask(order, settings, cache, scheduler, report, bar)
        else:
            n = workers or min(os.cpu_count() or 1, len(order))
            _run_local(order, settings, cache, max(1, min(n, len(order))), report, bar)
    finally:
        bar.close()
    return report


def _reps(spec: SegmentSpec) -> float:
    """Return a rough cost of a segment when no timings are at hand."""
    return float(spec.repetitions)


def _record(report: RenderReport, key: str, spec: SegmentSpec, seg: Segment | None,
            error: str, renderer: str) -> None:
    """Add one finished segment to the report."""
    if seg is None:
        report.failed[key] = (spec, error)
    else:
        report.segments[key] = seg
        report.rendered += 1
        report.renderer = renderer or report.renderer


def _run_local(order: list[tuple[str, SegmentSpec]], settings: RenderSettings,
               cache: SegmentCache, workers: int, report: RenderReport, bar: tqdm) -> None:
    """Render in this process (one worker) or on a spawned process pool."""
    root = str(cache.root)
    if workers == 1:
        for key, spec in order:
            bar.set_postfix_str(spec.label, refresh=False)
            k, seg, err, name = _pool_task(settings, root, spec, key)
            _record(report, key, spec, seg, err, name)
            bar.update()
        return
    # Spawned, not forked: each worker opens its own EGL context from a clean process.
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_pool,
                             initargs=(settings,)) as pool:
        futures = {pool.submit(_pool_task, settings, root, spec, key): (key, spec)
                   for key, spec in order}
        for fut in as_completed(futures):
            key, spec = futures[fut]
            try:
                _, seg, err, name = fut.result()
            except BrokenProcessPool as exc:
                # A worker died (e.g. the renderer crashed): report, do not hang or trace.
                seg, err, name = None, f"render worker died: {exc}", ""
            _record(report, key, spec, seg, err, name)
            bar.set_postfix_str(spec.label, refresh=False)
            bar.update()


def _run_dask(order: list[tuple[str, SegmentSpec]], settings: RenderSettings,
              cache: SegmentCache, scheduler: str, report: RenderReport, bar: tqdm) -> None:
    """Render on a Dask distributed cluster; segment bytes come back to this cache."""
    from distributed import Client
    from distributed import as_completed as dask_completed

    try:
        client = Client(scheduler, timeout="20s")
    except (OSError, TimeoutError) as exc:
        raise RuntimeError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from exc
    try:
        specs = dict(order)
        futures = [client.submit(dask_task, settings, spec, key, key=f"segment-{key}",
                                 pure=False) for key, spec in order]
        for fut in dask_completed(futures):
            name = fut.key.removeprefix("segment-") if isinstance(fut.key, str) else ""
            spec = specs.get(name)
            try:
                key, video, poster, frames, sim_s, renderer = fut.result()
            except Exception as exc:  # noqa: BLE001 - reported per segment
                if spec is not None:
                    report.failed[name] = (spec, f"{type(exc).__name__}: {exc}")
                bar.update()
                continue
            spec = specs[key]
            seg = cache.put_bytes(key, spec, video, poster, frames, settings.fps, sim_s)
            _record(report, key, spec, seg, "", renderer)
            bar.set_postfix_str(spec.label, refresh=False)
            bar.update()
    finally:
        client.close()


def describe_failures(report: RenderReport) -> str:
    """Return one line per failed segment."""
    return "\n".join(f"  {spec.label}: {err}" for spec, err in report.failed.values())

