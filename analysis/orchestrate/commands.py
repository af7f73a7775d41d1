"""`propcomm bots` and `propcomm loop`: thin command-line layers over the walker and loop."""

from __future__ import annotations

import getpass
import re
from datetime import UTC, datetime
from pathlib import Path

import click
import httpx

from analysis.bots import MUST_FAIL, BotError, load_clips, run_bots
from analysis.orchestrate.loop import BOT_PLAYBACK_SPEED
from planner.common.method import DEFAULT_RATIOS, PROPERTIES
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
    return study_source(database_url, slug)[0]


def study_source(database_url: str, slug: str) -> tuple[Path, str]:
    """Return the manifest file a study was created from and the study's kind."""
    from study.db import session_factory
    from study.studies import StudyError, find_study

    try:
        with session_factory(database_url)() as session:
            study = find_study(session, slug)
            return Path(study.manifest_path), str(study.kind)
    except StudyError as exc:
        raise click.ClickException(str(exc)) from exc


@click.command("bots")
@click.option("--study", "slug", required=True, help="Study to take part in.")
@click.option("--n", "n", type=click.IntRange(min=1), default=20, show_default=True)
@click.option("--url", default="http://127.0.0.1:5000", show_default=True,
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
@click.option("--credential", default=None, metavar="SECRET", envvar="PROPCOMM_BOT_CREDENTIAL",
              help="Bot credential the server knows (for a server on another database; "
                   "default: issue one in --database-url). Also $PROPCOMM_BOT_CREDENTIAL.")
@click.option("--issue-credential", "issue_only", is_flag=True,
              help="Only issue a bot credential for the study in --database-url, print its "
                   "secret (shown once) and exit: for bots run against that server elsewhere.")
@database_option
def bots_command(
    slug: str, n: int, url: str, manifest: Path | None, utilities_path: Path | None,
    seed: int, concurrency: int, must_fail: str, credential: str | None, issue_only: bool,
    database_url: str | None,
) -> None:
    """Run simulated participants over the study's HTTP API.

    Each joins with a bot credential, so the server marks it simulated (issued in the
    study's database, or given with --credential), watches every clip to its end (the
    server's viewing rule), follows catch-trial instructions and answers by the response
    model: rating = the clip's true utility + a participant offset (SD 0.5) + noise (SD
    0.8), rounded and clipped to -3..3; recognition picks a property by a softmax (sharpness
    1.5) over the summed utilities each property gives the plan's elements. Seeded: the same
    seed gives the same answers. Element recognition picks one of the eight properties or
    none by a softmax over sharpness 1.5 x the clip's utility for each property (0 where a
    table has none) and a fixed logit 0.5 for none.
    """
    steps = [s.strip() for s in must_fail.split(",") if s.strip()]
    unknown = [s for s in steps if s not in MUST_FAIL]
    if unknown:
        raise click.BadParameter(f"unknown {', '.join(map(repr, unknown))}; valid: "
                                 f"{', '.join(MUST_FAIL)}", param_hint="--must-fail")
    database = _database_url(database_url)
    if issue_only:
        click.echo(bot_credential(database, slug, "propcomm bots --issue-credential"))
        return
    made_from, _kind = study_source(database, slug)
    manifest = manifest or made_from
    credential = credential or bot_credential(database, slug, "propcomm bots")
    try:
        table = load_utilities(utilities_path or TABLE2_PATH)
        clips = load_clips(manifest)
        summary = run_bots(url, slug, n, clips, table, seed=seed, database_url=database,
                           concurrency=concurrency, must_fail=steps, bot_credential=credential)
    except (UtilityError, BotError, httpx.HTTPError) as exc:
        raise click.ClickException(str(exc)) from exc
    click.echo(summary.message())


def bot_credential(database_url: str, slug: str, issued_by: str) -> str:
    """Issue a bot credential for a study in its database and return the secret."""
    from study.participant.credentials import issue_for
    from study.studies import StudyError

    try:
        return issue_for(database_url, slug, f"{issued_by} ({getpass.getuser()})")
    except StudyError as exc:
        raise click.ClickException(str(exc)) from exc


def _split(value: str, option: str) -> list[str]:
    """Split a comma-separated option value, refusing an empty list."""
    items = [v.strip() for v in value.split(",") if v.strip()]
    if not items:
        raise click.BadParameter("give at least one value", param_hint=option)
    return items


def _hint(text: str) -> str:
    """Return a did-you-mean hint in brackets, or ''."""
    text = text.strip()
    return f" ({text[0].lower()}{text[1:]})" if text else ""


def parse_properties(value: str) -> tuple[str, ...]:
    """Return the properties of --properties, refusing unknown names."""
    from planner.common.files import did_you_mean

    names = _split(value, "--properties")
    unknown = [n for n in names if n not in PROPERTIES]
    if unknown:
        hints = "; ".join(f"unknown {n!r}" + _hint(did_you_mean(n, PROPERTIES,
                                                                list_valid=False))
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


@click.command("loop")
@click.option("--out", type=click.Path(path_type=Path, file_okay=False), default=None,
              help="Folder for clips, analyses, plans and the report "
                   "(default: <instance>/loops/<name>).")
@click.option("--name", default=None, help="Study slug prefix (default: loop-<UTC time>).")
@click.option("--properties", default=",".join(PROPERTIES), show_default=True,
              help="Properties to rate, plan and recognise.")
@click.option("--elements", default=None,
              help="Key elements to rate (Table II names; default: every element of the "
                   "properties).")
@click.option("--repetitions", default="1,2,3,4", show_default=True,
              help="Repetition counts of repeatable elements to rate.")
@click.option("--ratios", default=",".join(f"{r:g}" for r in DEFAULT_RATIOS),
              show_default=True, help="Time ratios of the recognition study.")
@click.option("--n", "n", type=click.IntRange(min=1), default=20, show_default=True,
              help="Participants per study.")
@click.option("--width", type=click.IntRange(min=16), default=640, show_default=True)
@click.option("--height", type=click.IntRange(min=16), default=360, show_default=True)
@click.option("--fps", type=click.IntRange(min=1), default=30, show_default=True)
@click.option("--playback-speed", "playback_speed", type=click.FloatRange(min=0,
              min_open=True, max=100), default=None,
              help=f"Clip time over real time (default: {BOT_PLAYBACK_SPEED:g} with bots, who "
                   "watch every clip to its end; 1 with --wait).")
@click.option("--transitions", type=click.Choice(["measured", "none"]), default="measured",
              show_default=True,
              help="Plan with measured regrasp transitions, or as the published planner.")
@click.option("--seed", type=int, default=0, show_default=True,
              help="Seed of the bots and the bootstrap.")
@click.option("--n-boot", type=click.IntRange(min=100), default=2000, show_default=True)
@click.option("--utilities", "start_table", type=click.Path(path_type=Path, dir_okay=False,
              exists=True), default=None,
              help="Utility table to start from (default: the active one, else Table II).")
@click.option("--truth", type=click.Path(path_type=Path, dir_okay=False, exists=True),
              default=None, help="True utilities of the bots' response model "
                                 "(default: Table II).")
@click.option("--wait", is_flag=True,
              help="Wait for real participants instead of running bots.")
@click.option("--concurrency", type=click.IntRange(min=1), default=8, show_default=True,
              help="Bots walking at the same time.")
@click.option("--host", default="127.0.0.1", show_default=True,
              help="Address the study platform listens on during the loop.")
@click.option("--port", type=click.IntRange(min=0, max=65535), default=0,
              help="Port of the study platform (default: a free one).")
@click.option("--workers", type=click.IntRange(min=1), default=None,
              help="Render processes (default: the renderer's).")
@click.option("--allow-missing", is_flag=True,
              help="Build the clip sets without clips whose segments fail to render.")
@click.option("--element-study", is_flag=True,
              help="Also run an element-recognition study over the rating clips (which "
                   "property each key element conveys, or none) and fit a recognition "
                   "model on its answers.")
@click.option("--objective", type=click.Choice(["utility", "recognition"]), default="utility",
              show_default=True,
              help="Replan for the highest utility (published), or for the highest "
                   "predicted recognition with the recognition model (needs --element-study "
                   "or --model).")
@click.option("--model", "model_path", type=click.Path(path_type=Path, dir_okay=False,
              exists=True), default=None,
              help="Recognition model file to replan with (default: the one --element-study "
                   "fits).")
@click.option("--adaptive", is_flag=True,
              help="Run the rating study adaptively: each participant rates the clips whose "
                   "ratings most help the plans.")
@click.option("--clips-per-participant", type=int, default=None,
              help="Adaptive: clips each participant rates (default: a third of the set).")
@database_option
def loop_command(
    out: Path | None, name: str | None, properties: str, elements: str | None,
    repetitions: str, ratios: str, n: int, width: int, height: int, fps: int,
    playback_speed: float | None, transitions: str, seed: int, n_boot: int,
    start_table: Path | None, truth: Path | None, wait: bool, concurrency: int, host: str,
    port: int, workers: int | None, allow_missing: bool, element_study: bool, objective: str,
    model_path: Path | None, adaptive: bool, clips_per_participant: int | None,
    database_url: str | None,
) -> None:
    """Run the research loop: rate, estimate, update the planner, replan, recognise, report.

    Plan -> render the rating set -> rating study -> answers (simulated participants over
    HTTP, or real ones with --wait) -> utilities -> install the new table -> replan ->
    render the recognition set -> recognition study -> answers -> analysis -> report.
    A table estimated from simulated participants is installed with allow_simulated, and
    the loop says so. With --element-study the rating clips also go to an
    element-recognition study whose answers fit a recognition model; --objective
    recognition replans with it and lists the plans that differ from the utility ones.
    """
    from analysis.orchestrate.loop import LoopError, LoopSettings, run_loop
    from planner.common.instance import instance_dir

    name = check_name(name)
    try:
        settings = LoopSettings(
            out=out or instance_dir() / "loops" / name,
            database_url=_database_url(database_url),
            name=name,
            properties=parse_properties(properties),
            elements=tuple(_split(elements, "--elements")) if elements else (),
            repetitions=parse_numbers(repetitions, "--repetitions", int, 1, 4),
            ratios=parse_numbers(ratios, "--ratios", float, 1.0, 10.0),
            n=n, width=width, height=height, fps=fps, seed=seed, n_boot=n_boot,
            start_table=start_table, truth=truth, wait=wait, host=host, port=port,
            workers=workers, allow_missing=allow_missing, transitions=transitions,
            playback_speed=playback_speed, concurrency=concurrency,
            element_study=element_study, objective=objective, model=model_path,
            adaptive=adaptive, clips_per_participant=clips_per_participant,
        )
    except LoopError as exc:
        raise click.UsageError(str(exc)) from exc
    from sim.clipset import RenderFailed

    try:
        result = run_loop(settings, echo=lambda text: click.echo(text, err=True))
    except (LoopError, BotError, RenderFailed, ValueError, OSError) as exc:
        raise click.ClickException(str(exc)) from exc
    changed = len(result.changed_plans)
    model = f"; recognition model: {result.recognition_model}" if result.recognition_model \
        else ""
    click.echo(f"loop {name} finished: {changed} plan(s) changed their sequence; "
               f"report: {result.report}{model}")
