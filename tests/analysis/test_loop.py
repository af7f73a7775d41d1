"""The loop: option errors, its Python stages, and one whole bots-driven cycle on a tiny set."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import pandas as pd
import pytest
from click.testing import CliRunner

from analysis.inputs import study_ratings
from analysis.orchestrate.commands import bots_command, loop_command
from analysis.orchestrate.loop import (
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


# --- the element study and the recognition objective ---------------------------------------

#: Rating clips of the element study: fan is rated for both hot and smelly in Table II.
ELEMENT_CLIPS: tuple[Clip, ...] = (
    ("hot", "fan", 1), ("hot", "fan", 2), ("smelly", "fan", 1), ("cold", "rub", 1),
    ("heavy", "fail", 1),
)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--objective", "recognition"], "--element-study"),
        (["--objective", "fastest"], "'fastest' is not one of"),
    ],
)
def test_the_recognition_objective_needs_a_model(tmp_path: Path, args: list[str],
                                                  message: str) -> None:
    out = tmp_path / "loop"
    result = CliRunner().invoke(loop_command, ["--out", str(out), *args])
    assert result.exit_code == 2 and message in result.output
    assert not out.exists()


def test_element_stages_sit_after_the_rating_answers(tmp_path: Path) -> None:
    plain, with_elements = _settings(tmp_path), _settings(tmp_path, element_study=True)
    assert len(plain.stages) == 12 and len(with_elements.stages) == 15
    at = with_elements.stages.index("Collect rating answers")
    assert with_elements.stages[at + 1:at + 4] == (
        "Create the element-recognition study", "Collect element-recognition answers",
        "Analyse element recognition and fit the recognition model")
    assert [s for s in with_elements.stages if s in plain.stages] == list(plain.stages)


def _needs_the_recognition_model() -> None:
    """Skip until the model fit (analysis, C9) and the recognition objective (C10) exist."""
    import inspect

    pytest.importorskip("analysis.recognition_model")
    pytest.importorskip("analysis.elements")
    from planner.plan import plan_all

    if "objective" not in inspect.signature(plan_all).parameters:
        pytest.skip("planner.plan.plan_all has no recognition objective yet (C10)")


def _element_answers(database: str, slug: str) -> pd.DataFrame:
    from study.export import export_frames

    return export_frames(database, slug)["element_recognition"]


@pytest.mark.slow
def test_element_study_bots_fit_a_model_the_planner_uses(
    tmp_path: Path, rating_manifest: Callable[[Path, tuple[Clip, ...]], Path],
) -> None:
    from analysis.orchestrate.loop import (
        collect,
        create_study,
        fit_model,
        objective_changes,
        plan_keys,
    )
    from planner.recognition import load_recognition_model
    from study.db import upgrade
    from study.trial_types.element_recognition import KIND as ELEMENT_KIND

    _needs_the_recognition_model()
    n = 6
    database = f"sqlite:///{tmp_path / 'elements.db'}"
    settings = LoopSettings(out=tmp_path / "loop", database_url=database, name="el",
                            properties=("hot", "smelly"), ratios=(1.0, 2.0), n=n,
                            element_study=True, objective="recognition", concurrency=6)
    manifest = rating_manifest(tmp_path / "clips", ELEMENT_CLIPS)
    upgrade(database)
    create_study(settings, ELEMENT_KIND, settings.elements_slug, manifest)
    lines: list[str] = []
    with serve_study(database, "127.0.0.1", 0, bots_only=True) as url:
        summary = collect(settings, settings.elements_slug, manifest, url, lines.append,
                          ELEMENT_KIND)
    assert summary is not None and summary.answers == n * len(ELEMENT_CLIPS)
    # The first bot checked the steps the server must refuse.
    assert "refused as they must be: " in lines[0]
    answers = _element_answers(database, settings.elements_slug)
    assert len(answers) == n * len(ELEMENT_CLIPS) and set(answers["simulated"]) == {1}
    assert set(answers["chosen"]) <= {"hot", "cold", "heavy", "light", "slippery", "sticky",
                                      "fragile", "smelly", "none"}

    path = fit_model(settings, tmp_path / "model", TABLE2_PATH, lines.append)
    model = load_recognition_model(path)
    assert model.simulated
    assert model.provenance["fitted_on"] == ["element-recognition"]
    assert model.provenance["participants"] == n
    assert any("SIMULATED" in line for line in lines)

    plans = make_plans(settings, TABLE2_PATH, "recognition", model)
    assert len(plans) == 2 * 2
    for plan in plans:
        data = plan.to_dict()
        assert data["objective"] == "recognition"
        assert 0.0 < data["predicted_recognition"] <= 1.0
    # The utility plans with the model carry its predictions too; the comparison pairs
    # plans of one cell and keeps only those whose key elements differ.
    utility_plans = make_plans(settings, TABLE2_PATH, "utility", model)
    assert all(p.to_dict()["predicted_recognition"] is not None for p in utility_plans)
    changed = objective_changes(utility_plans, plans)
    assert {(u.property, u.time_ratio) for u, _ in changed} <= {
        (p.property, p.time_ratio) for p in plans}
    assert all(plan_keys(u) != plan_keys(r) for u, r in changed)
    assert objective_changes(plans, plans) == []


@pytest.mark.slow
def test_a_whole_loop_with_the_element_study_replans_for_recognition(
    tmp_path: Path, rating_manifest: Callable[[Path, tuple[Clip, ...]], Path],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # Placeholder clips stand in for rendering: the stages, studies, bots, fit and replan
    # are the real ones.
    import analysis.orchestrate.loop as loop_module
    from planner.common.files import sha256_file
    from sim.manifest import ClipRecord, write_manifest

    _needs_the_recognition_model()
    manifest = rating_manifest(tmp_path / "clips", ELEMENT_CLIPS)
    monkeypatch.setattr(loop_module, "render_rating", lambda s, table, folder: manifest)

    def fake_recognition(s: LoopSettings, plans: list, folder: Path) -> Path:
        folder.mkdir(parents=True)
        records = []
        for plan in plans:
            clip_id = f"recognition-{plan.property}-t{plan.time_ratio:g}"
            (folder / f"{clip_id}.mp4").write_bytes(b"\x00")
            records.append(ClipRecord(
                id=clip_id, kind="recognition", property=plan.property, element=None,
                repetitions=None, time_ratio=plan.time_ratio, plan=plan.to_dict(),
                duration_s=1.0, width=16, height=16, fps=4,
                sha256=sha256_file(folder / f"{clip_id}.mp4"), path=f"{clip_id}.mp4",
                poster=None))
        return write_manifest(folder / "manifest.json", "recognition", records)

    monkeypatch.setattr(loop_module, "render_recognition", fake_recognition)
    out, n = tmp_path / "loop", 6
    result = CliRunner().invoke(loop_command, [
        "--out", str(out), "--name", "rec", "--database-url",
        f"sqlite:///{tmp_path / 'loop.db'}", "--properties", "hot,smelly",
        "--ratios", "1,2", "--n", str(n), "--n-boot", "200", "--seed", "2",
        "--element-study", "--objective", "recognition",
    ])
    assert result.exit_code == 0, result.output
    record = json.loads((out / "loop.json").read_text())
    assert record["finished"] and len(record["stages_done"]) == 15
    assert record["objective"] == "recognition"
    assert record["answers"]["rec-elements"] == n * len(ELEMENT_CLIPS)
    model = out / "analysis" / "recognition_model" / "recognition_model.json"
    assert record["recognition_model"] == str(model) and model.is_file()
    assert f"recognition model: {model}" in result.output
    confusion = pd.read_csv(out / "analysis" / "elements" / "element_confusion.csv")
    assert set(confusion["element"]) == {e for _p, e, _r in ELEMENT_CLIPS}
    assert record["paths"]["element_confusion"].endswith("element_confusion.csv")
    assert "planned for recognition with" in result.output
    after = json.loads((out / "plans" / "after.json").read_text())
    assert {p["objective"] for p in after} == {"recognition"}
    assert all(p["predicted_recognition"] is not None for p in after)
    planned = json.loads((out / "clips" / "recognition" / "manifest.json").read_text())
    assert [c["plan"]["objective"] for c in planned["clips"]] == ["recognition"] * len(after)


def test_the_bots_command_answers_an_element_study(
    tmp_path: Path, rating_manifest: Callable[[Path, tuple[Clip, ...]], Path],
) -> None:
    from analysis.orchestrate.loop import create_study
    from study.db import upgrade
    from study.trial_types.element_recognition import KIND as ELEMENT_KIND

    database = f"sqlite:///{tmp_path / 'bots.db'}"
    manifest = rating_manifest(tmp_path / "clips", ELEMENT_CLIPS[:2])
    upgrade(database)
    settings = LoopSettings(out=tmp_path / "loop", database_url=database, name="b")
    create_study(settings, ELEMENT_KIND, "b-elements", manifest)
    with serve_study(database, "127.0.0.1", 0, bots_only=True) as url:
        result = CliRunner().invoke(bots_command, ["--study", "b-elements", "--n", "2",
                                                   "--url", url, "--database-url", database])
    assert result.exit_code == 0, result.output
    assert "2 simulated participants gave 4 answers" in result.output
    answers = _element_answers(database, "b-elements")
    assert len(answers) == 4 and set(answers["element"]) == {"fan"}
