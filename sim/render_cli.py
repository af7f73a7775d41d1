"""Render demonstration clips and clip sets."""

from __future__ import annotations

import contextlib
import re
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import click

from planner.common.options import (
    DEFAULT_RATIOS_TEXT,
    number_list,
    objective_options,
    require_model,
    transitions_option,
)


def _split(text: str | None) -> list[str]:
    """Split a comma-separated option into stripped, non-empty items."""
    return [t.strip() for t in (text or "").split(",") if t.strip()]


@contextlib.contextmanager
def _errors() -> Iterator[None]:
    """Turn the packages' input errors into clean CLI errors."""
    from sim.clipset import RenderFailed

    try:
        yield
    except (ValueError, RenderFailed) as exc:
        raise click.ClickException(str(exc)) from None


def _render_options(func: Callable[..., Any]) -> Callable[..., Any]:
    """Add the size, frame-rate and parallelism options every render command takes."""
    opts = [
        click.option("--width", type=int, help="Frame width (default: the scene's, 640)."),
        click.option("--height", type=int, help="Frame height (default: the scene's, 360)."),
        click.option("--fps", type=int, help="Frames per second (default: the scene's, 30)."),
        click.option("--renderer", type=click.Choice(["auto", "fast", "egl", "tiny"]),
                     help="fast: TinyRenderer over a cached background; egl: PyBullet's EGL "
                          "plugin; tiny: TinyRenderer (default: PROPCOMM_RENDERER, else the "
                          "scene's, auto = fast)."),
        click.option("--look", help="The scene's look: room (default) or plain (no room, "
                                    "no cast shadows); see sim/data/scene.json."),
        click.option("--workers", type=int, help="Local render processes (default: CPUs)."),
        click.option("--scheduler", metavar="tcp://HOST:PORT",
                     help="Render segments on this Dask distributed scheduler."),
        click.option("--allow-missing", is_flag=True,
                     help="Write the set without clips whose segments fail to render."),
        click.option("--quiet", is_flag=True, help="No progress bars."),
    ]
    for opt in reversed(opts):
        func = opt(func)
    return func


def _speed_option(func: Callable[..., Any]) -> Callable[..., Any]:
    """Add --playback-speed to a set-rendering command."""
    return click.option(
        "--playback-speed", "playback_speed", type=float, default=1.0, show_default=True,
        help="Render the same motion S times faster in clip time (for unattended simulated "
             "runs, whose participants must watch every clip to its end); 1 = real time.")(func)


def _settings(width: int | None, height: int | None, fps: int | None, renderer: str | None,
              workers: int | None, scheduler: str | None,
              playback_speed: float = 1.0, look: str | None = None) -> Any:
    """Check the common options and return render settings."""
    from sim.segments import default_settings

    if workers is not None and scheduler:
        raise click.UsageError("Give --workers or --scheduler, not both.")
    if workers is not None and workers < 1:
        raise click.BadParameter("must be at least 1", param_hint="--workers")
    if scheduler and not re.match(r"^(tcp|tls)://[^/\s]+:\d+$", scheduler):
        raise click.BadParameter(f"{scheduler!r} is not tcp://HOST:PORT",
                                 param_hint="--scheduler")
    try:
        return default_settings(width, height, fps, renderer, playback_speed=playback_speed,
                                look=look)
    except ValueError as exc:
        if "playback_speed" in str(exc):
            raise click.BadParameter(str(exc), param_hint="--playback-speed") from None
        raise


def _context(utilities: str | None) -> Any:
    """Load catalogue, timings and the utility table (FILE, else active, else Table II)."""
    from planner.catalogue import load_catalogue
    from planner.timings import load_timings
    from planner.utilities import load_utilities

    catalogue = load_catalogue()
    return catalogue, load_timings(), load_utilities(utilities, catalogue)


def _cost(timings: Any, catalogue: Any) -> Callable[[Any], float]:
    """Return a segment's expected duration from the timings, for scheduling."""
    from sim.clipset import segment_cost

    return segment_cost(timings, catalogue)


def _summary(name: str, result: Any) -> None:
    """Print what a set build did."""
    r = result.report
    click.echo(f"{name}: {result.clips} clips -> {result.manifest}")
    click.echo(f"  segments: {r.rendered} rendered, {r.reused} reused"
               + (f", {len(r.failed)} failed" if r.failed else "")
               + (f" (renderer {r.renderer})" if r.renderer else ""))
    click.echo(f"  clips: {result.clips_joined} joined, {result.clips_reused} unchanged")
    if result.skipped:
        click.echo(f"  skipped (segments failed): {', '.join(result.skipped)}", err=True)


@click.group()
def render() -> None:
    """Render demonstration clips, clip sets and contact sheets."""


@render.command("rating-set")
@click.option("--out", "out", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Folder for the clips and manifest.json.")
@click.option("--properties", help="Comma-separated properties (default: all in the table).")
@click.option("--elements", help="Comma-separated Table II names, e.g. \"fan,raise and lower\".")
@click.option("--repetitions", help="Comma-separated repetition counts, e.g. 1,2.")
@click.option("--utilities", metavar="FILE",
              help="Utility table naming the rated elements (default: active, else Table II).")
@_speed_option
@_render_options
def rating_set(out: Path, properties: str | None, elements: str | None,
               repetitions: str | None, utilities: str | None, playback_speed: float,
               width: int | None, height: int | None, fps: int | None, renderer: str | None,
               look: str | None, workers: int | None, scheduler: str | None, allow_missing: bool,
               quiet: bool) -> None:
    """Render one clip per property x key element x repetition count, as published."""
    from sim.clipset import rating_set as build_rating_set

    reps = number_list(repetitions, "--repetitions", int)
    with _errors():
        settings = _settings(width, height, fps, renderer, workers, scheduler, playback_speed, look)
        result = build_rating_set(out, properties=_split(properties) or None,
                                  elements=_split(elements) or None,
                                  repetitions=reps or None, utilities=utilities,
                                  settings=settings, workers=workers, scheduler=scheduler,
                                  allow_missing=allow_missing, progress=not quiet)
    _summary("rating set", result)


def _shared(plans: Any) -> list[str]:
    """Return lines naming, per ratio, the properties whose plans show one sequence."""
    from planner.plan import describe_sequence, shared_sequences

    by_seq = {(p.time_ratio, p.property): p for p in plans}
    lines = []
    for ratio, groups in sorted(shared_sequences(plans).items()):
        for props in groups:
            lines.append(f"  ratio {ratio:g}: {', '.join(props)} share "
                         f"{describe_sequence(by_seq[(ratio, props[0])])}")
    return lines


@render.command("recognition-set")
@click.option("--out", "out", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Folder for the clips and manifest.json.")
@click.option("--ratios", default=DEFAULT_RATIOS_TEXT, show_default=True,
              help="Comma-separated time ratios.")
@click.option("--properties", help="Comma-separated properties (default: all in the table).")
@click.option("--utilities", metavar="FILE",
              help="Utility table the planner uses (default: active, else Table II).")
@transitions_option
@objective_options
@_speed_option
@_render_options
def recognition_set(out: Path, ratios: str, properties: str | None, utilities: str | None,
                    transitions: str, objective: str, model_path: str | None,
                    playback_speed: float, width: int | None,
                    height: int | None, fps: int | None, renderer: str | None,
                    look: str | None, workers: int | None, scheduler: str | None,
                    allow_missing: bool, quiet: bool) -> None:
    """Render the planned sequence for every property x time ratio, plus familiarisation."""
    from sim.clipset import recognition_set as build_recognition_set

    values = number_list(ratios, "--ratios", required=True, what="ratio")
    require_model(objective, model_path)
    with _errors():
        settings = _settings(width, height, fps, renderer, workers, scheduler, playback_speed, look)
        result = build_recognition_set(out, ratios=values,
                                       properties=_split(properties) or None,
                                       utilities=utilities, transitions=transitions,
                                       objective=objective, model=model_path,
                                       settings=settings, workers=workers,
                                       scheduler=scheduler, allow_missing=allow_missing,
                                       progress=not quiet)
    _summary("recognition set", result)
    predicted = [p.predicted_recognition for p in result.plans
                 if p.predicted_recognition is not None]
    if predicted:
        click.echo(f"  objective {objective}: predicted recognition "
                   f"{min(predicted):.1%} to {max(predicted):.1%} "
                   f"(mean {sum(predicted) / len(predicted):.1%}) over {len(predicted)} plans")
    shared = _shared(result.plans)
    if shared:
        click.echo("  properties sharing one sequence (their clips look alike):")
        click.echo("\n".join(shared))
    else:
        click.echo("  every property has its own sequence at every ratio")


@render.command("plan")
@click.option("--property", "property_", metavar="NAME", help="Property to convey.")
@click.option("--ratio", type=float, help="Time ratio (>= 1).")
@click.option("--plan", "plan_file", type=click.Path(dir_okay=False, exists=True,
                                                      path_type=Path),
              help="Render this plan JSON instead of planning.")
@click.option("-o", "--output", "output", required=True,
              type=click.Path(dir_okay=False, path_type=Path), help="MP4 file to write.")
@click.option("--utilities", metavar="FILE", help="Utility table the planner uses.")
@transitions_option
@_render_options
def plan_clip(property_: str | None, ratio: float | None, plan_file: Path | None,
              output: Path, utilities: str | None, transitions: str, width: int | None,
              height: int | None,
              fps: int | None, renderer: str | None, look: str | None, workers: int | None,
              scheduler: str | None, allow_missing: bool, quiet: bool) -> None:
    """Render one planned sequence into an MP4 (and a poster PNG beside it)."""
    from planner.generator import plan_sequence
    from planner.plan import load_plan
    from sim.clips import recognition_job
    from sim.clipset import build_set

    if plan_file is None and (property_ is None or ratio is None):
        raise click.UsageError("Give --property and --ratio, or --plan PLAN.json.")
    if output.suffix.lower() != ".mp4":
        raise click.BadParameter(f"{output} must end in .mp4", param_hint="--output")
    with _errors():
        settings = _settings(width, height, fps, renderer, workers, scheduler, look=look)
        catalogue, timings, table = _context(utilities)
        if plan_file is not None:
            plan = load_plan(plan_file)
        else:
            assert property_ is not None and ratio is not None
            plan = plan_sequence(property_, ratio, catalogue=catalogue, timings=timings,
                                 utilities=table, transitions=transitions)
        job = recognition_job(catalogue, plan)
        output.resolve().parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=output.resolve().parent) as tmp:
            result = build_set([job], Path(tmp), "plan", settings, workers, scheduler,
                               cost=_cost(timings, catalogue), progress=not quiet)
            Path(tmp, f"{job.id}.mp4").replace(output)
            Path(tmp, f"{job.id}.png").replace(output.with_suffix(".png"))
    r = result.report
    click.echo(f"{output}: {plan.property} at ratio {plan.time_ratio:g}, "
               f"{len(plan.elements)} elements; segments {r.rendered} rendered, "
               f"{r.reused} reused")


@render.command("contact-sheet")
@click.argument("manifest", type=click.Path(dir_okay=False, exists=True, path_type=Path))
@click.option("-o", "--output", "output", required=True,
              type=click.Path(dir_okay=False, path_type=Path), help="PNG file to write.")
@click.option("--frames", "frames", type=click.IntRange(1, 24), default=6, show_default=True,
              help="Frames sampled across each clip.")
@click.option("--thumb-width", type=click.IntRange(32, 640), default=160, show_default=True,
              help="Width of each frame in the sheet.")
@click.option("--compare", "other", type=click.Path(dir_okay=False, exists=True,
                                                    path_type=Path),
              help="A second manifest (e.g. the same set in another look): each clip both "
                   "hold gets its frames from both, side by side.")
def contact_sheet_cmd(manifest: Path, output: Path, frames: int, thumb_width: int,
                      other: Path | None) -> None:
    """Write a PNG grid: one labelled row per clip, frames sampled across it."""
    from sim.contact_sheet import compare_sheet, contact_sheet

    with _errors():
        if other is not None:
            rows = compare_sheet(manifest, other, output, frames, thumb_width)
        else:
            rows = contact_sheet(manifest, output, frames, thumb_width)
    click.echo(f"{output}: {rows} rows x {frames} frames" + (" per side" if other else ""))
