"""`propcomm bots` and `propcomm loop`: thin command-line layers over analysis.bots and
analysis.loop."""

from __future__ import annotations

import re
from datetime import UTC, datetime
from pathlib import Path

import click
import httpx

from analysis.bots import MUST_FAIL, BotError, load_clips, run_bots
from planner.method import PROPERTIES
from planner.utilities import TABLE2_PATH, UtilityError, load_utilities

database_option = click.option(
    "--database-url", default=None, metavar="URL",
    help="Study database (default: $DATABASE_URL, else the instance's SQLite file).",
)


def _database_url(value: str | None) -> str:
    """Return the given database URL, else the study package's default."""
    from study.db import default_database_url

    return value or default_database_url()


def study_manifest_path(database_url: str, slug: str) -> Path:
    """Return the manifest file a study was created from."""
    from study.db import session_factory
    from study.studies import StudyError, find_study

    try:
        with session_factory(database_url)() as session:
            return Path(find_study(session, slug).manifest_path)
    except StudyError as exc:
        raise click.ClickException(str(exc)) from exc


@click.command("bots")
@click.option("--study", "slug", required=True, help="Study to take part in.")
@click.option("--n", "n", type=click.IntRange(min=1), default=20, show_default=True)
@click.option("--url", default="http://127.0.0.1:8000", show_default=True,
              help="Base URL of the running study platform.")
@click.option("--manifest", type=click.Path(path_type=Path, dir_okay=False, exists=True),
              default=None, help="Clip manifest (default: the one the study was made from).")
@click.option("--utilities", "utilities_path", type=click.Path(path_type=Path, dir_okay=False),
              default=None, help="True utilities of the response model (default: Table II).")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--concurrency", type=click.IntRange(min=1), default=8, show_default=True,
              help="Participants walking at the same time.")
@click.option("--must-fail", "must_fail", default="",
              help="Also send steps the server must refuse (checked to store nothing): "
                   f"comma-separated, of {', '.join(MUST_FAIL)}.")
@database_option
def bots_command(
    slug: str, n: int, url: str, manifest: Path | None, utilities_path: Path | None,
    seed: int, concurrency: int, must_fail: str, database_url: str | None,
) -> None:
    """Run simulated participants over the study's HTTP API.

    Each joins flagged as simulated, watches every clip to its end (the server's viewing
    rule), follows catch-trial instructions and answers by the response model: rating =
    the clip's true utility + a participant offset (SD 0.5) + noise (SD 0.8), rounded and
    clipped to -3..3; recognition picks a property by a softmax (sharpness 1.5) over the
    summed utilities each property gives the plan's elements. Seeded: the same seed gives
    the same answers.
    """
    steps = [s.strip() for s in must_fail.split(",") if s.strip()]
    unknown = [s for s in steps if s not in MUST_FAIL]
    if unknown:
        raise click.BadParameter(f"unknown {', '.join(map(repr, unknown))}; valid: "
                                 f"{', '.join(MUST_FAIL)}", param_hint="--must-fail")
    database = _database_url(database_url)
    manifest = manifest or study_manifest_path(database, slug)
    try:
        table = load_utilities(utilities_path or TABLE2_PATH)
        clips = load_clips(manifest)
        summary = run_bots(url, slug, n, clips, table, seed=seed, database_url=database,
                           concurrency=concurrency, must_fail=steps)
    except (UtilityError, BotError, httpx.HTTPError) as exc:
        raise click.ClickException(str(exc)) from exc
    click.echo(summary.message())


def _split(value: str, option: str) -> list[str]:
    """Split a comma-separated option value, refusing an empty list."""
    items = [v.strip() for v in value.split(",") if v.strip()]
    if not items:
        raise click.BadParameter("give at least one value", param_hint=option)
    return items


def parse_properties(value: str) -> tuple[str, ...]:
    """Return the properties of --properties, refusing unknown names."""
    from planner.files import did_you_mean

    names = _split(value, "--properties")
    unknown = [n for n in names if n not in PROPERTIES]
    if unknown:
        hints = "; ".join(f"unknown {n!r}{did_you_mean(n, PROPERTIES, list_valid=False)}"
                          for n in unknown)
        raise click.BadParameter(f"{hints}; valid: {', '.join(PROPERTIES)}",
                                 param_hint="--properties")
    return tuple(dict.fromkeys(names))


def parse_numbers(value: str, option: str, kind: type, low: float, high: float) -> tuple:
    """Return the numbers of a comma-separated option, each within [low, high]."""
    out = []
    for item in _split(value, option):
        try:
            number = kind(item)
        except ValueError:
            what = "an integer" if kind is int else "a number"
            raise click.BadParameter(f"{item!r} is not {what}", param_hint=option) from None
        if not low <= number <= high:
            raise click.BadParameter(f"{item} is outside {low:g}..{high:g}", param_hint=option)
        out.append(number)
    return tuple(dict.fromkeys(out))


def check_name(name: str | None) -> str:
    """Return the loop's name (default: loop-<UTC time>), refusing an unusable slug."""
    name = name or "loop-" + datetime.now(UTC).strftime("%Y%m%d-%H%M%S")
    if not re.fullmatch(r"[a-z0-9][a-z0-9-]{0,50}", name):
        raise click.BadParameter("use lower-case letters, digits and '-'", param_hint="--name")
    return name


commands: list[click.Command] = [bots_command]
