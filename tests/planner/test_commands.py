"""The planner's CLI: plan, catalog and utilities, as other tools call them."""

from __future__ import annotations

import json
from itertools import pairwise
from pathlib import Path

import pytest
from click.testing import CliRunner

from planner.catalogue import load_catalogue
from planner.common.cli import main
from planner.generator import plan_sequence
from planner.plan import plan_all, plan_changes
from planner.timings import load_timings
from planner.utilities import TABLE2_PATH, active_utilities_path, load_utilities

from .helpers import edited


def run(*args: str) -> tuple[int, str]:
    result = CliRunner().invoke(main, list(args))
    assert "Traceback" not in result.output
    if result.exception and not isinstance(result.exception, SystemExit):
        raise result.exception
    return result.exit_code, result.output


def test_plan_json_has_the_contract_fields() -> None:
    code, out = run("plan", "--property", "hot", "--ratio", "2", "--json")
    assert code == 0
    plan = json.loads(out)
    assert plan["property"] == "hot" and plan["time_ratio"] == 2.0
    assert plan["duration_s"] <= plan["time_limit_s"]
    for e in plan["elements"]:
        assert {"element", "stage", "repetitions", "utility", "duration_s"} <= set(e)


def test_plan_all_prints_40_fitting_plans() -> None:
    code, out = run("plan", "--all", "--json")
    assert code == 0
    plans = json.loads(out)
    assert len(plans) == 40
    default_s = json.loads(run("catalog", "--json")[1])["default_duration_s"]
    for p in plans:
        assert p["time_limit_s"] == pytest.approx(p["time_ratio"] * default_s)
        assert p["duration_s"] <= p["time_limit_s"] + 1e-9
        assert p["duration_s"] == pytest.approx(sum(e["duration_s"] for e in p["elements"]))
        stages = [e["stage"] for e in p["elements"]]
        assert stages.count("grasp") == 1 and stages.count("transport") == 1
    light = next(p for p in plans if (p["property"], p["time_ratio"]) == ("light", 1))
    assert [e["stage"] for e in light["elements"] if e["stage"] != "transition"] == \
        ["grasp", "transport"]
    assert {(p["property"], p["time_ratio"]) for p in plans} == {
        (p, r) for p in {q["property"] for q in plans} for r in (1, 1.5, 2, 2.5, 3)}
    code, out = run("plan", "--all", "--ratios", "1,5", "--json", "--algorithm", "dfs")
    assert len(json.loads(out)) == 16


def test_plain_plan_is_a_table() -> None:
    code, out = run("plan", "--property", "light", "--ratio", "1")
    assert code == 0
    assert "light at ratio 1" in out and "seconds" in out
    rows = out.splitlines()[2:]
    plan = plan_sequence("light", 1)
    assert len(rows) == len(plan.elements)
    for row, e in zip(rows, plan.elements, strict=True):
        assert e.element in row and e.stage in row and f"{e.duration_s:.2f}" in row


def test_plan_errors_are_clear() -> None:
    code, out = run("plan", "--property", "hott", "--ratio", "2")
    assert code != 0 and "Did you mean 'hot'" in out
    code, out = run("plan", "--property", "hot", "--ratio", "0.5")
    assert code != 0 and "Time ratio must be a number >= 1" in out
    code, out = run("plan", "--property", "hot")
    assert code != 0 and "Give --property and --ratio, or --all" in out
    code, out = run("plan", "--all", "--ratios", "1,x")
    assert code != 0 and "--ratios" in out
    code, out = run("plan", "--property", "hot", "--ratio", "2", "--utilities", "nope.json")
    assert code != 0 and "nope.json: no such file" in out


def test_catalog_json() -> None:
    code, out = run("catalog", "--json")
    assert code == 0
    cat = json.loads(out)
    assert cat["default_duration_s"] > 0
    fan = {e["property"]: e for e in cat["elements"] if e["element"] == "fan"}
    assert set(fan) == {"hot", "smelly"}
    assert fan["hot"]["utilities"] != fan["smelly"]["utilities"]
    assert len(fan["hot"]["utilities"]) == len(fan["hot"]["durations_s"]) == 4
    assert fan["hot"]["repeatable"] and fan["hot"]["stage"] == "prepare"
    assert {"hold_in", "hold_out"} <= set(fan["hot"])
    catalogue, timings = load_catalogue(), load_timings()
    assert cat["default_duration_s"] == pytest.approx(timings.default_duration())
    assert [(t["from"], t["to"]) for t in cat["transitions"]] == \
        [(t.from_hold, t.to_hold) for t in catalogue.transitions]
    assert all(t["duration_s"] == timings.transition(t["from"], t["to"])
               for t in cat["transitions"])
    for e in cat["elements"]:
        assert set(e) >= {"property", "element", "stage", "repeatable", "utilities",
                          "durations_s", "hold_in", "hold_out"}
        assert len(e["utilities"]) == len(e["durations_s"]) == (4 if e["repeatable"] else 1)
    code, out = run("catalog")
    assert code == 0 and "Transitions:" in out


def _analysis_dir(tmp_path: Path) -> Path:
    out = tmp_path / "analysis"
    out.mkdir()

    def change(d: dict) -> None:
        d["provenance"] = {"source": "propcomm rating study", "date": "2026-12-13", "n": 3,
                           "method": "mean rating"}
        for e in d["utilities"]:
            if e["property"] == "light" and e["element"] == "raise and lower":
                e["utility"] = -2.0
    edited(tmp_path, "utilities", change).rename(out / "utility_table.json")
    return out


def test_utilities_update_list_show_and_diff(tmp_path: Path) -> None:
    code, out = run("utilities", "update", "--from", str(tmp_path))
    assert code != 0 and "utility_table.json not found" in out
    folder = _analysis_dir(tmp_path)
    code, out = run("utilities", "update", "--from", str(folder))
    assert code == 0 and "Installed 0001-" in out and "propcomm rating study" in out
    assert active_utilities_path() is not None
    code, out = run("utilities", "list")
    assert code == 0 and "* 0001-" in out and "  table2" in out
    code, out = run("utilities", "show")
    assert code == 0 and "-2.00" in out
    code, out = run("utilities", "diff", "table2", "active")
    assert code == 0
    # Exactly the light plans that used raise and lower change (which ratios those are
    # depends on the timings).
    before = {r: plan_sequence("light", r, utilities=load_utilities(TABLE2_PATH))
              for r in (1, 1.5, 2, 2.5, 3)}
    using = [r for r, p in before.items()
             if "raise and lower" in {e.element for e in p.key_elements()}]
    assert using
    for r in using:
        assert f"light at ratio {r:g}:" in out
        assert "raise and lower" in out.split(f"light at ratio {r:g}:")[1].split("new:")[0]
    assert f"{len(using)} plan(s) change." in out
    assert "hot at ratio" not in out
    # The plan now uses the installed table.
    code, out = run("plan", "--property", "light", "--ratio", f"{using[0]:g}", "--json")
    assert "raise and lower" not in [e["element"] for e in json.loads(out)["elements"]]
    assert json.loads(out)["utilities_source"].endswith(".json")


def test_utilities_update_refuses_malformed(tmp_path: Path) -> None:
    folder = tmp_path / "analysis"
    folder.mkdir()
    (folder / "utility_table.json").write_text('{"kind": "propcomm.utilities"}')
    code, out = run("utilities", "update", "--from", str(folder))
    assert code != 0 and "schema_version" in out
    assert active_utilities_path() is None
    code, out = run("utilities", "diff", "table2", "active")
    assert code != 0 and "No utility table is installed" in out


def test_plan_without_transitions_records_the_mode() -> None:
    code, out = run("plan", "--property", "light", "--ratio", "1.5", "--transitions", "none",
                    "--json")
    assert code == 0
    plan = json.loads(out)
    assert plan["transitions"] == "none" and "exclude the regrasps" in plan["note"]
    assert all(e["stage"] != "transition" for e in plan["elements"])
    assert plan["duration_s"] == pytest.approx(sum(e["duration_s"] for e in plan["elements"]))
    code, out = run("plan", "--property", "light", "--ratio", "1.5", "--json")
    assert json.loads(out)["transitions"] == "measured"
    # The plain table shows where the untimed regrasps happen.
    plans = [plan_sequence(p, r, transitions="none") for p in ("sticky", "slippery", "hot")
             for r in (2, 2.5, 3)]
    plan = next(p for p in plans
                if any(a.hold_out != b.hold_in for a, b in pairwise(p.elements)))
    code, out = run("plan", "--property", plan.property, "--ratio", f"{plan.time_ratio:g}",
                    "--transitions", "none")
    gaps = [(a.hold_out, b.hold_in) for a, b in pairwise(plan.elements) if a.hold_out != b.hold_in]
    assert out.count("executed, not timed") == len(gaps)
    for src, dst in gaps:
        assert f"(regrasp {src} -> {dst}: executed, not timed)" in out
    code, out = run("plan", "--property", "light", "--ratio", "1.5", "--transitions", "some")
    assert code != 0 and "'measured', 'none'" in out


def test_plan_all_names_the_plans_the_transition_modes_disagree_on() -> None:
    code, out = run("plan", "--all", "--ratios", "1,2,3")
    assert code == 0
    measured = plan_all(ratios=(1, 2, 3))
    published = plan_all(ratios=(1, 2, 3), transitions="none")
    differ = [(a.property, a.time_ratio) for a, b in zip(measured, published, strict=True)
              if a.sequence() != b.sequence()]
    assert differ, "the shipped data should show at least one difference"
    assert f"\n{len(differ)} plan(s) differ" in out
    listed = out.split("differ between --transitions measured and --transitions none:")[1]
    for prop, ratio in differ:
        assert f"  {prop} at ratio {ratio:g}:\n" in listed
    same = {(a.property, a.time_ratio) for a in measured} - set(differ)
    for prop, ratio in same:
        assert f"  {prop} at ratio {ratio:g}:\n" not in listed
    # JSON stays a plain list of plans in the chosen mode.
    code, out = run("plan", "--all", "--ratios", "1,2", "--transitions", "none", "--json")
    assert {p["transitions"] for p in json.loads(out)} == {"none"}


def _simulated_dir(tmp_path: Path, count: int) -> Path:
    out = tmp_path / "simulated"
    out.mkdir()

    def change(d: dict) -> None:
        d["provenance"] = {"source": "propcomm rating study", "date": "2026-12-13", "n": count,
                           "method": "mean rating", "simulated": True,
                           "simulated_participants": count}
    edited(tmp_path, "utilities", change).rename(out / "utility_table.json")
    return out


def test_utilities_update_refuses_a_simulated_table_without_the_flag(tmp_path: Path) -> None:
    folder = _simulated_dir(tmp_path, 6)
    code, out = run("utilities", "update", "--from", str(folder))
    assert code != 0
    assert "--allow-simulated" in out and "6 simulated participant(s)" in out
    assert active_utilities_path() is None
    code, out = run("utilities", "update", "--from", str(folder), "--allow-simulated")
    assert code == 0 and "Installed 0001-" in out and "6 simulated participant(s)" in out
    assert load_utilities(active_utilities_path()).provenance.simulated


def test_utilities_diff_lists_utility_only_changes_apart(tmp_path: Path) -> None:
    table2 = load_utilities(TABLE2_PATH)
    ratios = (1, 1.5, 2, 2.5, 3)
    before = {(p.property, p.time_ratio): p for p in plan_all(ratios=ratios, utilities=table2)}
    # An element some plan already uses: raising its utility keeps those sequences.
    used = next(e for p in before.values() for e in p.key_elements() if e.utility > 0)
    prop = next(p.property for p in before.values() if used in p.key_elements())

    def change(d: dict) -> None:
        d["provenance"] = {"source": "propcomm rating study", "date": "2026-12-13", "n": 5,
                           "method": "mean rating"}
        for e in d["utilities"]:
            e["source"] = "measured"
            if (e["property"], e["element"], e["repetitions"]) == \
                    (prop, used.element, used.repetitions):
                e["utility"] = min(3.0, e["utility"] + 0.5)
                e["source"] = "carried_over"
    new_path = edited(tmp_path, "utilities", change)
    new = load_utilities(new_path)
    after = {(p.property, p.time_ratio): p for p in plan_all(ratios=ratios, utilities=new)}
    sequence = {q for q in before if before[q].sequence() != after[q].sequence()}
    utility_only = {q for q in before if q not in sequence
                    and before[q].utility != pytest.approx(after[q].utility)}
    assert utility_only, "the change must leave some plan's sequence as it was"
    changes = plan_changes(table2, new, ratios)
    assert {(c.property, c.time_ratio) for c in changes if c.kind == "sequence"} == sequence
    assert {(c.property, c.time_ratio) for c in changes if c.kind == "utility"} == utility_only
    for c in changes:
        relies = (used.element, used.repetitions) in after[(c.property, c.time_ratio)].sequence()
        assert bool(c.carried_over) == (relies and c.property == prop)
    code, out = run("utilities", "diff", "table2", str(new_path))
    assert code == 0
    assert f"{len(sequence)} plan(s) change." in out or (not sequence and
                                                         "No plan changes." in out)
    assert f"{len(utility_only)} plan(s) change in utility only." in out
    listed = out.split("Utility changes only (same sequence):")[1]
    for p, r in utility_only:
        assert f"  {p} at ratio {r:g}: " in listed
    assert "relies on carried-over (not measured) utilities: " + used.element in out


def _demo_model(path: Path) -> Path:
    """Write a model whose evidence is 1.5 x Table II's utilities (shared elements confuse)."""
    from planner.common.method import PROPERTIES
    from planner.recognition import RecognitionModel, save_recognition_model

    table = load_utilities(TABLE2_PATH)
    evidence: dict[tuple[str, int], dict[str, float]] = {}
    for p in table.properties:
        for name, values in table.elements(p).items():
            for k, u in enumerate(values):
                if u is not None:
                    evidence.setdefault((name, k + 1), {})[p] = 1.5 * u
    model = RecognitionModel(PROPERTIES, dict.fromkeys(PROPERTIES, 0.0), -1.0, evidence,
                             {"source": "test", "date": "2026-12-16", "simulated": True})
    return save_recognition_model(model, path)


def test_plan_objective_recognition_json_has_the_c10_fields(tmp_path: Path) -> None:
    model = _demo_model(tmp_path / "model.json")
    code, out = run("plan", "--property", "cold", "--ratio", "2", "--objective",
                    "recognition", "--model", str(model), "--json")
    assert code == 0
    plan = json.loads(out)
    assert plan["objective"] == "recognition" and plan["category"] is None
    assert 0 < plan["predicted_recognition"] <= 1
    assert len(plan["confusions"]) == 2
    assert all(c["property"] != "cold" for c in plan["confusions"])
    code, out = run("plan", "--property", "cold", "--ratio", "2", "--model", str(model),
                    "--json")
    utility_plan = json.loads(out)
    assert utility_plan["objective"] == "utility"
    assert plan["predicted_recognition"] >= utility_plan["predicted_recognition"]


def test_plan_text_shows_prediction_and_confusions(tmp_path: Path) -> None:
    model = _demo_model(tmp_path / "model.json")
    code, out = run("plan", "--all", "--ratios", "1,2", "--model", str(model))
    assert code == 0
    assert out.count("predicted recognition") == 16
    assert "top confusions:" in out


def test_plan_recognition_needs_a_model_and_a_valid_one(tmp_path: Path) -> None:
    code, out = run("plan", "--property", "hot", "--ratio", "2", "--objective", "recognition")
    assert code == 2 and "needs --model FILE" in out
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"kind": "propcomm.plan", "schema_version": 1}))
    code, out = run("plan", "--property", "hot", "--ratio", "2", "--model", str(bad))
    assert code == 1 and "kind must be 'propcomm.recognition-model'" in out


def test_plan_category_plans_the_group(tmp_path: Path) -> None:
    model = _demo_model(tmp_path / "model.json")
    code, out = run("plan", "--category", "temperature", "--all", "--ratios", "1,2",
                    "--objective", "recognition", "--model", str(model), "--json")
    assert code == 0
    plans = json.loads(out)
    assert [(p["property"], p["time_ratio"]) for p in plans] == [("temperature", 1.0),
                                                                 ("temperature", 2.0)]
    assert all(p["category"] == "temperature" and p["members"] == ["hot", "cold"]
               for p in plans)
    code, out = run("plan", "--category", "temperature", "--ratio", "2")
    assert code == 0 and "temperature (hot or cold)" in out and "mean over its members" in out
    code, out = run("plan", "--category", "temperature", "--property", "hot", "--ratio", "2")
    assert code == 2 and "not both" in out
    code, out = run("plan", "--category", "warmth", "--ratio", "2")
    assert code == 1 and "Unknown property group 'warmth'" in out
