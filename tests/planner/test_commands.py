"""The planner's CLI: plan, catalog and utilities, as other tools call them."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from click.testing import CliRunner

from planner.catalogue import load_catalogue
from planner.cli import main
from planner.generator import plan_sequence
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
    assert "light at ratio 1" in out and "grasp from middle" in out and "seconds" in out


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
