"""Command-line commands contributed by analysis."""

from __future__ import annotations

import os
from pathlib import Path

import click
import httpx
import pandas as pd

from analysis.bots import BotError, load_clips, run_bots
from analysis.inputs import (
    InputError,
    load_ratings,
    load_recognition,
    load_vocabulary,
    study_frames,
    study_ratings,
    study_recognition,
    validate_ratings,
    validate_recognition,
)
from analysis.loop import loop
from analysis.outputs import build_utility_table, staged_dir, write_json, write_utility_table
from analysis.recognition import analyse_recognition, ratio_label
from analysis.report import (
    ReportInputs,
    render_report,
    report_sources,
    utility_changes,
    write_report,
)
from analysis.utilities import estimate_utilities
from planner.instance import instance_dir
from planner.utilities import TABLE2_PATH, UtilityError, load_utilities


def default_database_url() -> str:
    """Return DATABASE_URL, else the instance's SQLite database (as the study uses)."""
    return os.environ.get("DATABASE_URL") or f"sqlite:///{instance_dir() / 'propcomm.db'}"


database_option = click.option(
    "--database-url", default=None, metavar="URL",
    help="Study database (default: $DATABASE_URL, else the instance's SQLite file).",
)


def _ratings(file: Path | None, slug: str | None, database_url: str | None) -> pd.DataFrame:
    """Load ratings from exactly one of a CSV file or a study."""
    if (file is None) == (slug is None):
        raise click.UsageError("give exactly one of --ratings FILE or --study SLUG")
    if file is not None:
        return load_ratings(file)
    return study_ratings(database_url or default_database_url(), str(slug))


def _responses(file: Path | None, slug: str | None, database_url: str | None) -> pd.DataFrame:
    """Load recognition answers from exactly one of a CSV file or a study."""
    if (file is None) == (slug is None):
        raise click.UsageError("give exactly one of --responses FILE or --study SLUG")
    if file is not None:
        return load_recognition(file)
    return study_recognition(database_url or default_database_url(), str(slug))


def run_utilities(
    ratings: pd.DataFrame, out: Path, source: str, base_path: Path | None, use_base: bool,
    n_boot: int, seed: int,
) -> list[str]:
    """Write utilities.csv, fit.json and utility_table.json into `out`; return messages."""
    table, fit = estimate_utilities(ratings, n_boot=n_boot, seed=seed)
    base = load_utilities(base_path) if use_base else None
    utility_table = build_utility_table(
        table, source=source, participants=ratings["participant"].nunique(), base=base
    )
    with staged_dir(out) as stage:
        table.to_csv(stage / "utilities.csv", index=False)
        write_json(stage / "fit.json", fit.to_dict() if fit else None)
        write_utility_table(utility_table, stage / "utility_table.json")
    messages = [f"{len(table)} clips from {ratings['participant'].nunique()} participants"]
    if fit is not None:
        messages.append(fit.message())
    if base is not None:
        carried = utility_table.provenance.extra.get("carried_over_entries", 0)
        messages.append(f"{carried} unrated entries kept from {base.source_label}")
    return messages


def run_recognition(responses: pd.DataFrame, out: Path) -> list[str]:
    """Write confusion matrices, rates, property rates and trend.json into `out`."""
    results = analyse_recognition(responses, load_vocabulary().properties)
    with staged_dir(out) as stage:
        for ratio, matrix in results.confusions.items():
            matrix.to_csv(stage / f"confusion_{ratio_label(ratio)}.csv")
        results.rates.to_csv(stage / "recognition_rates.csv", index=False)
        results.property_rates.to_csv(stage / "property_rates.csv", index=False)
        write_json(stage / "trend.json", results.trend)
    lines = [
        f"ratio {r:g}: {c}/{n} correct ({rate:.0%}, 95% CI {lo:.0%}-{hi:.0%})"
        for r, n, c, rate, lo, hi in results.rates[
            ["time_ratio", "n", "correct", "rate", "ci_low", "ci_high"]
        ].itertuples(index=False)
    ]
    ca = results.trend["cochran_armitage"]
    if ca["statistic"] is not None:
        lines.append(f"Cochran-Armitage z={ca['statistic']:.2f}, p={ca['p_two_sided']:.3g}")
    return lines


@click.group()
def analyze() -> None:
    """Analyse rating or recognition answers."""


@analyze.command("utilities")
@click.option("--ratings", "ratings_file", type=click.Path(path_type=Path), default=None,
              help="ratings.csv from `propcomm study export`.")
@click.option("--study", "slug", default=None, help="Read the answers of this rating study.")
@database_option
@click.option("--out", type=click.Path(path_type=Path, file_okay=False), required=True)
@click.option("--base", "base_path", type=click.Path(path_type=Path, dir_okay=False),
              default=None, help="Table whose unrated entries are kept (default: active).")
@click.option("--no-base", is_flag=True, help="Write only the rated entries.")
@click.option("--n-boot", type=click.IntRange(min=100), default=2000, show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
def analyze_utilities(
    ratings_file: Path | None, slug: str | None, database_url: str | None, out: Path,
    base_path: Path | None, no_base: bool, n_boot: int, seed: int,
) -> None:
    """Estimate utilities (mean, bootstrap CI, MixedLM) and write a utility table."""
    try:
        ratings = _ratings(ratings_file, slug, database_url)
        source = f"study {slug}" if slug else str(ratings_file)
        messages = run_utilities(ratings, out, source, base_path, not no_base, n_boot, seed)
    except (InputError, UtilityError) as exc:
        raise click.ClickException(str(exc)) from exc
    for line in messages:
        click.echo(line)
    click.echo(f"wrote {out / 'utilities.csv'} and {out / 'utility_table.json'}")


@analyze.command("recognition")
@click.option("--responses", "responses_file", type=click.Path(path_type=Path), default=None,
              help="recognition.csv from `propcomm study export`.")
@click.option("--study", "slug", default=None, help="Read the answers of this study.")
@database_option
@click.option("--out", type=click.Path(path_type=Path, file_okay=False), required=True)
def analyze_recognition(
    responses_file: Path | None, slug: str | None, database_url: str | None, out: Path
) -> None:
    """Write confusion matrices, recognition rates and trend tests."""
    try:
        responses = _responses(responses_file, slug, database_url)
        lines = run_recognition(responses, out)
    except InputError as exc:
        raise click.ClickException(str(exc)) from exc
    for line in lines:
        click.echo(line)
    click.echo(f"wrote {out}")


@click.command()
@click.option("--study", "slugs", multiple=True,
              help="Study to include (repeat for a rating and a recognition study).")
@database_option
@click.option("--ratings", "ratings_file", type=click.Path(path_type=Path), default=None)
@click.option("--responses", "responses_file", type=click.Path(path_type=Path), default=None)
@click.option("--previous", "previous_path", type=click.Path(path_type=Path, dir_okay=False),
              default=None, help="Planner utility table before the update.")
@click.option("--updated", "updated_path", type=click.Path(path_type=Path, dir_okay=False),
              default=None, help="Planner utility table after the update.")
@click.option("--plan-changes", "plan_changes_path",
              type=click.Path(path_type=Path, dir_okay=False), default=None,
              help="Text from `propcomm utilities diff` to show with the table changes.")
@click.option("--title", default="propcomm analysis report", show_default=True)
@click.option("--out", type=click.Path(path_type=Path, dir_okay=False), default=None,
              help="HTML file (default: <instance>/reports/<name>.html).")
def report(
    slugs: tuple[str, ...], database_url: str | None, ratings_file: Path | None,
    responses_file: Path | None, previous_path: Path | None, updated_path: Path | None,
    plan_changes_path: Path | None, title: str, out: Path | None,
) -> None:
    """Write one self-contained HTML report with figures and tables."""
    if not (slugs or ratings_file or responses_file):
        raise click.UsageError("give --study SLUG and/or --ratings FILE / --responses FILE")
    if (previous_path is None) != (updated_path is None):
        raise click.UsageError("--previous and --updated go together")
    try:
        inputs = collect_report_inputs(slugs, database_url, ratings_file, responses_file,
                                       previous_path, updated_path, plan_changes_path, title)
    except (InputError, UtilityError) as exc:
        raise click.ClickException(str(exc)) from exc
    name = "-".join(slugs) or "report"
    target = out or instance_dir() / "reports" / f"{name}.html"
    write_report(render_report(inputs), target)
    click.echo(f"report: {target}")


def collect_report_inputs(
    slugs: tuple[str, ...], database_url: str | None, ratings_file: Path | None,
    responses_file: Path | None, previous_path: Path | None, updated_path: Path | None,
    plan_changes_path: Path | None, title: str,
) -> ReportInputs:
    """Load everything a report shows from files and studies."""
    ratings = [load_ratings(ratings_file)] if ratings_file else []
    responses = [load_recognition(responses_file)] if responses_file else []
    url = database_url or default_database_url()
    for slug in slugs:
        frames = study_frames(url, slug)
        if frames.get("ratings") is not None and len(frames["ratings"]):
            ratings.append(validate_ratings(frames["ratings"], source=f"study {slug!r}"))
        if frames.get("recognition") is not None and len(frames["recognition"]):
            responses.append(validate_recognition(frames["recognition"],
                                                  source=f"study {slug!r}"))
    changes = None
    if previous_path is not None and updated_path is not None:
        plan_text = plan_changes_path.read_text() if plan_changes_path else None
        changes = utility_changes(load_utilities(previous_path), load_utilities(updated_path),
                                  plan_text)
    files = [f for f in (ratings_file, responses_file) if f is not None]
    return ReportInputs(
        title=title,
        sources=report_sources(files, slugs),
        ratings=pd.concat(ratings, ignore_index=True) if ratings else None,
        responses=pd.concat(responses, ignore_index=True) if responses else None,
        utility_changes=changes,
    )


def study_manifest_path(database_url: str, slug: str) -> Path:
    """Return the manifest file a study was created from."""
    from study.db import session_factory  # type: ignore[import-not-found]
    from study.studies import StudyError, find_study  # type: ignore[import-not-found]

    try:
        with session_factory(database_url)() as session:
            return Path(find_study(session, slug).manifest_path)
    except StudyError as exc:
        raise click.ClickException(str(exc)) from exc


@click.command()
@click.option("--study", "slug", required=True, help="Study to take part in.")
@click.option("--n", "n", type=click.IntRange(min=1), default=20, show_default=True)
@click.option("--url", default="http://127.0.0.1:8000", show_default=True,
              help="Base URL of the running study platform.")
@click.option("--manifest", type=click.Path(path_type=Path, dir_okay=False, exists=True),
              default=None, help="Clip manifest (default: the one the study was made from).")
@click.option("--utilities", "utilities_path", type=click.Path(path_type=Path, dir_okay=False),
              default=None, help="True utilities of the response model (default: Table II).")
@click.option("--seed", type=int, default=0, show_default=True)
@database_option
def bots(
    slug: str, n: int, url: str, manifest: Path | None, utilities_path: Path | None,
    seed: int, database_url: str | None,
) -> None:
    """Run simulated participants over the study's HTTP API.

    Response model: rating = the clip's true utility + a participant offset (SD 0.5) +
    noise (SD 0.8), rounded and clipped to -3..3; recognition picks a property by a
    softmax (sharpness 1.5) over the summed utilities each property gives the plan's
    elements. Seeded: the same seed gives the same answers.
    """
    manifest = manifest or study_manifest_path(database_url or default_database_url(), slug)
    try:
        table = load_utilities(utilities_path or TABLE2_PATH)
        clips = load_clips(manifest)
        summary = run_bots(url, slug, n, clips, table, seed=seed)
    except (UtilityError, BotError, httpx.HTTPError) as exc:
        raise click.ClickException(str(exc)) from exc
    click.echo(summary.message())


commands: list[click.Command] = [analyze, report, bots, loop]
