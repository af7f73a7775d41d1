"""The plan format round-trips and refuses malformed plans with the place named."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import pytest

from planner.generator import plan_sequence
from planner.plan import PlanFormatError, load_plan, plan_all, save_plan


@pytest.fixture(scope="module")
def plan_dict() -> dict:
    # The malformed-plan cases edit the third element and the first one's second pose.
    plans = [plan_sequence(prop, 3) for prop in ("light", "hot", "smelly", "sticky")]
    plan = max(plans, key=lambda p: len(p.elements))
    assert len(plan.elements) >= 3 and len(plan.elements[0].subgoals) >= 2
    return plan.to_dict()


def test_format_has_the_documented_fields(plan_dict: dict) -> None:
    assert plan_dict["schema_version"] == 1 and plan_dict["kind"] == "propcomm.plan"
    for key in ("property", "time_ratio", "time_limit_s", "duration_s", "utility", "algorithm",
                "utilities_source", "timings_status", "object", "elements"):
        assert key in plan_dict
    assert len(plan_dict["object"]["initial_pose"]) == 7
    element = plan_dict["elements"][0]
    for key in ("element", "motion", "stage", "repetitions", "utility", "duration_s",
                "hold_in", "hold_out", "subgoals"):
        assert key in element
    assert {"name", "frame"} <= set(element["subgoals"][0])
    json.dumps(plan_dict)


def test_round_trip_through_a_file(tmp_path: Path, plan_dict: dict) -> None:
    plan = load_plan(plan_dict)
    again = load_plan(save_plan(plan, tmp_path / "plan.json"))
    assert again == plan
    assert again.to_dict() == plan_dict


def test_poses_pass_through() -> None:
    start, goal = [0.5, 0.1, 0.8, 0, 0, 0, 1], [0.4, 0.5, 1.1, 0, 0, 0.7071068, 0.7071068]
    plan = plan_sequence("hot", 1.5, initial_pose=start, goal_pose=goal)
    assert list(plan.initial_pose) == start and list(plan.goal_pose) == goal
    with pytest.raises(ValueError, match="goal_pose must be 7 finite numbers"):
        plan_sequence("hot", 1.5, goal_pose=[1, 2, 3])


def test_minimal_subgoals_are_accepted(plan_dict: dict) -> None:
    data = copy.deepcopy(plan_dict)
    data["elements"][0]["subgoals"] = [{"name": "left_reach_side", "frame": "object"}]
    assert load_plan(data).elements[0].subgoals[0].phase is None


@pytest.mark.parametrize(("edit", "expected"), [
    (lambda d: d.__setitem__("kind", "propcomm.timings"),
     r"kind must be 'propcomm.plan', got 'propcomm.timings'"),
    (lambda d: d.__setitem__("schema_version", 3), r"schema_version 3 is not supported"),
    (lambda d: d["elements"][1].__setitem__("stage", "hold"), r"elements\[1\], field 'stage'"),
    (lambda d: d["elements"][0].__setitem__("repetitions", 5), r"elements\[0\], field 'repetit"),
    (lambda d: d["elements"][2].pop("duration_s"), r"elements\[2\], field 'duration_s': missing"),
    (lambda d: d["elements"][0]["subgoals"][1].pop("frame"),
     r"elements\[0\].subgoals\[1\], field 'frame': missing"),
    (lambda d: d["object"].__setitem__("goal_pose", [1, 2]), r"object, field 'goal_pose'"),
    (lambda d: d.__setitem__("duration_s", 1.0), r"field 'duration_s': is 1.0 but the elements"),
    (lambda d: d.__setitem__("utility", "high"), r"field 'utility': has the wrong type"),
])
def test_malformed_plan(tmp_path: Path, plan_dict: dict, edit, expected) -> None:
    data = copy.deepcopy(plan_dict)
    edit(data)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data), encoding="utf-8")
    with pytest.raises(PlanFormatError, match=expected) as info:
        load_plan(path)
    assert str(path) in str(info.value)


def test_transition_mode_is_recorded_and_checked(plan_dict: dict) -> None:
    assert plan_dict["transitions"] == "measured" and "note" not in plan_dict
    data = copy.deepcopy(plan_dict)
    del data["transitions"]
    assert load_plan(data).transitions == "measured"
    data["transitions"] = "free"
    with pytest.raises(PlanFormatError, match=r"field 'transitions': must be one of"):
        load_plan(data)
    data = copy.deepcopy(plan_dict)
    data["transitions"] = "none"
    data["elements"].insert(1, {"element": "regrasp_left_to_both_middle",
                                "motion": "regrasp_left_to_both_middle", "stage": "transition",
                                "repetitions": 1, "utility": 0.0, "duration_s": 0.0,
                                "hold_in": "left", "hold_out": "both_middle", "subgoals": []})
    with pytest.raises(PlanFormatError, match="lists no transition"):
        load_plan(data)


def test_plan_all_plans_each_property_at_each_ratio_in_order() -> None:
    from planner.utilities import load_utilities

    plans = plan_all(["smelly", "hot"], (2, 1), transitions="none", algorithm="dfs")
    assert [(p.property, p.time_ratio) for p in plans] == \
        [("smelly", 2.0), ("smelly", 1.0), ("hot", 2.0), ("hot", 1.0)]
    assert all(p.transitions == "none" and p.algorithm == "dfs" for p in plans)
    assert plans[0] == plan_sequence("smelly", 2, transitions="none", algorithm="dfs")
    everything = plan_all(utilities=load_utilities())
    assert len(everything) == len(load_utilities().properties) * 5
    with pytest.raises(ValueError, match="Did you mean 'fragile'"):
        plan_all(["fragil"])
