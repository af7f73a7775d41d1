"""The loop: option errors, its Python stages, and one whole bots-driven cycle on a tiny set."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import pandas as pd
import pytest
from click.testing import CliRunner

from analysis.bots_cli import bots_command, loop_command
from analysis.inputs import study_ratings
from analysis.loop import (
    LoopError,
    LoopSettings,
    completed_participants,
    install,
    make_plans,
    replan,
    serve_study,
    wait_for_participants,
)
from analysis.simulate import Clip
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
        (["--wait", "--playback-speed", "4"], "watch the clips in real time"),
    ],
)
def test_bad_options_stop_before_anything_is_written(
    tmp_path: Path, args: list[str], message: str
) -> None:
    out = tmp_path / "loop"
    result = CliRunner().invoke(loop_command, ["--out", str(out), *args])
    assert result.exit_code == 2
    assert message in result.output
    assert not out.exists()
    assert active_utilities_path() is None


def _table(tmp_path: Path, name: str, changes: dict[tuple[str, str], float],
           **provenance: object) -> Path:
    """Write Table II with some entries changed (and provenance fields added)."""
    data = json.loads(TABLE2_PATH.read_text())
    for entry in data["utilities"]:
        key = (entry["property"], entry["element"])
        if key in changes:
            entry["utility"] = changes[key]
    data["provenance"] = {**data["provenance"], "source": f"loop test {name}", **provenance}
    path = tmp_path / f"{name}.json"
    path.write_text(json.dumps(data))
    return path


def _truth(tmp_path: Path) -> Path:
    """Write Table II with the LOWERED entries changed: the bots' true utilities."""
    return _table(tmp_path, "truth", LOWERED)


def _settings(tmp_path: Path, **options: object) -> LoopSettings:
    return LoopSettings(out=tmp_path / "loop", database_url="sqlite://", name="t",
                        properties=PROPERTIES, ratios=(1.0, 2.0), **options)  # type: ignore[arg-type]


def test_replanning_counts_only_changed_sequences(tmp_path: Path) -> None:
    settings = _settings(tmp_path)
    table2 = load_utilities(TABLE2_PATH)
    lowered = replan(settings, TABLE2_PATH, _truth(tmp_path))
    changed = {(c.property, c.time_ratio) for c in lowered if c.kind == "sequence"}
    assert ("heavy", 2.0) in changed and ("slippery", 2.0) in changed
    # A higher utility for an entry the plan already uses changes its utility, not its
    # sequence: not a changed plan.
    plan = next(p for p in make_plans(settings, TABLE2_PATH)
                if (p.property, p.time_ratio) == ("heavy", 2.0))
    used = next(e for e in plan.key_elements() if e.utility > 0)
    data = json.loads(TABLE2_PATH.read_text())
    for entry in data["utilities"]:
        if (entry["property"], entry["element"], entry["repetitions"]) == (
                "heavy", used.element, used.repetitions):
            entry["utility"] = table2.utility("heavy", used.element, used.repetitions) + 0.1
    raised = tmp_path / "raised.json"
    raised.write_text(json.dumps(data))
    kinds = {(c.property, c.time_ratio): c.kind for c in replan(settings, TABLE2_PATH, raised)}
    assert kinds[("heavy", 2.0)] == "utility"
    assert all(kind != "sequence" for kind in kinds.values())


def test_a_simulated_table_is_installed_only_by_a_bots_run(tmp_path: Path) -> None:
    from planner.utilities import UtilityError

    simulated = _table(tmp_path, "simulated", LOWERED, simulated=True,
                       simulated_participants=6)
    lines: list[str] = []
    with pytest.raises(UtilityError, match="allow-simulated"):
        install(_settings(tmp_path, wait=True), simulated, lines.append)
    assert active_utilities_path() is None and lines == []
    installed = install(_settings(tmp_path), simulated, lines.append)
    assert active_utilities_path() == installed
    assert load_utilities(installed).provenance.simulated
    assert "allow_simulated=True" in lines[0] and "6 SIMULATED participants" in lines[0]


def test_real_participants_get_clips_in_real_time(tmp_path: Path) -> None:
    assert _settings(tmp_path).speed > 1 and _settings(tmp_path).simulated
    assert _settings(tmp_path, wait=True).speed == 1
    with pytest.raises(LoopError, match="real time"):
        _settings(tmp_path, wait=True, playback_speed=2.0)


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
        result = runner.invoke(bots_command, ["--study", "served", "--n", "3", "--url", url,
                                              "--manifest", str(manifest),
                                              "--database-url", database])
        assert result.exit_code == 0, result.output
    assert completed_participants(database, "served") == 3
    # Enough have finished, so waiting returns at once.
    wait_for_participants(database, "served", 3, f"{url}/s/served")
    assert len(study_ratings(database, "served")) == 6


@pytest.mark.slow
@pytest.mark.render
def test_bots_driven_loop_changes_the_planner_and_the_report_shows_it(tmp_path: Path) -> None:
    out, n = tmp_path / "loop", 6
    database = f"sqlite:///{tmp_path / 'loop.db'}"
    result = CliRunner().invoke(loop_command, [
        "--out", str(out), "--name", "tiny", "--database-url", database,
        "--properties", ",".join(PROPERTIES), "--elements", ",".join(ELEMENTS),
        "--repetitions", "1,2,3,4", "--ratios", ",".join(RATIOS), "--n", str(n),
        "--width", "64", "--height", "36", "--fps", "4", "--n-boot", "200",
        "--truth", str(_truth(tmp_path)), "--workers", "1", "--seed", "3",
    ])
    assert result.exit_code == 0, result.output
    report = out / "report.html"
    assert f"report: {report}" in result.output
    # The loop says that its clips run faster than real time and that it installed a
    # table from simulated participants on purpose.
    assert "playback speed 10x" in result.output
    assert "with allow_simulated=True" in result.output and "SIMULATED" in result.output
    # One bot per study checked the steps the server must refuse.
    assert result.output.count("refused as they must be: ") == 2

    # The planner's active table is now the measured one, versioned, with provenance.
    active = active_utilities_path()
    assert active is not None and active.parent.name == "utilities"
    table, table2 = load_utilities(active), load_utilities(TABLE2_PATH)
    assert table.provenance.source == "study tiny-rating"
    assert table.provenance.n == n
    assert table.provenance.simulated and table.provenance.simulated_participants == n
    assert table.provenance.extra["installed_from"].endswith("utility_table.json")
    for (prop, element), _ in LOWERED.items():
        assert table.utility(prop, element, 1) < 0 < table2.utility(prop, element, 1)
    # Entries the loop did not rate are carried over from the previous table.
    assert table.utility("light", "rotate", 2) == table2.utility("light", "rotate", 2)

    record = json.loads((out / "loop.json").read_text())
    assert record["finished"] and len(record["stages_done"]) == 12
    assert record["simulated"] and record["installed_simulated"]
    assert record["playback_speed"] == 10
    rated = json.loads((out / "clips" / "rating" / "manifest.json").read_text())["clips"]
    trials = {"tiny-rating": sum(c["kind"] == "rating" for c in rated),
              "tiny-recognition": len(PROPERTIES) * len(RATIOS)}
    assert record["answers"] == {slug: n * count for slug, count in trials.items()}
    assert record["plans_changed"] >= 1
    assert f"{record['plans_changed']} plan(s) change." in result.output or \
        f"{record['plans_changed']} plan(s) change their sequence" in result.output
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

    # The recognition set was planned with the new table, and its clips run faster.
    manifest = json.loads((out / "clips" / "recognition" / "manifest.json").read_text())
    planned = [c for c in manifest["clips"] if c["kind"] == "recognition"]
    assert len(planned) == len(PROPERTIES) * len(RATIOS)
    assert {Path(c["plan"]["utilities_source"]).name for c in planned} == {active.name}
    assert {c.get("playback_speed") for c in planned} == {10.0}
    rates = pd.read_csv(out / "analysis" / "recognition" / "recognition_rates.csv")
    assert rates["time_ratio"].tolist() == [1.0, 2.0]
    assert (rates["n"] == n * len(PROPERTIES)).all()

    document = report.read_text()
    assert "Planner utility table changes" in document
    assert "simulated" in document.lower()
    for prop in PROPERTIES:
        assert f"{prop} at ratio 2" in changes and f"{prop} at ratio 2" in document
    assert "Confusion matrix, time ratio 2" in document
