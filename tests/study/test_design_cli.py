"""`propcomm study design`: the first arrivals' trial orders and their balance summary."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from click.testing import CliRunner, Result

from study.design import design_rows, trial_list
from study.design_cli import arrival_rows, design_command, manifest_clips


def run(*args: str) -> Result:
    return CliRunner().invoke(design_command, list(args))


def test_arrivals_fill_the_least_filled_row_lowest_first() -> None:
    assert arrival_rows(3, 7) == [0, 1, 2, 0, 1, 2, 0]
    assert arrival_rows(48, 2) == [0, 1]


def test_json_orders_from_a_manifest(rating_manifest: Path) -> None:
    r = run("--kind", "rating", "--clips", str(rating_manifest), "--participants", "8", "--json")
    assert r.exit_code == 0, r.output
    orders = json.loads(r.output)
    clips = manifest_clips(rating_manifest, "rating")
    rows = design_rows("rating", clips)
    assert [o["participant"] for o in orders] == list(range(1, 9))
    assert [o["row"] for o in orders] == [i % rows for i in range(8)]
    for order in orders:
        expected = trial_list("rating", clips, order["row"])
        assert [t["clip_id"] for t in order["trials"]] == [t.clip_id for t in expected]
        first = order["trials"][0]
        assert set(first) >= {"clip_id", "property", "element", "repetitions", "time_ratio"}
        assert first["catch_expected"] is None
        assert {t["property"] for t in order["trials"]} == {"hot", "cold", "heavy"}


def test_json_lists_catch_trials(rating_manifest: Path) -> None:
    r = run("--kind", "rating", "--clips", str(rating_manifest), "--participants", "3",
            "--catch-trials", "2", "--json")
    assert r.exit_code == 0, r.output
    for order in json.loads(r.output):
        catch = [t for t in order["trials"] if t["catch_expected"] is not None]
        assert len(catch) == 2 and len(order["trials"]) == 8
        assert all(t["catch_instruction"] for t in catch)


def _clip_range(output: str) -> tuple[float, float]:
    found = re.search(r"clips within their blocks: ([\d.]+) \.\. ([\d.]+)", output)
    assert found, output
    return float(found.group(1)), float(found.group(2))


def test_catalogue_rating_summary_meets_the_bound() -> None:
    r = run("--kind", "rating", "--from-catalogue", "--participants", "20")
    assert r.exit_code == 0, r.output
    assert "first 20 arrivals: 20 distinct rows" in r.output
    assert "mean position of each block in the session" in r.output
    assert re.search(r"^  hot +0\.\d\d$", r.output, re.M)  # one line per property block
    low, high = _clip_range(r.output)
    assert 0.35 <= low <= high <= 0.65
    assert "worst clip rating-" in r.output


def test_catalogue_rating_json_has_every_clip_once() -> None:
    r = run("--kind", "rating", "--from-catalogue", "--participants", "2", "--json")
    assert r.exit_code == 0, r.output
    first, second = json.loads(r.output)
    ids = [t["clip_id"] for t in first["trials"]]
    assert len(ids) == len(set(ids)) > 100
    assert sorted(ids) == sorted(t["clip_id"] for t in second["trials"])
    assert ids != [t["clip_id"] for t in second["trials"]]
    assert all(re.fullmatch(r"rating-[a-z]+-[a-z0-9-]+-r[1-4]", i) for i in ids)


def test_catalogue_recognition_with_ratios() -> None:
    r = run("--kind", "recognition", "--from-catalogue", "--ratios", "1,2",
            "--participants", "4", "--json")
    assert r.exit_code == 0, r.output
    orders = json.loads(r.output)
    for order in orders:
        trials = order["trials"]
        assert len(trials) == 16
        assert {t["time_ratio"] for t in trials[:8]} in ({1.0}, {2.0})
        assert {t["clip_id"] for t in trials} == {
            f"recognition-{t['property']}-ratio{t['time_ratio']:g}" for t in trials}
    plain = run("--kind", "recognition", "--from-catalogue", "--ratios", "1,2",
                "--participants", "4")
    assert plain.exit_code == 0, plain.output
    assert "2 blocks (one per time ratio)" in plain.output


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--kind", "rating", "--participants", "2"], "Give --clips MANIFEST or --from-catalogue"),
        (["--kind", "rating", "--from-catalogue", "--clips", "m.json", "--participants", "2"],
         "not both"),
        (["--kind", "rating", "--from-catalogue", "--ratios", "1,2", "--participants", "2"],
         "--ratios applies to recognition clips only"),
        (["--kind", "recognition", "--from-catalogue", "--ratios", "1,x", "--participants", "2"],
         "'1,x' is not a comma-separated list of numbers"),
        (["--kind", "recognition", "--from-catalogue", "--ratios", "0.5", "--participants", "2"],
         "0.5"),
        (["--kind", "rating", "--from-catalogue", "--participants", "0"], "--participants"),
        (["--kind", "ratings", "--from-catalogue", "--participants", "2"], "'ratings'"),
        (["--kind", "rating", "--clips", "nope.json", "--participants", "2"],
         "no such clip manifest"),
    ],
)
def test_bad_input_is_named(args: list[str], message: str) -> None:
    r = run(*args)
    assert r.exit_code != 0
    assert message in r.output


def test_too_many_catch_trials_and_wrong_kind(rating_manifest: Path) -> None:
    r = run("--kind", "rating", "--clips", str(rating_manifest), "--participants", "1",
            "--catch-trials", "6")
    assert r.exit_code == 1 and "catch_trials must be 0..5 for 6 ordinary trials" in r.output
    r = run("--kind", "recognition", "--clips", str(rating_manifest), "--participants", "1")
    assert r.exit_code == 1 and "no recognition clips" in r.output
