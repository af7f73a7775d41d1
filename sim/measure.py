"""Measure every motion's and transition's execution time in simulation."""

from __future__ import annotations

import hashlib
import tempfile
from concurrent.futures import ProcessPoolExecutor
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING

import click
from tqdm import tqdm

from planner.catalogue import Catalogue, load_catalogue
from planner.timings import Timings, load_timings, save_timings

if TYPE_CHECKING:
    from sim.execute import Executor

#: A job: ("motion", motion id, repetitions) or ("transition", from hold, to hold).
Job = tuple[str, str, int | str]

_EXECUTOR: Executor | None = None


class MeasureError(RuntimeError):
    """A motion or transition could not be executed, so nothing was written."""


def model_hash() -> str:
    """Return the sha256 over the reduced robot model, the scene and the motion data."""
    from sim.motions import load_motion_data
    from sim.robot import urdf_hash
    from sim.scene import load_scene

    parts = (urdf_hash(), load_scene().digest(), load_motion_data().digest())
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()


def jobs(catalogue: Catalogue) -> list[Job]:
    """Return every motion × repetition count and every catalogue transition."""
    out: list[Job] = [("motion", m.id, r) for m in catalogue.motions
                      for r in range(1, m.max_repetitions + 1)]
    out += [("transition", t.from_hold, t.to_hold) for t in catalogue.transitions]
    return out


def _executor() -> Executor:
    """Return this process's Executor, building the robot and scene on first use."""
    global _EXECUTOR
    if _EXECUTOR is None:
        from sim.execute import Executor
        from sim.kinematics import Kinematics
        from sim.motions import load_motion_data

        folder = Path(tempfile.mkdtemp(prefix="propcomm-model-"))
        _EXECUTOR = Executor(Kinematics.create(folder), load_motion_data(), load_catalogue())
    return _EXECUTOR


def run_job(job: Job) -> tuple[Job, float]:
    """Execute one job and return its duration in seconds; raise MeasureError on failure."""
    from sim.motions import MotionDataError
    from sim.trajectory import MotionPlanningError

    ex = _executor()
    kind, a, b = job
    try:
        execution = (ex.run_motion(a, int(b)) if kind == "motion"
                     else ex.run_transition(a, str(b)))
    except (MotionPlanningError, MotionDataError, RuntimeError) as exc:
        what = f"{a} x{b}" if kind == "motion" else f"transition {a}->{b}"
        raise MeasureError(f"{what}: {exc}") from exc
    return job, round(float(execution.duration_s), 4)


def measure(catalogue: Catalogue | None = None, workers: int = 1,
            progress: bool = True) -> Timings:
    """Execute every job (in a process pool when workers > 1) and return measured Timings."""
    catalogue = catalogue or load_catalogue()
    todo = jobs(catalogue)
    results: dict[Job, float] = {}
    bar = tqdm(total=len(todo), desc="timings", unit="run", disable=not progress)
    if workers > 1:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            for job, seconds in pool.map(run_job, todo):
                results[job] = seconds
                bar.update()
    else:
        for job in todo:
            results[job] = run_job(job)[1]
            bar.update()
    bar.close()
    motions = {m.name: tuple(results[("motion", m.id, r)]
                             for r in range(1, m.max_repetitions + 1))
               for m in catalogue.motions}
    transitions = {(t.from_hold, t.to_hold): results[("transition", t.from_hold, t.to_hold)]
                   for t in catalogue.transitions}
    stamp = datetime.now(UTC).replace(microsecond=0).isoformat()
    timings = Timings("measured", stamp, model_hash(), motions, transitions)
    timings.check(catalogue)
    return timings


@click.group()
def timings() -> None:
    """Measure and show the execution times the planner uses."""


@timings.command("measure")
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Timings file to write (default: the planner's packaged timings.json).")
@click.option("--workers", type=click.IntRange(1, 64), default=1, show_default=True,
              help="Processes executing motions in parallel.")
def measure_cmd(out: Path | None, workers: int) -> None:
    """Execute every motion at every repetition count and every transition; write timings."""
    try:
        result = measure(workers=workers)
    except MeasureError as exc:
        raise click.ClickException(f"nothing written: {exc}") from exc
    path = save_timings(result, out)
    click.echo(f"wrote {path}: default sequence {result.default_duration():.2f} s, "
               f"model {result.model_hash[:12] if result.model_hash else '-'}")


@timings.command("show")
@click.option("--file", "path", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              default=None, help="Timings file (default: the packaged one).")
def show_cmd(path: Path | None) -> None:
    """Print the execution times and whether they match the current model."""
    t = load_timings(path)
    click.echo(f"status: {t.status}  measured_at: {t.measured_at or '-'}")
    current = model_hash()
    match = "matches" if t.model_hash == current else "differs from"
    click.echo(f"model_hash: {t.model_hash or '-'} ({match} the current model)")
    click.echo(f"default sequence: {t.default_duration():.2f} s")
    for name, values in t.motions.items():
        click.echo(f"  {name:32s} " + "  ".join(f"{v:6.2f}" for v in values))
    for (a, b), v in t.transitions.items():
        click.echo(f"  {a + '->' + b:32s} {v:6.2f}")
