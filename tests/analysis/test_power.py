"""`design power`: sample sizes by simulation, the clustered interval, and bad pilots."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from analysis.power import clustered_width
from analysis.simulate import simulate_ratings
from planner.common.cli import main

from .test_plan_stability import table2_truth


def run(*args: str):
    return CliRunner().invoke(main, ["design", "power", *args])


def test_clustered_width_is_the_sandwich_interval() -> None:
    # Three participants, two trials each: 2, 1 and 0 right; rate 1/2.
    correct = np.array([[2.0, 1.0, 0.0]])
    shown = np.full((1, 3), 2.0)
    spread = (2 - 1) ** 2 + 0 + (0 - 1) ** 2
    expected = 2 * 1.959963984540054 * np.sqrt(3 / 2 * spread) / 6
    assert clustered_width(correct, shown)[0] == pytest.approx(expected)
    # Clustering widens: the same six answers split evenly give a narrower interval.
    even = clustered_width(np.array([[1.0, 1.0, 1.0]]), shown)[0]
    assert even < expected


def test_recognition_default_prior_finds_the_smallest_size() -> None:
    result = run("--kind", "recognition", "--target", "0.3", "--participants", "5,40",
                 "--studies", "60", "--json")
    assert result.exit_code == 0, result.output
    data = json.loads(result.output)
    assert [r["participants"] for r in data["rows"]] == [5, 40]
    assert data["rows"][0]["assurance"] < 0.8 <= data["rows"][1]["assurance"]
    assert data["needed"] == 40
    assert "Table II plans" in data["prior"]


def test_recognition_pilot_is_resampled(tmp_path) -> None:
    rows = [{"participant": f"p{p}", "time_ratio": r, "shown_property": s,
             "chosen_property": s if (p + i) % 3 else "smelly"}
            for p in range(6) for r in (1.0, 2.0)
            for i, s in enumerate(("hot", "heavy", "light", "fragile"))]
    pd.DataFrame(rows).to_csv(tmp_path / "recognition.csv", index=False)
    result = run("--kind", "recognition", "--pilot", str(tmp_path), "--target", "0.9",
                 "--participants", "3,30", "--studies", "30")
    assert result.exit_code == 0, result.output
    assert "6 pilot participants, resampled whole" in result.output
    assert "participants meet the target" in result.output


def test_rating_pilot_sets_the_prior(tmp_path) -> None:
    simulate_ratings(table2_truth(), participants=4, seed=1).to_csv(tmp_path / "ratings.csv",
                                                                     index=False)
    result = run("--kind", "rating", "--pilot", str(tmp_path / "ratings.csv"), "--target",
                 "0.8", "--participants", "4", "--studies", "2", "--tolerance", "0.5",
                 "--json")
    assert result.exit_code == 0, result.output
    data = json.loads(result.output)
    assert data["kind"] == "rating" and len(data["rows"]) == 1
    assert "4 pilot participants' posterior means" in data["prior"]


@pytest.mark.parametrize(("kind", "export", "message"), [
    ("rating", "recognition.csv", "is not a rating study's: it holds a recognition study's"),
    ("recognition", "ratings.csv", "is not a recognition study's: it holds a rating study's"),
])
def test_a_pilot_of_another_kind_is_refused(tmp_path, kind, export, message) -> None:
    (tmp_path / export).write_text("participant\np1\n")
    result = run("--kind", kind, "--pilot", str(tmp_path), "--target", "0.5")
    assert result.exit_code != 0
    assert message in result.output


def test_a_pilot_csv_of_another_kind_is_refused(tmp_path) -> None:
    path = tmp_path / "answers.csv"
    pd.DataFrame([{"participant": "p", "time_ratio": 1.0, "shown_property": "hot",
                   "chosen_property": "hot"}]).to_csv(path, index=False)
    result = run("--kind", "rating", "--pilot", str(path), "--target", "0.5")
    assert result.exit_code != 0
    assert "looks like a recognition export" in result.output


@pytest.mark.parametrize(("args", "message"), [
    (["--kind", "recognition", "--target", "2"], "interval width between 0 and 1, got 2.0"),
    (["--kind", "rating", "--target", "1.5"], "probability between 0 and 1, got 1.5"),
    (["--kind", "recognition", "--target", "0.2", "--participants", "1"],
     "sizes of at least 2"),
    (["--kind", "recognition", "--target", "0.2", "--participants", "a,b"],
     "expected whole numbers"),
])
def test_bad_settings_are_refused_naming_them(args, message: str) -> None:
    result = run(*args)
    assert result.exit_code != 0
    assert message in result.output
