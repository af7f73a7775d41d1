"""Command-line commands contributed by analysis."""

from __future__ import annotations

import math
import shutil
from collections.abc import Callable
from pathlib import Path

import click
import pandas as pd

from analysis.inputs import (
    Answers,
    InputError,
    load_rating_answers,
    load_recognition_answers,
    load_vocabulary,
    study_export,
    study_rating_answers,
    study_recognition_answers,
    validate_ratings,
    validate_recognition,
)
from analysis.outputs import (
    build_utility_table,
    staged_dir,
    write_json,
    write_utility_table,
)
from analysis.power import design
from analysis.quality import ExclusionPolicy, Screening, screen, simulated_participants
from analysis.recognition import N_BOOT, RecognitionResults, analyse_recognition, ratio_label
from analysis.report import (
    Grouping,
    ReportInputs,
    UtilityChanges,
    UtilityResults,
    read_utility_results,
    render_report,
    report_sources,
    simulated_banner,
    utility_changes,
    write_report,
)
from analysis.utilities import GroupUtilities, estimate_utilities
from planner.common.instance import instance_dir
from planner.common.options import number_list
from planner.utilities import UtilityError, UtilityTable, load_utilities


def default_database_url() -> str:
    """Return the study database the study package itself would use."""
    from study.db import default_database_url as study_default

    return study_default()


database_option = click.option(
    "--database-url", default=None, metavar="URL",
    help="Study database (default: $DATABASE_URL, else the instance's SQLite file).",
)


def _one_source(file: Path | None, slug: str | None, database_url: str | None,
                from_file: Callable[[Path], Answers],
                from_study: Callable[[str, str], Answers], flag: str = "--responses") -> Answers:
    """Load answers (and settings) from exactly one of a CSV file (`flag`) or a study."""
    if (file is None) == (slug is None):
        raise click.UsageError(f"give exactly one of {flag} FILE or --study SLUG")
    if file is not None:
        return from_file(file)
    return from_study(database_url or default_database_url(), str(slug))


def _ratings(file: Path | None, slug: str | None, database_url: str | None) -> Answers:
    """Load ratings (and the study's settings) from exactly one of a CSV file or a study."""
    return _one_source(file, slug, database_url, load_rating_answers, study_rating_answers,
                       flag="--ratings")


def _responses(file: Path | None, slug: str | None, database_url: str | None) -> Answers:
    """Load recognition answers (and settings) from exactly one of a CSV file or a study."""
    return _one_source(file, slug, database_url, load_recognition_answers,
                       study_recognition_answers)


def _participants(
    ratings_file: Path | None, participants_file: Path | None, slug: str | None,
    database_url: str | None,
) -> pd.DataFrame | None:
    """Return the export's participants table for --by (None when there is none)."""
    if participants_file is None and ratings_file is not None:
        beside = ratings_file.parent / "participants.csv"
        participants_file = beside if beside.is_file() else None
    if participants_file is not None:
        try:
            frame = pd.read_csv(participants_file, dtype=str, keep_default_na=False,
                                na_values=[""])
        except (OSError, pd.errors.ParserError, pd.errors.EmptyDataError) as exc:
            raise InputError(f"{participants_file}: not a readable CSV ({exc})") from exc
        if "participant" not in frame.columns:
            raise InputError(f"{participants_file}: missing column participant")
        return frame
    if slug is not None:
        frames, _ = study_export(database_url or default_database_url(), slug)
        return frames.get("participants")
    return None


def _policy(answers: Answers, no_exclusions: bool) -> ExclusionPolicy:
    """Return the study's declared policy, or none with --no-exclusions."""
    if no_exclusions:
        return ExclusionPolicy.off(f"--no-exclusions; declared: {answers.settings.policy.source}")
    return answers.settings.policy


def _screened(answers: pd.DataFrame, policy: ExclusionPolicy | None, column: str) -> Screening:
    """Apply the policy (the study defaults when None), refusing to leave nothing."""
    screening = screen(answers, policy or ExclusionPolicy(), column)
    if screening.kept.empty:
        raise InputError("\n".join(["no answers are left after the exclusion policy:",
                                     *screening.lines(),
                                     "(rerun with --no-exclusions to analyse every answer)"]))
    return screening


def run_utilities(
    ratings: pd.DataFrame, out: Path, source: str, base_path: Path | None, use_base: bool,
    n_boot: int, seed: int, policy: ExclusionPolicy | None = None,
) -> list[str]:
    """Write utilities.csv, fit.json, utility_table.json and exclusions.json; return messages."""
    screening = _screened(ratings, policy, "rating")
    kept = screening.kept
    table, fit = estimate_utilities(kept, n_boot=n_boot, seed=seed)
    base = load_utilities(base_path) if use_base else None
    simulated = screening.simulated_participants
    utility_table = build_utility_table(
        table, source=source, participants=kept["participant"].nunique(), base=base,
        simulated_participants=simulated,
    )
    with staged_dir(out) as stage:
        table.to_csv(stage / "utilities.csv", index=False)
        write_json(stage / "fit.json", fit.to_dict() if fit else None)
        write_json(stage / "exclusions.json", screening.to_dict())
        write_utility_table(utility_table, stage / "utility_table.json")
    messages = [*screening.lines(),
                f"{len(table)} clips from {kept['participant'].nunique()} participants"]
    if fit is not None:
        messages.append(fit.message())
    if base is not None:
        carried = utility_table.provenance.extra.get("carried_over_entries", 0)
        messages.append(f"{carried} unrated entries kept from {base.source_label} "
                        "(marked carried_over)")
    if simulated:
        messages.append(f"SIMULATED: {simulated} of {screening.participants_kept} participants "
                        "were simulated; the table says so (provenance.simulated) and "
                        "`propcomm utilities update` installs it only with --allow-simulated")
    return messages


def estimate_groups(
    ratings: pd.DataFrame, participants: pd.DataFrame | None, by: str, min_group: int,
    policy: ExclusionPolicy | None = None,
) -> tuple[pd.DataFrame, pd.Series, GroupUtilities]:
    """Return the kept answers, each participant's group and the per-group utilities."""
    from analysis.utilities import estimate_group_utilities, participant_groups

    kept = _screened(ratings, policy, "rating").kept
    groups = participant_groups(kept, participants, by)
    return kept, groups, estimate_group_utilities(kept, groups, by, min_participants=min_group)


def run_group_utilities(
    ratings: pd.DataFrame, participants: pd.DataFrame | None, by: str, out: Path,
    source: str, base_path: Path | None, use_base: bool, min_group: int,
    policy: ExclusionPolicy | None = None,
) -> list[str]:
    """Write DIR/groups/<value>/utilities.csv and utility_table.json per group; return lines."""
    from dataclasses import replace as replace_fields
    from types import MappingProxyType

    from analysis.utilities import POOLING_NOTE, group_folder

    kept, groups, result = estimate_groups(ratings, participants, by, min_group, policy)
    base = load_utilities(base_path) if use_base else None
    folders: dict[str, str] = {}
    if (out / "groups").is_dir():
        # Group values change between runs; stale group folders must not survive.
        shutil.rmtree(out / "groups")
    with staged_dir(out / "groups") as stage:
        for value, table in result.tables.items():
            folder = group_folder(value)
            if folder in folders.values():
                folder = f"{folder}-{len(folders)}"
            folders[value] = folder
            members = groups[groups == value].index
            answers = kept[kept["participant"].astype(str).isin(members)]
            utility_table = build_utility_table(
                table, source=f"{source}, {by}={value}", participants=len(members), base=base,
                simulated_participants=simulated_participants(answers))
            extra = {**utility_table.provenance.extra, "group_by": by, "group": value,
                     "pooling": POOLING_NOTE}
            utility_table = replace_fields(utility_table, provenance=replace_fields(
                utility_table.provenance, method="partially pooled mean rating "
                                                 "(empirical Bayes, spike-and-slab)",
                extra=MappingProxyType(extra)))
            (stage / folder).mkdir()
            table.to_csv(stage / folder / "utilities.csv", index=False)
            write_utility_table(utility_table, stage / folder / "utility_table.json")
        result.differences.to_csv(stage / "differences.csv", index=False)
        write_json(stage / "summary.json", {**result.summary(), "folders": folders})
    return [*result.lines(), f"wrote {len(result.tables)} group tables under {out / 'groups'}"]


def _percent(value: object) -> str:
    """Return a rate as a whole percentage, or '-' when undefined."""
    number = float(value) if isinstance(value, int | float) else math.nan
    return "-" if math.isnan(number) else f"{number:.0%}"


def recognition_lines(results: RecognitionResults) -> list[str]:
    """Return the printed summary of a recognition analysis, naming each interval."""
    lines = [f"intervals: {results.intervals_note()}"]
    for row in results.rates.itertuples(index=False):
        lines.append(
            f"ratio {row.time_ratio:g}: {row.correct}/{row.n} correct ({_percent(row.rate)}); "
            f"Wilson 95% CI {_percent(row.ci_low)}-{_percent(row.ci_high)}; "
            f"cluster bootstrap 95% CI {_percent(row.cluster_low)}-"
            f"{_percent(row.cluster_high)} ({row.participants} participants)")
    hu = results.unbiased_hit_rates
    if len(hu):
        lines.append("unbiased hit rate Hu per property (Wagner 1993) vs its chance level "
                     "hu_chance; p: permutation test within participants, one-sided "
                     f"({results.n_boot} shuffles, seed {results.seed}):")
        for scope, group in hu.groupby("time_ratio", sort=False):
            cells = ", ".join(f"{r.property} {r.hu:.2f} (chance {r.hu_chance:.2f}, "
                              f"p={r.p_value:.2g})" for r in group.itertuples(index=False))
            label = "all ratios" if scope == "all" else f"ratio {float(str(scope)):g}"
            lines.append(f"  {label}: {cells}")
    ca = results.trend["cochran_armitage"]
    if ca["statistic"] is not None:
        lines.append(f"Cochran-Armitage z={ca['statistic']:.2f}, p={ca['p_two_sided']:.3g} "
                     "(answers treated as independent)")
    gee = results.trend.get("gee")
    if gee and gee.get("coefficient") is not None:
        lines.append(f"GEE logit, participant clusters, {gee['covariance']}: odds ratio per "
                     f"unit ratio {gee['odds_ratio_per_unit']:.2f} (95% CI "
                     f"{gee['ci_low']:.2f}-{gee['ci_high']:.2f}), p={gee['p_value']:.3g}")
    elif gee:
        lines.append(f"GEE not fitted: {gee.get('error')}")
    return lines


def group_lines(results: RecognitionResults) -> list[str]:
    """Return the printed group-level rates (each group's rows and columns merged)."""
    if not results.groups:
        note = results.no_group_note()
        return [] if note is None else [f"group level: {note}"]
    names = ", ".join(f"{g} = {' or '.join(m)}" for g, m in results.groups.items())
    lines = [f"group level ({names}; a member chosen for another member, or the group "
             "name, counts as right):"]
    rows = results.group_rates
    for row in rows[rows["group"].isin(list(results.groups))].itertuples(index=False):
        scope = "all ratios" if row.time_ratio == "all" else f"ratio {float(str(row.time_ratio)):g}"
        lines.append(f"  {row.group} {scope}: {row.correct}/{row.n} ({_percent(row.rate)}); "
                     f"Wilson {_percent(row.ci_low)}-{_percent(row.ci_high)}; cluster "
                     f"bootstrap {_percent(row.cluster_low)}-{_percent(row.cluster_high)}")
    return lines


def run_recognition(
    responses: pd.DataFrame, out: Path, policy: ExclusionPolicy | None = None,
    n_boot: int = N_BOOT, seed: int = 0,
) -> list[str]:
    """Write confusion matrices, rates, Hu, trend.json and exclusions.json into `out`."""
    screening = _screened(responses, policy, "chosen_property")
    vocabulary = load_vocabulary()
    results = analyse_recognition(screening.kept, vocabulary.properties,
                                  n_boot=n_boot, seed=seed, groups=vocabulary.groups)
    with staged_dir(out) as stage:
        for ratio, matrix in results.confusions.items():
            matrix.to_csv(stage / f"confusion_{ratio_label(ratio)}.csv")
        for ratio, matrix in results.group_confusions.items():
            matrix.to_csv(stage / f"group_confusion_{ratio_label(ratio)}.csv")
        if results.groups:
            results.group_rates.to_csv(stage / "group_rates.csv", index=False)
        results.rates.to_csv(stage / "recognition_rates.csv", index=False)
        results.property_rates.to_csv(stage / "property_rates.csv", index=False)
        results.unbiased_hit_rates.to_csv(stage / "unbiased_hit_rates.csv", index=False)
        write_json(stage / "trend.json", results.trend)
        write_json(stage / "exclusions.json", screening.to_dict())
    lines = [*screening.lines(), *recognition_lines(results), *group_lines(results)]
    if screening.simulated_participants:
        lines.append(f"SIMULATED: {screening.simulated_participants} of "
                     f"{screening.participants_kept} participants were simulated")
    return lines


no_exclusions_option = click.option(
    "--no-exclusions", is_flag=True,
    help="Ignore the study's exclusion policy (catch trials still stay out of estimates).")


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
@no_exclusions_option
@click.option("--by", "by", default=None, metavar="COLUMN",
              help="Also write one partially pooled table per value of this participant "
                   "column (a demographic answer, age_band, a recruiter field) under "
                   "OUT/groups/.")
@click.option("--participants", "participants_file",
              type=click.Path(path_type=Path, dir_okay=False), default=None,
              help="participants.csv for --by (default: the one beside --ratings).")
@click.option("--min-group", type=click.IntRange(min=2), default=5, show_default=True,
              help="Groups with fewer participants are refused, not estimated.")
def analyze_utilities(
    ratings_file: Path | None, slug: str | None, database_url: str | None, out: Path,
    base_path: Path | None, no_base: bool, n_boot: int, seed: int, no_exclusions: bool,
    by: str | None, participants_file: Path | None, min_group: int,
) -> None:
    """Estimate utilities (mean, bootstrap CI, MixedLM) and write a utility table."""
    from analysis.utilities import GroupingError

    try:
        answers = _ratings(ratings_file, slug, database_url)
        source = f"study {slug}" if slug else str(ratings_file)
        policy = _policy(answers, no_exclusions)
        participants = None
        if by is not None:
            participants = _participants(ratings_file, participants_file, slug, database_url)
            # Refuse a bad grouping before anything is written.
            estimate_groups(answers.frame, participants, by, min_group, policy)
        messages = run_utilities(answers.frame, out, source, base_path, not no_base, n_boot,
                                 seed, policy=policy)
        if by is not None:
            messages += run_group_utilities(answers.frame, participants, by, out, source,
                                            base_path, not no_base, min_group, policy)
    except (InputError, UtilityError, GroupingError) as exc:
        raise click.ClickException(str(exc)) from exc
    for line in messages:
        click.echo(line)
    click.echo(f"wrote {out / 'utilities.csv'} and {out / 'utility_table.json'}")


def _confusion_options(
    export_file: str, study_help: str, boot_help: str,
) -> Callable[[Callable[..., None]], Callable[..., None]]:
    """Return the options of a command that bootstraps answers read from a file or a study."""
    options = [
        click.option("--responses", "responses_file", type=click.Path(path_type=Path),
                     default=None, help=f"{export_file} from `propcomm study export`."),
        click.option("--study", "slug", default=None, help=study_help),
        database_option,
        click.option("--out", type=click.Path(path_type=Path, file_okay=False), required=True),
        click.option("--n-boot", type=click.IntRange(min=100), default=N_BOOT,
                     show_default=True, help=boot_help),
        click.option("--seed", type=int, default=0, show_default=True),
        no_exclusions_option,
    ]

    def apply(command: Callable[..., None]) -> Callable[..., None]:
        # Click lists options in decorator order, so apply the last one first.
        for option in reversed(options):
            command = option(command)
        return command

    return apply


def _analyse_and_echo(load: Callable[[], Answers], run: Callable[..., list[str]], out: Path,
                      n_boot: int, seed: int, no_exclusions: bool) -> None:
    """Load answers, run one bootstrapped analysis into `out` and print what it says."""
    try:
        answers = load()
        lines = run(answers.frame, out, _policy(answers, no_exclusions), n_boot=n_boot,
                    seed=seed)
    except InputError as exc:
        raise click.ClickException(str(exc)) from exc
    for line in lines:
        click.echo(line)


@analyze.command("recognition")
@_confusion_options("recognition.csv", "Read the answers of this study.",
                    "Resamples of the participant (cluster) bootstrap.")
def analyze_recognition(
    responses_file: Path | None, slug: str | None, database_url: str | None, out: Path,
    n_boot: int, seed: int, no_exclusions: bool,
) -> None:
    """Write confusion matrices, rates (Wilson and cluster-bootstrap CIs), Hu and trends."""
    _analyse_and_echo(lambda: _responses(responses_file, slug, database_url), run_recognition,
                      out, n_boot, seed, no_exclusions)
    click.echo(f"wrote {out}")


def run_elements(
    answers: pd.DataFrame, out: Path, policy: ExclusionPolicy | None = None,
    n_boot: int = N_BOOT, seed: int = 0,
) -> list[str]:
    """Write element_confusion.csv, its matrix, the heatmap and exclusions.json into `out`."""
    from analysis.elements import catalogue_groups, element_choices, element_confusion, top_answers
    from analysis.figures import element_heatmap, png_bytes

    screening = _screened(answers, policy, "chosen")
    choices = element_choices(load_vocabulary(), {})
    extra = [c for c in dict.fromkeys(screening.kept["chosen"]) if c not in choices]
    results = element_confusion(screening.kept, (*choices, *extra), n_boot=n_boot, seed=seed)
    groups = catalogue_groups()
    with staged_dir(out) as stage:
        results.table.to_csv(stage / "element_confusion.csv", index=False)
        results.matrix().to_csv(stage / "element_matrix.csv")
        (stage / "element_heatmap.png").write_bytes(png_bytes(element_heatmap(results.matrix())))
        write_json(stage / "exclusions.json", screening.to_dict())
    lines = [*screening.lines(), results.note(), "most chosen answers per key element:",
             *top_answers(results)]
    if extra and groups:
        lines.append(f"group answers counted as their own columns: {', '.join(extra)}")
    if screening.simulated_participants:
        lines.append(f"SIMULATED: {screening.simulated_participants} of "
                     f"{screening.participants_kept} participants were simulated")
    return lines


@analyze.command("plan-stability")
@click.option("--ratings", "ratings_file", type=click.Path(path_type=Path), default=None,
              help="ratings.csv from `propcomm study export`.")
@click.option("--study", "slug", default=None, help="Read the answers of this rating study.")
@database_option
@click.option("--method", type=click.Choice(["posterior", "bootstrap"]), default="posterior",
              show_default=True,
              help="posterior: draws of the mixed model with rater offsets; bootstrap: "
                   "participants resampled, mean ratings.")
@click.option("--draws", type=int, default=1000, show_default=True)
@click.option("--threshold", type=float, default=0.05, show_default=True,
              help="The plans are stable when the chance that any changes is below this.")
@click.option("--tolerance", type=float, default=0.0, show_default=True,
              help="Count a change only if the new plan is better by more than this utility.")
@click.option("--ratios", default=None, help="Time ratios [default: 1,1.5,2,2.5,3].")
@click.option("--transitions", type=click.Choice(["measured", "none"]), default="measured",
              show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--out", type=click.Path(path_type=Path, file_okay=False), default=None,
              help="Also write plan_stability.csv and plan_stability.json here.")
@no_exclusions_option
def analyze_plan_stability(
    ratings_file: Path | None, slug: str | None, database_url: str | None, method: str,
    draws: int, threshold: float, tolerance: float, ratios: str | None, transitions: str,
    seed: int, out: Path | None, no_exclusions: bool,
) -> None:
    """Say how likely more participants would change each plan, and any plan."""
    from analysis.stability import StabilityRequest, assess, stability_lines, write_stability
    from planner.common.method import DEFAULT_RATIOS

    try:
        request = StabilityRequest(
            method, draws, seed, threshold, tolerance,
            DEFAULT_RATIOS if ratios is None else tuple(number_list(ratios, "--ratios")),
            transitions)
        request.check()
        answers = _ratings(ratings_file, slug, database_url)
        screening = _screened(answers.frame, _policy(answers, no_exclusions), "rating")
        result = assess(screening.kept, request)
    except (InputError, ValueError) as exc:
        raise click.ClickException(str(exc)) from exc
    for line in [*screening.lines(), *stability_lines(result)]:
        click.echo(line)
    if out is not None:
        write_stability(result, out)
        click.echo(f"wrote {out}")


@analyze.command("elements")
@_confusion_options("element_recognition.csv",
                    "Read the answers of this element-recognition study.",
                    "Resamples of the participant bootstrap.")
def analyze_elements(
    responses_file: Path | None, slug: str | None, database_url: str | None, out: Path,
    n_boot: int, seed: int, no_exclusions: bool,
) -> None:
    """Write P(chosen | element, repetitions) with participant-bootstrap CIs and a heatmap."""
    from analysis.elements import load_element_answers, study_element_answers

    _analyse_and_echo(lambda: _one_source(responses_file, slug, database_url,
                                          load_element_answers, study_element_answers),
                      run_elements, out, n_boot, seed, no_exclusions)
    click.echo(f"wrote {out / 'element_confusion.csv'} and {out / 'element_heatmap.png'}")


def _lambdas(text: str | None) -> tuple[float, ...]:
    """Parse --lambdas, naming a bad value."""
    from analysis.recognition_model import LAMBDA_GRID

    if text is None:
        return LAMBDA_GRID
    values = tuple(number_list(text, "--lambdas"))
    if not values or any(not v > 0 for v in values):
        raise click.BadParameter("give positive penalties", param_hint="--lambdas")
    return values


@analyze.command("recognition-model")
@click.option("--responses", "responses_file", type=click.Path(path_type=Path), default=None,
              help="recognition.csv (sequence recognition); needs a `sequence` column or "
                   "--clips.")
@click.option("--clips", "manifest", type=click.Path(path_type=Path, dir_okay=False),
              default=None, help="The recognition clip manifest: each clip's plan gives the "
                                 "sequence its answers saw.")
@click.option("--elements", "elements_file", type=click.Path(path_type=Path), default=None,
              help="element_recognition.csv (element recognition).")
@click.option("--utilities", "utilities_path", type=click.Path(path_type=Path, dir_okay=False),
              default=None, help="Table of the utility baseline (default: the active one).")
@click.option("--out", type=click.Path(path_type=Path, file_okay=False), required=True)
@click.option("--folds", type=click.IntRange(min=2), default=5, show_default=True,
              help="Cross-validation folds (whole participants held out).")
@click.option("--lambdas", default=None,
              help="L2 penalties to choose from (default 0.03,0.1,0.3,1,3,10,30).")
@click.option("--penalty", type=click.Choice(["l2", "l1"]), default="l2", show_default=True,
              help="l2: Gaussian prior on each evidence value; l1: smoothed absolute value "
                   "(few values leave the prior centre).")
@click.option("--prior", type=click.Choice(["utilities", "zero"]), default="utilities",
              show_default=True,
              help="Centre of the L2 penalty: T x the utility table (T fitted) or zero.")
@click.option("--seed", type=int, default=0, show_default=True)
@no_exclusions_option
def analyze_recognition_model(
    responses_file: Path | None, manifest: Path | None, elements_file: Path | None,
    utilities_path: Path | None, out: Path, folds: int, lambdas: str | None, penalty: str,
    prior: str, seed: int, no_exclusions: bool,
) -> None:
    """Fit recognition_model.json by penalised maximum likelihood; print CV against baselines."""
    from analysis.elements import load_element_answers
    from analysis.recognition_model import (
        fit_recognition_model,
        sequences_from_manifest,
        write_model,
    )

    if responses_file is None and elements_file is None:
        raise click.UsageError("give --responses FILE, --elements FILE, or both")
    grid = _lambdas(lambdas)
    try:
        lines: list[str] = []
        element_frame = sequence_frame = None
        sources = []
        if elements_file is not None:
            answers = load_element_answers(elements_file)
            screening = _screened(answers.frame, _policy(answers, no_exclusions), "chosen")
            element_frame = screening.kept
            lines += [f"element answers ({elements_file}):", *screening.lines()]
            sources.append(str(elements_file))
        if responses_file is not None:
            answers = load_recognition_answers(responses_file)
            screening = _screened(answers.frame, _policy(answers, no_exclusions),
                                  "chosen_property")
            sequence_frame = screening.kept
            if manifest is not None:
                sequence_frame = sequences_from_manifest(sequence_frame, manifest)
            lines += [f"recognition answers ({responses_file}):", *screening.lines()]
            sources.append(str(responses_file))
        table = load_utilities(utilities_path)
        result = fit_recognition_model(element_frame, sequence_frame, utilities=table,
                                       lambdas=grid, folds=folds, seed=seed, prior=prior,
                                       penalty=penalty, source=" + ".join(sources))
        path = write_model(result, out)
    except (InputError, UtilityError) as exc:
        raise click.ClickException(str(exc)) from exc
    for line in [*lines, *result.notes, *result.cv.lines()]:
        click.echo(line)
    if result.model.simulated:
        click.echo("SIMULATED: the model's provenance says so (provenance.simulated)")
    click.echo(f"wrote {path} and {out / 'cv.json'}")


@click.command()
@click.option("--study", "slugs", multiple=True,
              help="Study to include (repeat for a rating and a recognition study).")
@database_option
@click.option("--ratings", "ratings_file", type=click.Path(path_type=Path), default=None)
@click.option("--responses", "responses_file", type=click.Path(path_type=Path), default=None)
@click.option("--utilities", "utilities_dir", type=click.Path(path_type=Path, file_okay=False),
              default=None,
              help="Folder `analyze utilities --out` wrote: show its utilities instead of "
                   "estimating them again (default: the one the --updated table was "
                   "installed from, if it is there).")
@click.option("--previous", "previous_path", type=click.Path(path_type=Path, dir_okay=False),
              default=None, help="Planner utility table before the update.")
@click.option("--updated", "updated_path", type=click.Path(path_type=Path, dir_okay=False),
              default=None, help="Planner utility table after the update.")
@click.option("--plan-changes", "plan_changes_path",
              type=click.Path(path_type=Path, dir_okay=False), default=None,
              help="Text from `propcomm utilities diff` to show with the table changes.")
@click.option("--ratios", default=None,
              help="Time ratios whose plans are compared (default: the recognition "
                   "answers' ratios, else 1,1.5,2,2.5,3).")
@click.option("--transitions", type=click.Choice(["measured", "none"]), default="measured",
              show_default=True, help="Transition mode of the plans compared (as `plan`).")
@click.option("--n-boot", type=click.IntRange(min=100), default=N_BOOT, show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
@no_exclusions_option
@click.option("--by", "by", multiple=True, metavar="COLUMN",
              help="A section of per-group utilities for this participant column (repeat "
                   "for several groupings; as `analyze utilities --by`).")
@click.option("--min-group", type=click.IntRange(min=2), default=5, show_default=True,
              help="Groups with fewer participants are refused, not estimated.")
@click.option("--title", default="propcomm analysis report", show_default=True)
@click.option("--out", type=click.Path(path_type=Path, dir_okay=False), default=None,
              help="HTML file (default: <instance>/reports/<name>.html).")
def report(
    slugs: tuple[str, ...], database_url: str | None, ratings_file: Path | None,
    responses_file: Path | None, utilities_dir: Path | None, previous_path: Path | None,
    updated_path: Path | None, plan_changes_path: Path | None, ratios: str | None,
    transitions: str, n_boot: int, seed: int, no_exclusions: bool, by: tuple[str, ...],
    min_group: int, title: str, out: Path | None,
) -> None:
    """Write one self-contained HTML report with figures and tables."""
    from analysis.utilities import GroupingError

    if not (slugs or ratings_file or responses_file or utilities_dir):
        raise click.UsageError("give --study SLUG and/or --ratings FILE / --responses FILE")
    if (previous_path is None) != (updated_path is None):
        raise click.UsageError("--previous and --updated go together")
    try:
        inputs = collect_report_inputs(
            slugs, database_url, ratings_file, responses_file, previous_path, updated_path,
            plan_changes_path, title, utilities_dir=utilities_dir,
            ratios=_report_ratios(ratios), n_boot=n_boot, seed=seed,
            no_exclusions=no_exclusions, transitions=transitions, by=by, min_group=min_group)
    except (InputError, UtilityError, FileNotFoundError, GroupingError) as exc:
        raise click.ClickException(str(exc)) from exc
    name = "-".join(slugs) or "report"
    target = out or instance_dir() / "reports" / f"{name}.html"
    write_report(render_report(inputs), target)
    if simulated_banner(inputs) is not None:
        click.echo("report shows the SIMULATED PARTICIPANTS banner")
    click.echo(f"report: {target}")


def _report_ratios(text: str | None) -> tuple[float, ...] | None:
    """Parse --ratios of the report, naming a bad value."""
    if text is None:
        return None
    values = tuple(number_list(text, "--ratios"))
    if not values or any(v < 1 for v in values):
        raise click.BadParameter("give time ratios >= 1", param_hint="--ratios")
    return values


def _combined(
    answers: list[Answers], column: str, no_exclusions: bool
) -> tuple[pd.DataFrame | None, Screening | None]:
    """Return the answers of every source and their screening, each by its own policy."""
    if not answers:
        return None, None
    screenings = [screen(a.frame, _policy(a, no_exclusions), column) for a in answers]
    if len(screenings) == 1:
        return answers[0].frame, screenings[0]
    first = screenings[0]
    merged = Screening(
        kept=pd.concat([s.kept for s in screenings], ignore_index=True),
        catch=pd.concat([s.catch for s in screenings], ignore_index=True),
        rules=tuple(_sum_rules(screenings)),
        excluded={p: r for s in screenings for p, r in s.excluded.items()},
        policy=first.policy,
        answers_total=sum(s.answers_total for s in screenings),
        participants_total=sum(s.participants_total for s in screenings),
    )
    return pd.concat([a.frame for a in answers], ignore_index=True), merged


def _sum_rules(screenings: list[Screening]) -> list:
    """Return each rule's counts summed over several answer sets."""
    from dataclasses import replace

    out = list(screenings[0].rules)
    for other in screenings[1:]:
        out = [replace(a, participants=a.participants + b.participants,
                       answers=a.answers + b.answers, applied=a.applied or b.applied)
               for a, b in zip(out, other.rules, strict=True)]
    return out


def _report_answers(
    slugs: tuple[str, ...], database_url: str | None, ratings_file: Path | None,
    responses_file: Path | None, *, by: bool,
) -> tuple[list[Answers], list[Answers], list[pd.DataFrame]]:
    """Return the rating and recognition answers of files and studies, and their people."""
    ratings = [load_rating_answers(ratings_file)] if ratings_file else []
    people: list[pd.DataFrame] = []
    if by and ratings_file is not None:
        beside = _participants(ratings_file, None, None, None)
        if beside is not None:
            people.append(beside)
    responses = [load_recognition_answers(responses_file)] if responses_file else []
    url = database_url or default_database_url()
    for slug in slugs:
        frames, settings = study_export(url, slug)
        if by and frames.get("participants") is not None:
            people.append(frames["participants"])
        if frames.get("ratings") is not None and len(frames["ratings"]):
            source = f"study {slug!r}"
            ratings.append(Answers(validate_ratings(frames["ratings"], source=source),
                                   settings, source))
        if frames.get("recognition") is not None and len(frames["recognition"]):
            source = f"study {slug!r}"
            responses.append(Answers(validate_recognition(frames["recognition"],
                                                          source=source), settings, source))
    return ratings, responses, people


def _report_changes(
    previous_path: Path, updated_path: Path, plan_changes_path: Path | None,
    response_frame: pd.DataFrame | None, ratios: tuple[float, ...] | None, transitions: str,
) -> tuple[UtilityChanges, UtilityTable]:
    """Return how the utility update changed the table and the plans, and the new table."""
    plan_text = plan_changes_path.read_text() if plan_changes_path else None
    updated = load_utilities(updated_path)
    if ratios is None and response_frame is not None:
        # Without ratios given, the plans are compared at the ratios the study showed.
        ratios = tuple(sorted({float(r) for r in response_frame["time_ratio"].dropna()}))
    changes = utility_changes(load_utilities(previous_path), updated, plan_text,
                              ratios=ratios, transitions=transitions)
    return changes, updated


def _report_groupings(
    rating_frame: pd.DataFrame | None, rating_screening: Screening | None,
    people: list[pd.DataFrame], by: tuple[str, ...], min_group: int,
) -> list[Grouping]:
    """Return one utility grouping per --by column."""
    groupings: list[Grouping] = []
    if by:
        if rating_frame is None:
            raise InputError("--by needs rating answers (--ratings FILE or a rating study)")
        participants = (pd.concat(people, ignore_index=True).astype({"participant": str})
                        if people else None)
        for column in by:
            _, _, grouped = estimate_groups(rating_frame, participants, column, min_group,
                                            rating_screening.policy if rating_screening
                                            else None)
            groupings.append(Grouping.from_result(grouped))
    return groupings


def collect_report_inputs(
    slugs: tuple[str, ...], database_url: str | None, ratings_file: Path | None,
    responses_file: Path | None, previous_path: Path | None, updated_path: Path | None,
    plan_changes_path: Path | None, title: str, *, utilities_dir: Path | None = None,
    ratios: tuple[float, ...] | None = None, n_boot: int = N_BOOT, seed: int = 0,
    no_exclusions: bool = False, transitions: str = "measured", by: tuple[str, ...] = (),
    min_group: int = 5,
) -> ReportInputs:
    """Load everything a report shows from files and studies."""
    ratings, responses, people = _report_answers(slugs, database_url, ratings_file,
                                                 responses_file, by=bool(by))
    rating_frame, rating_screening = _combined(ratings, "rating", no_exclusions)
    response_frame, recognition_screening = _combined(responses, "chosen_property",
                                                      no_exclusions)
    changes = None
    updated = None
    if previous_path is not None and updated_path is not None:
        changes, updated = _report_changes(previous_path, updated_path, plan_changes_path,
                                           response_frame, ratios, transitions)
    results = None
    if utilities_dir is not None:
        results = read_utility_results(utilities_dir)
    elif updated is not None:
        results = _installed_from(updated)
    groupings = _report_groupings(rating_frame, rating_screening, people, by, min_group)
    files = [f for f in (ratings_file, responses_file) if f is not None]
    return ReportInputs(
        groupings=tuple(groupings),
        title=title,
        sources=report_sources(files, slugs),
        ratings=rating_frame,
        responses=response_frame,
        utility_changes=changes,
        rating_screening=rating_screening,
        recognition_screening=recognition_screening,
        utility_results=results,
        n_boot=n_boot,
        seed=seed,
    )


def _installed_from(table: UtilityTable) -> UtilityResults | None:
    """Return the analysis an installed (or analysis-written) table came from, if present."""
    candidates = [table.provenance.extra.get("installed_from"), table.path]
    for candidate in candidates:
        if not candidate:
            continue
        folder = Path(str(candidate)).parent
        if (folder / "utilities.csv").is_file() and (folder / "utility_table.json").is_file():
            return read_utility_results(folder)
    return None


commands: list[click.Command] = [analyze, report, design]
