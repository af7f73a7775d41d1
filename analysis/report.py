"""Self-contained HTML report: figures embedded as base64 PNG, tables inline."""

from __future__ import annotations

import base64
import html
import os
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import pandas as pd

from analysis.figures import analysis_figures
from analysis.inputs import load_vocabulary
from analysis.recognition import analyse_recognition
from analysis.utilities import estimate_utilities
from planner.utilities import UtilityTable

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
"""


@dataclass(frozen=True)
class UtilityChanges:
    """Entries whose utility differs between the planner's previous and updated tables."""

    previous: str
    updated: str
    changes: pd.DataFrame
    plan_changes: str | None = None


@dataclass(frozen=True)
class ReportInputs:
    """What a report covers; every part is optional."""

    title: str = "propcomm analysis report"
    sources: tuple[str, ...] = ()
    ratings: pd.DataFrame | None = None
    responses: pd.DataFrame | None = None
    utility_changes: UtilityChanges | None = None
    notes: tuple[str, ...] = field(default_factory=tuple)


def utility_changes(
    previous: UtilityTable, updated: UtilityTable, plan_changes: str | None = None
) -> UtilityChanges:
    """Return the entries added, removed or changed between two utility tables."""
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
                                 "previous": old, "updated": new, "change": delta})
    return UtilityChanges(
        previous=previous.source_label,
        updated=updated.source_label,
        changes=pd.DataFrame(rows, columns=["property", "element", "repetitions", "previous",
                                            "updated", "change"]),
        plan_changes=plan_changes,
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


def _utilities_section(ratings: pd.DataFrame) -> str:
    """Return the utilities section: bars, fit message and the table."""
    table, fit = estimate_utilities(ratings)
    parts = ["<h2>Utilities</h2>",
             f"<p>{ratings['participant'].nunique()} participants, {len(ratings)} ratings, "
             f"{len(table)} clips. Utility is the mean rating (the published definition); "
             "CIs come from a bootstrap over participants; the mixed estimate from "
             "MixedLM rating ~ 0 + C(clip) with participant random intercepts.</p>"]
    if fit is not None:
        parts.append(f'<p class="note">{html.escape(fit.message())}</p>')
    parts += [_figure(t, p) for t, p in analysis_figures(utilities=table)]
    parts.append(_table(table))
    return "\n".join(parts)


def _recognition_section(responses: pd.DataFrame) -> str:
    """Return the recognition section: curve, heatmaps, rates and trend tests."""
    results = analyse_recognition(responses, load_vocabulary().properties)
    parts = ["<h2>Recognition</h2>",
             f"<p>{responses['participant'].nunique()} participants, {len(responses)} answers. "
             "Wilson 95% CIs; p against chance is the exact one-sided binomial test "
             "against 1/8.</p>"]
    figures = analysis_figures(rates=results.rates, confusions=results.confusions)
    parts += [_figure(t, p) for t, p in figures]
    parts += ["<h3>Recognition rate per time ratio</h3>", _table(results.rates)]
    ca = results.trend["cochran_armitage"]
    if ca["statistic"] is not None:
        parts.append(f"<p>Cochran–Armitage trend over the time ratio: z = {ca['statistic']:.3f}, "
                     f"two-sided p = {ca['p_two_sided']:.3g}.</p>")
    gee = results.trend.get("gee")
    if gee and gee.get("coefficient") is not None:
        parts.append(
            "<p>Logistic GEE (exchangeable within participant): odds ratio per unit time "
            f"ratio {gee['odds_ratio_per_unit']:.3f} (95% CI {gee['ci_low']:.3f}–"
            f"{gee['ci_high']:.3f}), p = {gee['p_value']:.3g}.</p>")
    elif gee:
        parts.append(f"<p>GEE not fitted: {html.escape(str(gee.get('error')))}</p>")
    parts += ["<h3>Per-property recognition</h3>", _table(results.property_rates)]
    for ratio, matrix in results.confusions.items():
        parts.append(f"<h3>Confusion matrix, time ratio {ratio:g}</h3>")
        parts.append(matrix.to_html(border=0))
    return "\n".join(parts)


def _changes_section(changes: UtilityChanges) -> str:
    """Return the section listing how the planner's utility table changed."""
    parts = ["<h2>Planner utility table changes</h2>",
             f"<p>Previous: {html.escape(changes.previous)}<br>"
             f"Updated: {html.escape(changes.updated)}</p>",
             f"<p>{len(changes.changes)} entries changed.</p>"]
    if len(changes.changes):
        parts.append(_table(changes.changes))
    if changes.plan_changes:
        parts += ["<h3>Plans that change</h3>",
                  f"<pre>{html.escape(changes.plan_changes)}</pre>"]
    return "\n".join(parts)


def render_report(inputs: ReportInputs) -> str:
    """Return the report as one self-contained HTML document."""
    when = datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC")
    body = [f"<h1>{html.escape(inputs.title)}</h1>", f"<p>Generated {when}.</p>"]
    if inputs.sources:
        items = "".join(f"<li>{html.escape(s)}</li>" for s in inputs.sources)
        body.append(f"<p>Sources:</p><ul>{items}</ul>")
    body += [f'<p class="note">{html.escape(n)}</p>' for n in inputs.notes]
    if inputs.utility_changes is not None:
        body.append(_changes_section(inputs.utility_changes))
    has_answers = False
    if inputs.ratings is not None and len(inputs.ratings):
        body.append(_utilities_section(inputs.ratings))
        has_answers = True
    if inputs.responses is not None and len(inputs.responses):
        body.append(_recognition_section(inputs.responses))
        has_answers = True
    if not has_answers:
        body.append("<p>No answers to analyse yet.</p>")
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{html.escape(inputs.title)}</title><style>{_STYLE}</style></head>"
            "<body>\n" + "\n".join(body) + "\n</body></html>\n")


def write_report(document: str, path: Path) -> Path:
    """Write the report atomically (temp file, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    with os.fdopen(fd, "w", encoding="utf-8") as handle:
        handle.write(document)
    os.replace(tmp, path)
    return path


def report_sources(files: Sequence[Path], slugs: Sequence[str]) -> tuple[str, ...]:
    """Return human-readable source lines for the report header."""
    return tuple([*(f"file {f}" for f in files), *(f"study {s}" for s in slugs)])
