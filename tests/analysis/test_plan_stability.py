"""`analyze plan-stability`: per-plan change probabilities, the verdict, and bad input."""

from __future__ import annotations

import json

import pandas as pd
import pytest
from click.testing import CliRunner

from analysis.simulate import simulate_ratings
from planner.catalogue import load_catalogue
from planner.common.cli import main
from planner.utilities import TABLE2_PATH, load_utilities


def table2_truth() -> dict[tuple[str, str, int], float]:
    table = load_utilities(TABLE2_PATH)
    defaults = set(load_catalogue().default_sequence)
    return {(p, e, r): float(u) for p in table.properties
            for e, values in table.elements(p).items() if e not in defaults
            for r, u in enumerate(values, start=1) if u is not None}


@pytest.fixture(scope="module")
def ratings_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("ratings") / "ratings.csv"
    simulate_ratings(table2_truth(), participants=12, seed=7).to_csv(path, index=False)
    return path


def run(*args: str):
    return CliRunner().invoke(main, ["analyze", "plan-stability", *args])


@pytest.mark.parametrize("method", ["posterior", "bootstrap"])
def test_every_plan_gets_a_change_probability(ratings_file, tmp_path, method: str) -> None:
    out = tmp_path / "out"
    result = run("--ratings", str(ratings_file), "--method", method, "--draws", "200",
                 "--out", str(out))
    assert result.exit_code == 0, result.output
    assert "chance that any of the 40 plans changes" in result.output
    assert "not stable yet" in result.output
    rows = pd.read_csv(out / "plan_stability.csv")
    assert len(rows) == 40 and set(rows["property"]) == set(load_utilities(TABLE2_PATH)
                                                             .properties)
    assert rows["change_probability"].between(0, 1).all()
    verdict = json.loads((out / "plan_stability.json").read_text())
    assert verdict["stable"] is False and verdict["draws"] == 200
    assert verdict["any_change_probability"] >= rows["change_probability"].max()
    # Smelly at ratio 1 is far ahead of its rivals (5.40 against 2.95): settled.
    smelly = rows[(rows["property"] == "smelly") & (rows["time_ratio"] == 1.0)]
    assert smelly["change_probability"].item() < 0.05


def test_with_a_wide_tolerance_the_plans_are_called_stable(ratings_file) -> None:
    result = run("--ratings", str(ratings_file), "--draws", "200", "--tolerance", "6")
    assert result.exit_code == 0, result.output
    assert "stable: recruiting more participants is unlikely to change a plan" in result.output
    assert "better by more than 6 utility" in result.output


@pytest.mark.parametrize(("args", "message"), [
    (["--threshold", "1.5"], "--threshold must lie between 0 and 1, got 1.5"),
    (["--draws", "10"], "--draws must be at least 100, got 10"),
    (["--tolerance", "-1"], "--tolerance must be >= 0, got -1"),
])
def test_bad_settings_are_refused_naming_them(ratings_file, tmp_path, args, message) -> None:
    out = tmp_path / "out"
    result = run("--ratings", str(ratings_file), "--out", str(out), *args)
    assert result.exit_code != 0
    assert message in result.output
    assert not out.exists()


def test_recognition_answers_are_refused(tmp_path) -> None:
    path = tmp_path / "recognition.csv"
    pd.DataFrame([{"participant": "p", "time_ratio": 1.0, "shown_property": "hot",
                   "chosen_property": "hot"}]).to_csv(path, index=False)
    result = run("--ratings", str(path))
    assert result.exit_code != 0 and "rating" in result.output
