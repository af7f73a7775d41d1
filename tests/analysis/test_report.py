"""The HTML report: self-contained, with the figures, tables and utility-table changes."""

from __future__ import annotations

import base64
import re
from pathlib import Path

import numpy as np
import pandas as pd
from click.testing import CliRunner

from analysis.figures import analysis_figures
from analysis.inputs import METHOD_PROPERTIES
from analysis.report import ReportInputs, render_report
from analysis.simulate import Clip, simulate_ratings
from analysis.utilities import estimate_utilities
from planner.cli import main
from planner.utilities import TABLE2_PATH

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
    tmp_path: Path, true_utilities: dict[Clip, float]
) -> None:
    ratings, responses = _ratings(tmp_path, true_utilities), _responses(tmp_path)
    runner = CliRunner()
    result = runner.invoke(main, ["analyze", "utilities", "--ratings", str(ratings),
                                  "--out", str(tmp_path / "u"), "--n-boot", "200"])
    assert result.exit_code == 0, result.output
    out = tmp_path / "report.html"
    result = runner.invoke(main, [
        "report", "--ratings", str(ratings), "--responses", str(responses),
        "--previous", str(TABLE2_PATH), "--updated", str(tmp_path / "u" / "utility_table.json"),
        "--out", str(out), "--title", "Loop report",
    ])
    assert result.exit_code == 0, result.output
    assert f"report: {out}" in result.output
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

