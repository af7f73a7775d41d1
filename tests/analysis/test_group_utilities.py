"""Utilities per group of participants, partially pooled (issue 12, part 5)."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from analysis.simulate import simulate_ratings
from analysis.utilities import (
    GroupingError,
    age_band,
    estimate_group_utilities,
    participant_groups,
)
from planner.utilities import load_utilities


def two_groups(true: dict, differ: list, seed: int, shift: float = 0.75,
               sizes: tuple[int, int] = (20, 20)) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Return ratings of two groups whose true utilities differ by 2*shift on `differ`."""
    first, second = dict(true), dict(true)
    for clip in differ:
        first[clip] += shift
        second[clip] -= shift
    a = simulate_ratings(first, sizes[0], seed=seed)
    b = simulate_ratings(second, sizes[1], seed=seed + 100)
    b["participant"] = b["participant"].str.replace("sim", "other")
    ratings = pd.concat([a, b], ignore_index=True)
    people = pd.DataFrame({"participant": ratings["participant"].unique()})
    people["gender"] = np.where(people["participant"].str.startswith("other"), "m", "f")
    people["age"] = np.where(people["gender"] == "m", "52", "24")
    return ratings, people


def test_groups_that_differ_on_few_clips(make_utilities) -> None:
    true = make_utilities(3)
    differ = list(true)[:3]
    ratings, people = two_groups(true, differ, seed=13)
    result = estimate_group_utilities(ratings, participant_groups(ratings, people, "gender"),
                                      "gender")
    table = result.differences.set_index(["property", "element", "repetitions"])
    truly = table.index.isin(differ)
    # The clips that truly differ are found and keep most of their difference (2 x 0.75).
    assert table["credible"][truly].all()
    assert table["specific"][truly].mean() > 0.9
    assert int(table["credible"][~truly].sum()) <= 1
    # The rest are pulled together: their clip-specific gap shrinks against the raw one.
    raw_gap = (table["raw_difference"] - table["level_difference"])[~truly].abs().mean()
    shrunk_gap = table["specific"][~truly].abs().mean()
    assert shrunk_gap < 0.6 * raw_gap, (shrunk_gap, raw_gap)
    assert set(result.tables) == {"f", "m"}
    for frame in result.tables.values():
        assert (frame["ci_low"] <= frame["mean"]).all()
        assert (frame["mean"] <= frame["ci_high"]).all()


def test_identical_groups_pool_together(make_utilities) -> None:
    ratings, people = two_groups(make_utilities(5), [], seed=21)
    result = estimate_group_utilities(ratings, participant_groups(ratings, people, "gender"),
                                      "gender")
    assert not result.differences["credible"].any()
    f, m = result.tables["f"], result.tables["m"]
    raw = (f["raw_mean"] - m["raw_mean"]).abs().mean()
    pooled = (f["mean"] - m["mean"] - (result.levels["f"] - result.levels["m"])).abs().mean()
    assert pooled < 0.5 * raw


def test_small_groups_are_refused(make_utilities) -> None:
    ratings, people = two_groups(make_utilities(1), [], seed=3, sizes=(8, 3))
    groups = participant_groups(ratings, people, "gender")
    with pytest.raises(GroupingError, match=r"at least two groups of 5.*f: 8, m: 3"):
        estimate_group_utilities(ratings, groups, "gender")
    people.loc[people["participant"] == people["participant"].iloc[0], "gender"] = "x"
    result = estimate_group_utilities(ratings, participant_groups(ratings, people, "gender"),
                                      "gender", min_participants=3)
    assert result.refused == {"x": 1}
    assert any("refused: gender=x has 1 participant" in line for line in result.lines())
    with pytest.raises(GroupingError, match="no participant column 'gendr'.*gender"):
        participant_groups(ratings, people, "gendr")


def test_age_band_is_derived_from_age() -> None:
    assert [age_band(a) for a in ("18", 29, "30", 64.0, 65, "", None)] == [
        "18-29", "18-29", "30-44", "45-64", "65+", None, None]


def test_cli_by_writes_one_table_per_group(
    tmp_path: Path, make_utilities, cli: Callable[[list[str]], str],
    refused: Callable[[list[str]], str],
) -> None:
    true = make_utilities(2)
    ratings, people = two_groups(true, list(true)[:2], seed=7)
    ratings.to_csv(tmp_path / "ratings.csv", index=False)
    people.to_csv(tmp_path / "participants.csv", index=False)
    out = tmp_path / "out"
    output = cli(["analyze", "utilities", "--ratings",
                  str(tmp_path / "ratings.csv"), "--out", str(out),
                  "--n-boot", "100", "--by", "age_band", "--no-base"])
    assert "groups by age_band: 18-29 (20 participants), 45-64 (20 participants)" in output
    pooled = pd.read_csv(out / "utilities.csv")
    for band in ("18-29", "45-64"):
        table = pd.read_csv(out / "groups" / band / "utilities.csv")
        assert list(table.columns[:len(pooled.columns)]) == list(pooled.columns)
        planner_table = load_utilities(out / "groups" / band / "utility_table.json")
        assert planner_table.provenance.extra["group"] == band
        assert planner_table.provenance.n == 20
    summary = json.loads((out / "groups" / "summary.json").read_text())
    assert summary["by"] == "age_band" and summary["folders"] == {"18-29": "18-29",
                                                                  "45-64": "45-64"}
    output = refused(["analyze", "utilities", "--ratings",
                      str(tmp_path / "ratings.csv"), "--out",
                      str(tmp_path / "x"), "--by", "gender",
                      "--min-group", "25", "--no-base"])
    assert "needs at least two groups of 25" in output
    assert not (tmp_path / "x").exists()


@pytest.mark.slow
def test_report_has_a_section_per_grouping(
    tmp_path: Path, make_utilities, cli: Callable[[list[str]], str],
) -> None:
    true = make_utilities(4)
    ratings, people = two_groups(true, list(true)[:3], seed=17)
    people["recruiter"] = np.where(people.index % 2 == 0, "panel-a", "panel-b")
    ratings.to_csv(tmp_path / "ratings.csv", index=False)
    people.to_csv(tmp_path / "participants.csv", index=False)
    target = tmp_path / "report.html"
    cli(["report", "--ratings", str(tmp_path / "ratings.csv"),
         "--by", "gender", "--by", "recruiter",
         "--n-boot", "100", "--out", str(target)])
    document = target.read_text()
    assert "<h2>Utilities by gender</h2>" in document
    assert "<h2>Utilities by recruiter</h2>" in document
    assert "Clips that differ credibly" in document
    assert "spike-and-slab" in document
    # The folder `analyze utilities --by` wrote brings its grouping into the report too.
    out = tmp_path / "analysis"
    cli(["analyze", "utilities", "--ratings",
         str(tmp_path / "ratings.csv"), "--out", str(out),
         "--n-boot", "100", "--by", "gender", "--no-base"])
    cli(["report", "--utilities", str(out), "--out",
         str(tmp_path / "second.html")])
    assert "<h2>Utilities by gender</h2>" in (tmp_path / "second.html").read_text()
