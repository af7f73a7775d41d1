"""The HTML report: self-contained, with the figures, tables and utility-table changes."""

from __future__ import annotations

import base64
import os
import re
import stat
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from types import MappingProxyType

import numpy as np
import pandas as pd
import pytest

from analysis.figures import analysis_figures
from analysis.inputs import METHOD_PROPERTIES, validate_ratings
from analysis.report import ReportInputs, plan_changes, render_report, write_report
from analysis.simulate import Clip, simulate_ratings
from analysis.utilities import estimate_utilities
from planner.catalogue import load_catalogue
from planner.generator import plan_sequence
from planner.utilities import TABLE2_PATH, UtilityTable, install_utilities, load_utilities

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _responses(tmp_path: Path) -> Path:
    rng = np.random.default_rng(0)
    rows = [
        {"participant": f"p{p}", "time_ratio": ratio, "shown_property": shown,
         "chosen_property": shown if rng.random() < 0.2 * ratio else "heavy"}
        for p in range(10) for ratio in (1.0, 2.0, 3.0) for shown in METHOD_PROPERTIES
    ]
    path = tmp_path / "recognition.csv"
    pd.DataFrame(rows).to_csv(path, index=False)
    return path


def _ratings(tmp_path: Path, truth: dict[Clip, float]) -> Path:
    path = tmp_path / "ratings.csv"
    simulate_ratings(truth, participants=12, seed=2).to_csv(path, index=False)
    return path


def _images(document: str) -> list[bytes]:
    return [base64.b64decode(m) for m in re.findall(r'src="data:image/png;base64,([^"]+)"',
                                                   document)]


def test_figures_are_pngs(true_utilities: dict[Clip, float]) -> None:
    ratings = simulate_ratings(true_utilities, participants=5, seed=1)
    table, _ = estimate_utilities(ratings, n_boot=200, mixed=False)
    figures = analysis_figures(utilities=table)
    assert [t for t, _ in figures] == ["Utilities per key element (mean rating, 95% CI)"]
    assert figures[0][1].startswith(PNG_MAGIC)


def test_report_from_files_has_figures_tables_and_changes(
    tmp_path: Path, true_utilities: dict[Clip, float],
    cli: Callable[[list[str]], str],
) -> None:
    ratings, responses = _ratings(tmp_path, true_utilities), _responses(tmp_path)
    cli(["analyze", "utilities", "--ratings", str(ratings),
         "--out", str(tmp_path / "u"), "--n-boot", "200"])
    out = tmp_path / "report.html"
    output = cli([
        "report", "--ratings", str(ratings), "--responses", str(responses),
        "--previous", str(TABLE2_PATH), "--updated", str(tmp_path / "u" / "utility_table.json"),
        "--out", str(out), "--title", "Loop report",
    ])
    assert f"report: {out}" in output
    document = out.read_text()
    images = _images(document)
    assert len(images) == 3 and all(i.startswith(PNG_MAGIC) for i in images)
    for title in ("Utilities per key element", "Recognition rate versus time ratio",
                  "Confusion matrices"):
        assert title in document
    assert "<title>Loop report</title>" in document
    assert "Planner utility table changes" in document
    # Every rated clip's utility now differs from Table II, so each shows up as a change.
    assert f"{len(true_utilities)} entries changed" in document
    assert "Confusion matrix, time ratio 3" in document
    assert "http://" not in document and "https://" not in document


def test_report_without_answers_says_so(tmp_path: Path) -> None:
    document = render_report(ReportInputs(title="empty"))
    assert "No answers to analyse yet." in document



def _table_with(table: UtilityTable, values: dict[tuple[str, str, int], float]) -> UtilityTable:
    """Return a copy of `table` with some entries set to other utilities."""
    rows = {p: {e: list(v) for e, v in row.items()} for p, row in table.rows.items()}
    for (prop, element, reps), value in values.items():
        rows[prop][element][reps - 1] = value
    frozen = {p: MappingProxyType({e: tuple(v) for e, v in r.items()}) for p, r in rows.items()}
    return UtilityTable(table.provenance, MappingProxyType(frozen))


def test_plans_count_as_changed_only_when_their_sequence_changes() -> None:
    table2 = load_utilities(TABLE2_PATH)
    plan = plan_sequence("hot", 3.0, utilities=table2)
    defaults = set(load_catalogue().default_sequence)
    chosen = [(e.element, e.repetitions) for e in plan.key_elements()
              if e.element not in defaults]
    assert chosen, "hot at ratio 3 should use a property-specific element"
    element, reps = chosen[0]
    current = table2.utility("hot", element, reps)
    bumped = _table_with(table2, {("hot", element, reps): min(3.0, current + 0.05)})
    same = plan_changes(table2, bumped, ratios=(3.0,))
    assert [(c.property, c.time_ratio) for c in same.utility_only] == [("hot", 3.0)]
    assert same.sequence == ()

    # Every element of the plan now hinders recognition: the plan must drop them.
    worse = _table_with(table2, {("hot", e, r): -3.0 for e, r in chosen})
    changed = plan_changes(table2, worse, ratios=(3.0,))
    assert [(c.property, c.time_ratio) for c in changed.sequence] == [("hot", 3.0)]
    assert changed.utility_only == ()

    sources = MappingProxyType({("hot", element, reps): "carried_over"})
    marked = plan_changes(table2, replace(bumped, sources=sources), ratios=(3.0,))
    assert [c.carried_over for c in marked.relying_on_carried] == [
        (f"{element} x{reps}" if reps > 1 else element,)]


def test_report_shows_the_simulated_banner_only_when_participants_were_simulated(
    tmp_path: Path, true_utilities: dict[Clip, float]
) -> None:
    ratings = simulate_ratings(true_utilities, participants=6, seed=2)
    real = render_report(ReportInputs(ratings=validate_ratings(ratings)))
    assert "SIMULATED PARTICIPANTS" not in real
    ratings["simulated"] = 1
    simulated = render_report(ReportInputs(ratings=validate_ratings(ratings)))
    assert 'class="simulated"' in simulated
    assert "SIMULATED PARTICIPANTS: 6 of 6 rating participants were simulated" in simulated


def test_report_reads_the_utilities_it_is_given_instead_of_estimating_again(
    tmp_path: Path, true_utilities: dict[Clip, float],
    cli: Callable[[list[str]], str],
) -> None:
    ratings = _ratings(tmp_path, true_utilities)
    folder = tmp_path / "u"
    cli(["analyze", "utilities", "--ratings", str(ratings),
         "--out", str(folder), "--n-boot", "200"])
    written = pd.read_csv(folder / "utilities.csv")
    # A value no estimate from these ratings would give: the report must show this one.
    written.loc[0, ["ci_low", "mean", "ci_high"]] = [2.5, 2.71828, 2.9]
    written.to_csv(folder / "utilities.csv", index=False)
    out = tmp_path / "report.html"
    cli(["report", "--ratings", str(ratings), "--previous",
         str(TABLE2_PATH), "--updated",
         str(folder / "utility_table.json"), "--out", str(out)])
    document = out.read_text()
    assert f"Read from {folder}" in document and "<td>2.72</td>" in document
    # Entries the study did not rate are counted, and plans using them say so.
    carried = load_utilities(folder / "utility_table.json").provenance.extra[
        "carried_over_entries"]
    assert (f"{len(true_utilities)} were measured in this study and {carried} carried over"
            in document)
    assert "rely on an entry this study did not measure" in document
    assert "plan(s) change their sequence of key elements" in document

    alone = tmp_path / "alone.html"
    cli(["report", "--ratings", str(ratings), "--out", str(alone)])
    assert "Estimated for this report" in alone.read_text()
    assert "<td>2.72</td>" not in alone.read_text()


def test_report_names_both_intervals_hu_and_the_gee_correction(
    tmp_path: Path, cli: Callable[[list[str]], str],
) -> None:
    out = tmp_path / "report.html"
    cli(["report", "--responses", str(_responses(tmp_path)),
         "--out", str(out), "--n-boot", "200"])
    document = out.read_text()
    assert "treats every answer as independent" in document
    assert "resamples whole participants (200 resamples, seed 0" in document
    assert "Unbiased hit rate (Hu) per property and time ratio" in document
    assert "bias-reduced sandwich (Mancl and DeRouen 2001)" in document
    assert "Exclusions (recognition answers)" in document


def test_report_file_follows_the_umask(tmp_path: Path) -> None:
    old = os.umask(0o022)
    try:
        path = write_report("<html></html>", tmp_path / "r.html")
    finally:
        os.umask(old)
    assert stat.S_IMODE(path.stat().st_mode) == 0o644


def test_report_on_an_installed_table_reads_the_analysis_it_was_installed_from(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, true_utilities: dict[Clip, float],
    cli: Callable[[list[str]], str],
) -> None:
    monkeypatch.setenv("PROPCOMM_INSTANCE", str(tmp_path / "instance"))
    ratings = _ratings(tmp_path, true_utilities)
    folder = tmp_path / "u"
    cli(["analyze", "utilities", "--ratings", str(ratings),
         "--out", str(folder), "--n-boot", "200", "--seed", "3"])
    installed = install_utilities(folder / "utility_table.json")
    # The install keeps which entries were measured.
    assert load_utilities(installed).sources == load_utilities(
        folder / "utility_table.json").sources
    out = tmp_path / "report.html"
    cli(["report", "--ratings", str(ratings), "--previous",
         str(TABLE2_PATH), "--updated", str(installed),
         "--out", str(out)])
    document = out.read_text()
    assert f"Read from {folder}" in document
    assert f"{len(true_utilities)} were measured in this study" in document
