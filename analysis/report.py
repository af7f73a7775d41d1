"""Self-contained HTML report: figures embedded as base64 PNG, tables inline."""

from __future__ import annotations

import base64
import html
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import pandas as pd

from analysis.figures import analysis_figures
from analysis.inputs import load_vocabulary
from analysis.outputs import CARRIED_OVER, MEASURED, EntryKey
from analysis.quality import ExclusionPolicy, Screening, screen, simulated_participants
from analysis.recognition import GEE_COVARIANCE, N_BOOT, analyse_recognition
from analysis.utilities import GroupUtilities, estimate_utilities
from planner.common.files import atomic_write_text
from planner.common.method import DEFAULT_RATIOS
from planner.utilities import UtilityTable, load_utilities

_STYLE = """
body { font-family: system-ui, sans-serif; margin: 2rem auto; max-width: 70rem;
       color: #222; line-height: 1.4; padding: 0 1rem; }
h1 { font-size: 1.6rem; } h2 { border-bottom: 1px solid #ccc; margin-top: 2.5rem; }
table { border-collapse: collapse; font-size: 0.85rem; margin: 0.5rem 0 1.5rem; }
th, td { border: 1px solid #ddd; padding: 0.2rem 0.5rem; text-align: right; }
th { background: #f3f3f3; } td:first-child, th:first-child { text-align: left; }
figure { margin: 1rem 0; } img { max-width: 100%; }
figcaption { font-size: 0.9rem; color: #555; }
.note { background: #f7f7e8; padding: 0.5rem 1rem; border-left: 3px solid #cc9; }
.simulated { background: #fde8e8; border: 2px solid #c33; padding: 0.7rem 1rem;
             font-weight: 600; }
"""


@dataclass(frozen=True)
class PlanChange:
    """One property x ratio whose plan differs between the previous and updated tables."""

    property: str
    time_ratio: float
    previous: str
    updated: str
    carried_over: tuple[str, ...] = ()


@dataclass(frozen=True)
class PlanChanges:
    """Plans compared by their key-element sequence; utility-only changes listed apart."""

    ratios: tuple[float, ...]
    sequence: tuple[PlanChange, ...] = ()
    utility_only: tuple[PlanChange, ...] = ()
    relying_on_carried: tuple[PlanChange, ...] = ()
    error: str | None = None


@dataclass(frozen=True)
class UtilityChanges:
    """Entries whose utility differs between the planner's previous and updated tables."""

    previous: str
    updated: str
    changes: pd.DataFrame
    plan_changes: str | None = None
    sources: Mapping[EntryKey, str] = field(default_factory=dict)
    plans: PlanChanges | None = None
    updated_simulated: bool = False


@dataclass(frozen=True)
class UtilityResults:
    """A utilities analysis as `propcomm analyze utilities` wrote it into a folder."""

    folder: Path
    table: pd.DataFrame
    fit: dict[str, Any] | None
    exclusions: dict[str, Any] | None
    utility_table: UtilityTable
    sources: Mapping[EntryKey, str]


@dataclass(frozen=True)
class ReportInputs:
    """What a report covers; every part is optional."""

    title: str = "propcomm analysis report"
    sources: tuple[str, ...] = ()
    ratings: pd.DataFrame | None = None
    responses: pd.DataFrame | None = None
    utility_changes: UtilityChanges | None = None
    notes: tuple[str, ...] = field(default_factory=tuple)
    #: Answers after each study's exclusion policy; None: the default policy is applied.
    rating_screening: Screening | None = None
    recognition_screening: Screening | None = None
    #: The utilities the analysis wrote; None: they are estimated here from the ratings.
    utility_results: UtilityResults | None = None
    n_boot: int = N_BOOT
    seed: int = 0
    #: Utilities per group of participants (`analyze utilities --by`), one per grouping.
    groupings: tuple[Grouping, ...] = ()


@dataclass(frozen=True)
class Grouping:
    """One grouping's per-group utilities, as the report shows them."""

    by: str
    summary: Mapping[str, Any]
    differences: pd.DataFrame
    tables: Mapping[str, pd.DataFrame]
    lines: tuple[str, ...] = ()

    @classmethod
    def from_result(cls, result: GroupUtilities) -> Grouping:
        """Return the report's view of a fresh estimate."""
        return cls(result.by, result.summary(), result.differences, dict(result.tables),
                   tuple(result.lines()))


def read_grouping(folder: Path | str) -> Grouping | None:
    """Read the groups/ folder `analyze utilities --by` wrote (None when there is none)."""
    groups = Path(folder) / "groups"
    summary_path = groups / "summary.json"
    if not summary_path.is_file():
        return None
    summary = json.loads(summary_path.read_text(encoding="utf-8"))
    tables = {value: pd.read_csv(groups / name / "utilities.csv")
              for value, name in summary.get("folders", {}).items()
              if (groups / name / "utilities.csv").is_file()}
    return Grouping(str(summary.get("by")), summary, pd.read_csv(groups / "differences.csv"),
                    tables)


def read_utility_results(folder: Path | str) -> UtilityResults:
    """Read utilities.csv, utility_table.json, fit.json and exclusions.json of an analysis."""
    folder = Path(folder)
    csv_path, table_path = folder / "utilities.csv", folder / "utility_table.json"
    for path in (csv_path, table_path):
        if not path.is_file():
            raise FileNotFoundError(f"{path} not found: give the folder "
                                    "`propcomm analyze utilities --out` wrote")
    extras: dict[str, dict[str, Any] | None] = {}
    for name in ("fit", "exclusions"):
        path = folder / f"{name}.json"
        extras[name] = json.loads(path.read_text(encoding="utf-8")) if path.is_file() else None
    utility_table = load_utilities(table_path)
    return UtilityResults(
        folder=folder, table=pd.read_csv(csv_path), fit=extras["fit"],
        exclusions=extras["exclusions"], utility_table=utility_table,
        sources=dict(utility_table.sources),
    )


def table_sources(table: UtilityTable) -> dict[EntryKey, str]:
    """Return the entry sources a table declares (measured or carried_over)."""
    return dict(table.sources)


def _step(element: str, repetitions: int) -> str:
    """Return 'name xK' for a repeated element, else the name."""
    return f"{element} x{repetitions}" if repetitions > 1 else element


def plan_changes(
    previous: UtilityTable, updated: UtilityTable, ratios: Sequence[float] = DEFAULT_RATIOS,
    transitions: str = "measured",
) -> PlanChanges:
    """Compare each property x ratio's plan by its sequence of key elements (planner's diff)."""
    from planner.catalogue import load_catalogue
    from planner.plan import plan_changes as planner_changes

    ratios = tuple(sorted({float(r) for r in ratios}))
    try:
        defaults = set(load_catalogue().default_sequence)
        compared = planner_changes(previous, updated, ratios, properties=updated.properties,
                                   transitions=transitions, include_unchanged=True)
    except ValueError as exc:
        return PlanChanges(ratios, error=f"plans not compared: {exc}")
    out: dict[str, list[PlanChange]] = {"sequence": [], "utility": [], "carried": []}
    for change in compared:
        # The defaults are utility 0 by definition, never rated, so never "carried over".
        relies = tuple(_step(e, r) for e, r in change.carried_over if e not in defaults)
        row = PlanChange(change.property, change.time_ratio, change.side("old"),
                         change.side("new"), relies)
        if change.kind in out:
            out[change.kind].append(row)
        if relies:
            out["carried"].append(row)
    return PlanChanges(ratios, tuple(out["sequence"]), tuple(out["utility"]),
                       tuple(out["carried"]))


def utility_changes(
    previous: UtilityTable, updated: UtilityTable, plan_changes_text: str | None = None,
    ratios: Sequence[float] | None = None, compare_plans: bool = True,
    transitions: str = "measured",
) -> UtilityChanges:
    """Return the entries added, removed or changed between two tables, and the plans."""
    sources = table_sources(updated)
    rows = []
    properties = list(dict.fromkeys([*previous.rows, *updated.rows]))
    for prop in properties:
        old_row, new_row = previous.rows.get(prop, {}), updated.rows.get(prop, {})
        for element in dict.fromkeys([*old_row, *new_row]):
            old_vals = old_row.get(element, (None,) * 4)
            new_vals = new_row.get(element, (None,) * 4)
            for k in range(max(len(old_vals), len(new_vals))):
                old = old_vals[k] if k < len(old_vals) else None
                new = new_vals[k] if k < len(new_vals) else None
                if old != new:
                    delta = new - old if old is not None and new is not None else None
                    rows.append({"property": prop, "element": element, "repetitions": k + 1,
                                 "previous": old, "updated": new, "change": delta,
                                 "source": sources.get((prop, element, k + 1), "")})
    plans = (plan_changes(previous, updated, ratios or DEFAULT_RATIOS, transitions)
             if compare_plans else None)
    return UtilityChanges(
        previous=previous.source_label,
        updated=updated.source_label,
        changes=pd.DataFrame(rows, columns=["property", "element", "repetitions", "previous",
                                            "updated", "change", "source"]),
        plan_changes=plan_changes_text,
        sources=sources,
        plans=plans,
        updated_simulated=bool(updated.provenance.extra.get("simulated", False)),
    )


def _figure(title: str, png: bytes) -> str:
    """Return an <figure> with the PNG inlined as a data URI."""
    data = base64.b64encode(png).decode("ascii")
    caption = html.escape(title)
    return (f'<figure><img alt="{caption}" src="data:image/png;base64,{data}">'
            f"<figcaption>{caption}</figcaption></figure>")


def _table(frame: pd.DataFrame, digits: int = 3) -> str:
    """Return an HTML table of a frame, floats rounded for reading."""
    return frame.to_html(index=False, float_format=lambda v: f"{v:.{digits}g}",
                         na_rep="", border=0, escape=True)


def _screening_html(screening: Screening, what: str) -> str:
    """Return the exclusion summary of one answer set: the policy and each rule's count."""
    rows = [{"rule": r.description, "applied": "yes" if r.applied else f"no ({r.note})",
             "participants excluded": r.participants if r.rule.startswith("participant")
             else "", "answers excluded": r.answers,
             "note": r.note if r.applied else ""} for r in screening.rules]
    parts = [f"<h3>Exclusions ({html.escape(what)})</h3>",
             f"<p>{html.escape(screening.policy.describe())}. Rules are applied in the "
             "order listed; each count is what the rule excluded beyond the rules before it. "
             f"{len(screening.catch)} catch-trial answers are left out of every estimate. "
             f"Kept: {screening.participants_kept} of {screening.participants_total} "
             f"participants, {len(screening.kept)} of {screening.answers_total} answers.</p>"]
    if screening.rules:
        parts.append(_table(pd.DataFrame(rows)))
    return "\n".join(parts)


def _exclusions_html(data: Mapping[str, Any], what: str) -> str:
    """Return the exclusion summary an analysis folder's exclusions.json recorded."""
    rows = [{"rule": r["description"],
             "applied": "yes" if r["applied"] else f"no ({r['note']})",
             "participants excluded": r["participants"] if r["rule"].startswith("participant")
             else "", "answers excluded": r["answers"]} for r in data.get("rules", [])]
    state = "on" if data.get("enabled", True) else "off"
    parts = [f"<h3>Exclusions ({html.escape(what)})</h3>",
             f"<p>Exclusion policy {state} ({html.escape(str(data.get('source', '')))}). "
             f"{data.get('catch_answers', 0)} catch-trial answers left out of every estimate. "
             f"Kept: {data.get('participants_kept')} of {data.get('participants_total')} "
             f"participants, {data.get('answers_kept')} of {data.get('answers_total')} "
             "answers.</p>"]
    if rows:
        parts.append(_table(pd.DataFrame(rows)))
    return "\n".join(parts)


def _utilities_section(inputs: ReportInputs, screening: Screening | None) -> str:
    """Return the utilities section: bars, fit message, exclusions and the table."""
    parts = ["<h2>Utilities</h2>"]
    given = inputs.utility_results
    if given is not None:
        table = given.table
        fit_message = _fit_message(given.fit)
        source_note = (f"Read from {html.escape(str(given.folder))} (the analysis that wrote "
                       "the utility table), not recomputed.")
        exclusions = (_exclusions_html(given.exclusions, "ratings")
                      if given.exclusions else "")
        sources = given.sources
    else:
        assert screening is not None
        table, fit = estimate_utilities(screening.kept, n_boot=inputs.n_boot, seed=inputs.seed)
        fit_message = fit.message() if fit is not None else None
        source_note = (f"Estimated for this report ({inputs.n_boot} bootstrap resamples, "
                       f"seed {inputs.seed}).")
        exclusions = _screening_html(screening, "ratings")
        sources = {}
    if screening is not None:
        participants, answers = screening.participants_kept, len(screening.kept)
    else:
        recorded = (given.exclusions if given is not None else None) or {}
        participants = recorded.get("participants_kept", "an unrecorded number of")
        answers = recorded.get("answers_kept", int(table["n"].sum()))
    parts.append(
        f"<p>{participants} participants, {answers} ratings, {len(table)} clips. "
        "Utility is the mean rating (the published definition); CIs come from a bootstrap "
        "over participants; the mixed estimate from MixedLM rating ~ 0 + C(clip) with "
        f"participant random intercepts. {source_note}</p>")
    if fit_message:
        parts.append(f'<p class="note">{html.escape(fit_message)}</p>')
    parts.append(exclusions)
    parts += [_figure(t, p) for t, p in analysis_figures(utilities=table)]
    shown = table.copy()
    if sources:
        shown["source"] = [sources.get((str(p), str(e), int(r)), "") for p, e, r in zip(
            shown["property"], shown["element"], shown["repetitions"], strict=True)]
    parts.append(_table(shown))
    return "\n".join(parts)


def _fit_message(fit: Mapping[str, Any] | None) -> str | None:
    """Return one line about the MixedLM fit recorded in fit.json."""
    if not fit:
        return None
    if not fit.get("ok"):
        return "MixedLM: no optimiser gave an acceptable fit; mixed_estimate left empty"
    text = f"MixedLM: fitted with {fit.get('optimiser')}"
    if fit.get("boundary"):
        text += " (boundary fit: participant variance zero, estimates equal the clip means)"
    elif fit.get("fallback"):
        text += " (fallback optimiser)"
    return text


def _grouping_section(grouping: Grouping) -> str:
    """Return one grouping's section: groups, pooling, credible differences and tables."""
    summary = grouping.summary
    groups = summary.get("groups", {})
    parts = [f"<h2>Utilities by {html.escape(grouping.by)}</h2>",
             "<p>Groups: " + ", ".join(f"{html.escape(str(g))} ({n} participants)"
                                       for g, n in groups.items()) + ".</p>"]
    refused = summary.get("refused", {})
    if refused:
        parts.append("<p>Refused, not estimated (fewer than "
                     f"{summary.get('min_participants')} participants): "
                     + ", ".join(f"{html.escape(str(g))} ({n})" for g, n in refused.items())
                     + ".</p>")
    parts.append(f'<p class="note">{html.escape(str(summary.get("method", "")))}</p>')
    levels = summary.get("levels", {})
    if levels:
        parts.append("<p>Overall level of each group (mean departure from the pooled "
                     "utilities): " + ", ".join(f"{html.escape(str(g))} {v:+.2f}"
                                                for g, v in levels.items())
                     + f"; spread of clip-specific differences tau = "
                     f"{float(summary.get('tau', 0.0)):.2f}.</p>")
    credible = grouping.differences[grouping.differences["credible"].astype(bool)]
    if credible.empty:
        parts.append("<p>No clip differs credibly between the groups: every group's table "
                     "is the pooled one plus its overall level.</p>")
    else:
        parts += [f"<h3>Clips that differ credibly ({len(credible)})</h3>",
                  _table(credible.drop(columns=["credible"]))]
    for value, table in grouping.tables.items():
        parts.append(f"<details><summary>Utilities for {html.escape(grouping.by)} = "
                     f"{html.escape(str(value))}</summary>{_table(table)}</details>")
    return "\n".join(parts)


def _recognition_section(inputs: ReportInputs, screening: Screening) -> str:
    """Return the recognition section: curve, heatmaps, both intervals, Hu and trend tests."""
    responses = screening.kept
    vocabulary = load_vocabulary()
    results = analyse_recognition(responses, vocabulary.properties,
                                  n_boot=inputs.n_boot, seed=inputs.seed,
                                  groups=vocabulary.groups)
    parts = ["<h2>Recognition</h2>",
             f"<p>{responses['participant'].nunique()} participants, {len(responses)} answers. "
             "p_vs_chance is the exact one-sided binomial test against 1/8 (answers treated "
             "as independent, and blind to response bias: see Hu below).</p>",
             f'<p class="note">Two intervals: {html.escape(results.intervals_note())}</p>',
             _screening_html(screening, "recognition answers")]
    figures = analysis_figures(rates=results.rates, confusions=results.confusions)
    parts += [_figure(t, p) for t, p in figures]
    parts += ["<h3>Recognition rate per time ratio</h3>", _table(results.rates)]
    ca = results.trend["cochran_armitage"]
    if ca["statistic"] is not None:
        parts.append(f"<p>Cochran–Armitage trend over the time ratio (answers treated as "
                     f"independent): z = {ca['statistic']:.3f}, two-sided p = "
                     f"{ca['p_two_sided']:.3g}.</p>")
    gee = results.trend.get("gee")
    if gee and gee.get("coefficient") is not None:
        parts.append(
            "<p>Logistic GEE (exchangeable within participant; standard errors: "
            f"{html.escape(GEE_COVARIANCE)}): odds ratio per unit time ratio "
            f"{gee['odds_ratio_per_unit']:.3f} (95% CI {gee['ci_low']:.3f}–"
            f"{gee['ci_high']:.3f}), p = {gee['p_value']:.3g}.</p>")
    elif gee:
        parts.append(f"<p>GEE not fitted: {html.escape(str(gee.get('error')))}</p>")
    parts += ["<h3>Per-property recognition</h3>", _table(results.property_rates)]
    parts += ["<h3>Unbiased hit rate (Hu) per property and time ratio</h3>",
              f'<p class="note">{html.escape(results.hu_note())}</p>',
              _table(results.unbiased_hit_rates)]
    for ratio, matrix in results.confusions.items():
        parts.append(f"<h3>Confusion matrix, time ratio {ratio:g}</h3>")
        parts.append(matrix.to_html(border=0))
    if results.groups:
        names = ", ".join(f"{g} = {' or '.join(m)}" for g, m in results.groups.items())
        parts += ["<h3>Recognition at the group level</h3>",
                  f"<p>Property groups of the catalogue ({html.escape(names)}): each group's "
                  "rows and columns are merged, so choosing a member (or the group's name) "
                  "for any member shown counts as right. Intervals as above.</p>",
                  _table(results.group_rates)]
        for ratio, matrix in results.group_confusions.items():
            parts.append(f"<h3>Group-level confusion matrix, time ratio {ratio:g}</h3>")
            parts.append(matrix.to_html(border=0))
    elif (note := results.no_group_note()) is not None:
        parts += ["<h3>Recognition at the group level</h3>",
                  f"<p>{html.escape(note[0].upper() + note[1:])}.</p>"]
    return "\n".join(parts)


def _plan_rows(changes: Sequence[PlanChange]) -> pd.DataFrame:
    """Return plan changes as a table."""
    return pd.DataFrame(
        [{"property": c.property, "time ratio": c.time_ratio, "previous": c.previous,
          "updated": c.updated, "relies on carried-over": ", ".join(c.carried_over)}
         for c in changes],
        columns=["property", "time ratio", "previous", "updated", "relies on carried-over"])


def _changes_section(changes: UtilityChanges) -> str:
    """Return the section listing how the planner's utility table and plans changed."""
    parts = ["<h2>Planner utility table changes</h2>",
             f"<p>Previous: {html.escape(changes.previous)}<br>"
             f"Updated: {html.escape(changes.updated)}</p>",
             f"<p>{len(changes.changes)} entries changed.</p>"]
    if changes.sources:
        measured = sum(v == MEASURED for v in changes.sources.values())
        carried = sum(v == CARRIED_OVER for v in changes.sources.values())
        parts.append(f"<p>Of the updated table's entries, {measured} were measured in this "
                     f"study and {carried} carried over from the base table (column "
                     "<code>source</code>).</p>")
    if len(changes.changes):
        parts.append(_table(changes.changes))
    plans = changes.plans
    if plans is not None:
        ratios = ", ".join(f"{r:g}" for r in plans.ratios)
        if plans.error:
            parts.append(f"<p>{html.escape(plans.error)}</p>")
        else:
            parts += [f"<h3>Plans that change (time ratios {ratios})</h3>",
                      f"<p>{len(plans.sequence)} plan(s) change their sequence of key "
                      f"elements; {len(plans.utility_only)} keep their sequence and change "
                      "only their utility (listed apart).</p>"]
            if plans.sequence:
                parts.append(_table(_plan_rows(plans.sequence)))
            if plans.utility_only:
                parts += ["<h3>Utility-only changes (same sequence)</h3>",
                          _table(_plan_rows(plans.utility_only))]
            if plans.relying_on_carried:
                parts += [f"<p>{len(plans.relying_on_carried)} updated plan(s) rely on an "
                          "entry this study did not measure (carried over from the base "
                          "table):</p>", _table(_plan_rows(plans.relying_on_carried))]
    if changes.plan_changes:
        parts += ["<details><summary>Output of <code>propcomm utilities diff</code>"
                  "</summary>", f"<pre>{html.escape(changes.plan_changes)}</pre></details>"]
    return "\n".join(parts)


def simulated_banner(inputs: ReportInputs) -> str | None:
    """Return the banner text when any participant or the updated table was simulated."""
    counts = []
    for what, frame in (("rating", inputs.ratings), ("recognition", inputs.responses)):
        if frame is not None and len(frame):
            n = simulated_participants(frame)
            if n:
                counts.append(f"{n} of {frame['participant'].nunique()} {what} participants")
    table_simulated = (inputs.utility_changes is not None
                       and inputs.utility_changes.updated_simulated)
    if inputs.utility_results is not None:
        extra = inputs.utility_results.utility_table.provenance.extra
        table_simulated = table_simulated or bool(extra.get("simulated", False))
    if not counts and not table_simulated:
        return None
    who = " and ".join(counts) if counts else "the participants behind the updated table"
    return (f"SIMULATED PARTICIPANTS: {who} were simulated (bots with a stated response "
            "model), not people. These results show that the pipeline runs; they are not "
            "evidence about how people perceive the robot.")


def render_report(inputs: ReportInputs) -> str:
    """Return the report as one self-contained HTML document."""
    when = datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC")
    body = [f"<h1>{html.escape(inputs.title)}</h1>"]
    banner = simulated_banner(inputs)
    if banner:
        body.append(f'<p class="simulated" role="alert">{html.escape(banner)}</p>')
    body.append(f"<p>Generated {when}.</p>")
    if inputs.sources:
        items = "".join(f"<li>{html.escape(s)}</li>" for s in inputs.sources)
        body.append(f"<p>Sources:</p><ul>{items}</ul>")
    body += [f'<p class="note">{html.escape(n)}</p>' for n in inputs.notes]
    if inputs.utility_changes is not None:
        body.append(_changes_section(inputs.utility_changes))
    has_answers = False
    rating_screening = inputs.rating_screening
    if rating_screening is None and inputs.ratings is not None and len(inputs.ratings):
        rating_screening = screen(inputs.ratings, ExclusionPolicy(), "rating")
    if rating_screening is not None or inputs.utility_results is not None:
        body.append(_utilities_section(inputs, rating_screening))
        has_answers = True
    recognition_screening = inputs.recognition_screening
    if (recognition_screening is None and inputs.responses is not None
            and len(inputs.responses)):
        recognition_screening = screen(inputs.responses, ExclusionPolicy(), "chosen_property")
    groupings = list(inputs.groupings)
    if inputs.utility_results is not None:
        recorded = read_grouping(inputs.utility_results.folder)
        if recorded is not None and recorded.by not in {g.by for g in groupings}:
            groupings.append(recorded)
    for grouping in groupings:
        body.append(_grouping_section(grouping))
    if recognition_screening is not None and len(recognition_screening.kept):
        body.append(_recognition_section(inputs, recognition_screening))
        has_answers = True
    elif recognition_screening is not None:
        body.append("<h2>Recognition</h2>"
                    + _screening_html(recognition_screening, "recognition answers")
                    + "<p>No recognition answers are left after the exclusions.</p>")
    if not has_answers:
        body.append("<p>No answers to analyse yet.</p>")
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{html.escape(inputs.title)}</title><style>{_STYLE}</style></head>"
            "<body>\n" + "\n".join(body) + "\n</body></html>\n")


def write_report(document: str, path: Path) -> Path:
    """Write the report atomically; it follows the umask like any other file."""
    return atomic_write_text(path, document)


def report_sources(files: Sequence[Path], slugs: Sequence[str]) -> tuple[str, ...]:
    """Return human-readable source lines for the report header."""
    return tuple([*(f"file {f}" for f in files), *(f"study {s}" for s in slugs)])
