"""`propcomm loop`: option errors, and one whole bots-driven cycle on a tiny clip set."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import pandas as pd
import pytest
from click.testing import CliRunner

from analysis.inputs import study_ratings
from analysis.loop import (
    completed_participants,
    count_plan_changes,
    serve_study,
    wait_for_participants,
)
from analysis.simulate import Clip
from planner.cli import main
from planner.utilities import TABLE2_PATH, active_utilities_path, load_utilities

# Two properties whose preferred elements at ratio 2 are unrepeated prepare elements.
PROPERTIES = ("heavy", "slippery")
RATIOS = ("1", "2")
#: Rated elements whose true utility the bots' response model turns negative.
LOWERED = {("heavy", "fail"): -2.0, ("slippery", "slip"): -2.0}
ELEMENTS = ("fail", "slip")


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--properties", "hot,warm"], "unknown 'warm'"),
        (["--properties", ","], "give at least one value"),
        (["--repetitions", "1,5"], "5 is outside 1..4"),
        (["--ratios", "1,x"], "'x' is not a number"),
        (["--ratios", "0.5"], "0.5 is outside 1..10"),
        (["--name", "Bad Name"], "lower-case letters"),
    ],
)
def test_bad_options_stop_before_anything_is_written(
    tmp_path: Path, args: list[str], message: str
) -> None:
    out = tmp_path / "loop"
    result = CliRunner().invoke(main, ["loop", "--out", str(out), *args])
    assert result.exit_code == 2
    assert message in result.output
    assert not out.exists()
    assert active_utilities_path() is None


def test_plan_changes_are_counted_from_the_diff_output(tmp_path: Path) -> None:
    lowered = _truth(tmp_path)
    result = CliRunner().invoke(main, ["utilities", "diff", str(TABLE2_PATH), str(lowered),
                                       "--ratios", ",".join(RATIOS)])
    assert result.exit_code == 0, result.output
    changed = [line for line in result.output.splitlines() if " at ratio " in line]
    assert changed and count_plan_changes(result.output) == len(changed)
    same = CliRunner().invoke(main, ["utilities", "diff", str(TABLE2_PATH), str(TABLE2_PATH)])
    assert count_plan_changes(same.output) == 0


def test_served_study_counts_participants_who_finished(
    tmp_path: Path, rating_manifest: Callable[[Path, tuple[Clip, ...]], Path],
    rating_study: Callable[[str, str, Path], None],
) -> None:
    database = f"sqlite:///{tmp_path / 'served.db'}"
    manifest = rating_manifest(tmp_path / "clips", (("light", "rotate", 1),
                                                    ("light", "rotate", 2)))
    rating_study(database, "served", manifest)
    runner = CliRunner()
    assert completed_participants(database, "served") == 0
    with serve_study(database, "127.0.0.1", 0, bots_only=True) as url:
        result = runner.invoke(main, ["bots", "--study", "served", "--n", "3", "--url", url,
                                      "--manifest", str(manifest), "--database-url", database])
        assert result.exit_code == 0, result.output
    assert completed_participants(database, "served") == 3
    # Enough have finished, so waiting returns at once.
    wait_for_participants(database, "served", 3, f"{url}/s/served")
    assert len(study_ratings(database, "served")) == 6


def _truth(tmp_path: Path) -> Path:
    """Write Table II with the LOWERED entries changed: the bots' true utilities."""
    data = json.loads(TABLE2_PATH.read_text())
    for entry in data["utilities"]:
        key = (entry["property"], entry["element"])
        if key in LOWERED:
            entry["utility"] = LOWERED[key]
    data["provenance"] = {**data["provenance"], "source": "loop test truth"}
    path = tmp_path / "truth.json"
    path.write_text(json.dumps(data))
    return path


@pytest.mark.slow
@pytest.mark.render
def test_bots_driven_loop_changes_the_planner_and_the_report_shows_it(tmp_path: Path) -> None:
    out, n = tmp_path / "loop", 6
    database = f"sqlite:///{tmp_path / 'loop.db'}"
    result = CliRunner().invoke(main, [
        "loop", "--out", str(out), "--name", "tiny", "--database-url", database,
        "--properties", ",".join(PROPERTIES), "--elements", ",".join(ELEMENTS),
        "--repetitions", "1,2,3,4", "--ratios", ",".join(RATIOS), "--n", str(n),
        "--width", "64", "--height", "36", "--fps", "4", "--n-boot", "200",
        "--truth", str(_truth(tmp_path)), "--workers", "1", "--seed", "3",
    ])
    assert result.exit_code == 0, result.output
    report = out / "report.html"
    assert f"report: {report}" in result.output

    # The planner's active table is now the measured one, versioned, with provenance.
    active = active_utilities_path()
    assert active is not None and active.parent.name == "utilities"
    table, table2 = load_utilities(active), load_utilities(TABLE2_PATH)
    assert table.provenance.source == "study tiny-rating"
    assert table.provenance.n == n
    assert table.provenance.extra["installed_from"].endswith("utility_table.json")
    for (prop, element), _ in LOWERED.items():
        assert table.utility(prop, element, 1) < 0 < table2.utility(prop, element, 1)
    # Entries the loop did not rate are carried over from the previous table.
    assert table.utility("light", "rotate", 2) == table2.utility("light", "rotate", 2)

    record = json.loads((out / "loop.json").read_text())
    assert record["finished"] and len(record["stages_done"]) == 12
    assert record["plans_changed"] >= 1
    changes = (out / "plans" / "changes.txt").read_text()
    before = json.loads((out / "plans" / "before.json").read_text())
    after = json.loads((out / "plans" / "after.json").read_text())
    assert len(before) == len(after) == len(PROPERTIES) * len(RATIOS)
    uses = {(p["property"], p["time_ratio"], e["element"]) for p in after for e in p["elements"]}
    assert ("heavy", 2.0, "fail") not in uses
    assert ("slippery", 2.0, "slip") not in uses
    before_uses = {(p["property"], p["time_ratio"], e["element"]) for p in before
                   for e in p["elements"]}
    assert {("heavy", 2.0, "fail"), ("slippery", 2.0, "slip")} <= before_uses

    # The recognition set was planned with the new table.
    manifest = json.loads((out / "clips" / "recognition" / "manifest.json").read_text())
    planned = [c["plan"] for c in manifest["clips"] if c["kind"] == "recognition"]
    assert len(planned) == len(PROPERTIES) * len(RATIOS)
    assert {Path(p["utilities_source"]).name for p in planned} == {active.name}
    rates = pd.read_csv(out / "analysis" / "recognition" / "recognition_rates.csv")
    assert rates["time_ratio"].tolist() == [1.0, 2.0]
    assert (rates["n"] == n * len(PROPERTIES)).all()

    document = report.read_text()
    assert "Planner utility table changes" in document
    for prop in PROPERTIES:
        assert f"{prop} at ratio 2" in changes and f"{prop} at ratio 2" in document
    assert document.count('src="data:image/png;base64,') == 3
    assert "Confusion matrix, time ratio 2" in document
