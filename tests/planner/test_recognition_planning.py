"""Recognition-aware planning: branch and bound == brute force, agreement, categories, output."""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path
from unittest import mock

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from planner.catalogue import STAGES, load_catalogue
from planner.common.method import DEFAULT_RATIOS, PROPERTIES
from planner.generator import (
    PlanningError,
    build_recognition_problem,
    group_utilities,
    model_inputs,
    plan_sequence,
    recognition,
    solve_recognition,
)
from planner.generator.problem import Problem, compile_problem, limit_units
from planner.plan import CATEGORY_RULE, PlanFormatError, load_plan, plan_all, save_plan
from planner.recognition import RecognitionModel
from planner.timings import load_timings
from planner.utilities import TABLE2_PATH, load_utilities

from .test_generator import problems, score

MODES = ("measured", "none")


@pytest.fixture(scope="module")
def data():
    cat = load_catalogue()
    return cat, load_timings(), load_utilities(TABLE2_PATH, cat)


def table_model(table, properties=PROPERTIES, scale: float = 1.0) -> RecognitionModel:
    """Return a model whose evidence for p is `scale` x p's utility of each rated element."""
    evidence: dict[tuple[str, int], dict[str, float]] = {}
    for p in properties:
        for name, values in table.elements(p).items():
            for k, u in enumerate(values):
                if u is not None:
                    evidence.setdefault((name, k + 1), {})[p] = scale * u
    return RecognitionModel(tuple(PROPERTIES), dict.fromkeys(PROPERTIES, 0.0), -1.0, evidence)


@st.composite
def models(draw, problem: Problem):
    """Draw a model over a few properties for a random problem, on a coarse grid (ties)."""
    props = tuple(draw(st.lists(st.sampled_from(PROPERTIES), min_size=2, max_size=4,
                                unique=True)))
    value = st.integers(-6, 6).map(lambda x: x / 2)
    evidence = {}
    for c in problem.candidates:
        for k in range(1, len(c.durations) + 1):
            if draw(st.integers(0, 4)) == 0:
                continue  # unlisted: no evidence
            vec = {p: draw(value) for p in props if draw(st.booleans())}
            evidence[(c.name, k)] = vec
    bias = {p: draw(value) for p in props}
    members = tuple(draw(st.lists(st.sampled_from(props), min_size=1,
                                  max_size=len(props), unique=True)))
    return RecognitionModel(props, bias, 0.0, evidence), members


def probability(model: RecognitionModel, members, steps) -> float:
    """Return the model's probability that a member is chosen (the float reference)."""
    probs = model.probabilities(steps)
    return math.fsum(probs[m] for m in members)


def enumerate_all(problem: Problem, limit_s: float):
    """Yield every executable ordered sequence that fits, via itertools and `score`."""
    by_stage = {s: [c for c in problem.candidates if c.stage == s] for s in STAGES}

    def orderings(stage: str):
        pool = by_stage[stage]
        if stage in ("grasp", "transport"):
            return [(c,) for c in pool]
        return [p for k in range(len(pool) + 1) for p in itertools.permutations(pool, k)]

    for parts in itertools.product(*(orderings(s) for s in STAGES)):
        seq = [c for part in parts for c in part]
        for reps in itertools.product(*(range(1, len(c.utilities) + 1) for c in seq)):
            steps = tuple((c.name, k) for c, k in zip(seq, reps, strict=True))
            if any(c.utilities[k - 1] is None for c, k in zip(seq, reps, strict=True)):
                continue
            scored = score(problem, steps)
            if scored is not None and scored[1] <= limit_units(limit_s):
                yield steps, scored[1]


@pytest.mark.slow
@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data(), problems(), st.integers(0, 40).map(lambda x: x / 2))
def test_branch_and_bound_equals_brute_force(data, problem: Problem, limit_s: float) -> None:
    model, members = data.draw(models(problem))
    fast = solve_recognition(problem, limit_s, model, members, "exact")
    reference = solve_recognition(problem, limit_s, model, members, "dfs")
    assert fast == reference
    if fast is not None:
        assert fast.duration <= limit_units(limit_s)
        assert score(problem, fast.steps) is not None
        assert score(problem, fast.steps)[1] == fast.duration


@st.composite
def single_target_models(draw, problem: Problem, behind: float = 0.0):
    """Draw a one-property target with evidence off the grid (few exact ties).

    `behind` puts the target that many logits behind every rival at the start.
    """
    props = tuple(draw(st.lists(st.sampled_from(PROPERTIES), min_size=2, max_size=5,
                                unique=True)))
    value = st.integers(-3000, 3000).map(lambda x: x / 1000)
    evidence = {}
    for c in problem.candidates:
        for k in range(1, len(c.durations) + 1):
            if draw(st.integers(0, 5)) == 0:
                continue
            evidence[(c.name, k)] = {p: draw(value) for p in props if draw(st.booleans())}
    bias = {p: draw(value) for p in props}
    target = draw(st.sampled_from(props))
    bias[target] -= behind
    return RecognitionModel(props, bias, 0.0, evidence), (target,)


@pytest.mark.slow
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data(), problems(), st.integers(0, 40).map(lambda x: x / 2),
       st.sampled_from((0.0, 9.0)), st.sampled_from((0, 300)))
def test_tangent_plane_search_equals_brute_force(data, problem: Problem, limit_s: float,
                                                 behind: float, pairs_after: int) -> None:
    # One target: the search bounds by tangent planes of F (at the root, then at each
    # much better sequence found); 9 logits behind, the root's plane is refused. Small
    # searches rarely visit enough nodes for the pair bound to join the plane: with 0
    # it joins at once.
    model, members = data.draw(single_target_models(problem, behind))
    with mock.patch.object(recognition, "_PAIRS_AFTER", pairs_after):
        fast = solve_recognition(problem, limit_s, model, members, "exact")
    assert fast == solve_recognition(problem, limit_s, model, members, "dfs")


@pytest.mark.parametrize("transitions", MODES)
def test_recognition_equals_brute_force_on_the_catalogue(data, transitions) -> None:
    cat, timings, table = data
    # Evidence for every rated property (x1.5): elements rated for two raise both.
    model = table_model(table, scale=1.5)
    problem = build_recognition_problem(cat, timings, model, transitions)
    base = timings.default_duration(cat.default_sequence)
    for ratio in (1.0, 1.5):
        for prop in PROPERTIES:
            fast = solve_recognition(problem, ratio * base, model, (prop,), "exact")
            assert fast == solve_recognition(problem, ratio * base, model, (prop,), "dfs")
        members = tuple(PROPERTIES[:3])
        fast = solve_recognition(problem, ratio * base, model, members, "exact")
        assert fast == solve_recognition(problem, ratio * base, model, members, "dfs")


def test_a_single_target_search_lays_a_tangent_plane(data) -> None:
    # The brute-force comparisons above cover the plane only if the search uses it.
    cat, timings, table = data
    model = table_model(table, scale=1.5)
    problem = build_recognition_problem(cat, timings, model)
    evidence, bias, members, rivals = model_inputs(model, ("hot",))
    search = recognition._Search(compile_problem(problem),
                                 limit_units(timings.default_duration(cat.default_sequence)),
                                 evidence, bias, members, rivals)
    assert search.tangent is not None
    assert search.run() is not None
    evidence, bias, members, rivals = model_inputs(model, ("hot", "cold"))
    search = recognition._Search(compile_problem(problem), search.limit, evidence, bias,
                                 members, rivals)
    assert search.tangent is None  # F of two members is not convex: pair bounds only


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data(), problems(), st.integers(0, 30).map(lambda x: x / 2))
def test_branch_and_bound_finds_the_highest_probability(data, problem: Problem,
                                                        limit_s: float) -> None:
    # Single repetition counts keep the itertools enumeration small.
    small = Problem(tuple(c for c in problem.candidates
                          if c.stage in ("grasp", "transport") or len(c.utilities) == 1),
                    problem.transitions, charge_transitions=problem.charge_transitions)
    model, members = data.draw(models(small))
    found = solve_recognition(small, limit_s, model, members, "exact")
    every = list(enumerate_all(small, limit_s))
    if not every:
        assert found is None
        return
    assert found is not None
    best = max(probability(model, members, steps) for steps, _ in every)
    assert probability(model, members, found.steps) == pytest.approx(best, rel=1e-9, abs=1e-12)


@pytest.mark.parametrize("transitions", MODES)
def test_without_confusion_both_objectives_pick_the_same_plans(data, transitions) -> None:
    cat, timings, table = data
    for prop in table.properties:
        # Evidence equal to the property's own utilities and nothing for any rival:
        # P(target) rises with summed utility, so the best sequences coincide.
        model = table_model(table, (prop,))
        for ratio in DEFAULT_RATIOS:
            by_utility = plan_sequence(prop, ratio, catalogue=cat, timings=timings,
                                       utilities=table, transitions=transitions, model=model)
            by_recognition = plan_sequence(prop, ratio, catalogue=cat, timings=timings,
                                           utilities=table, transitions=transitions,
                                           objective="recognition", model=model)
            assert by_recognition.sequence() == by_utility.sequence(), (prop, ratio)
            assert by_recognition.predicted_recognition == pytest.approx(
                by_utility.predicted_recognition)


def test_recognition_plans_are_at_least_as_recognisable(data) -> None:
    cat, timings, table = data
    model = table_model(table, scale=1.5)
    for prop in ("hot", "cold", "sticky"):
        for ratio in (1.0, 2.0, 3.0):
            u = plan_sequence(prop, ratio, catalogue=cat, timings=timings, utilities=table,
                              model=model)
            r = plan_sequence(prop, ratio, catalogue=cat, timings=timings, utilities=table,
                              objective="recognition", model=model)
            assert r.objective == "recognition" and u.objective == "utility"
            assert r.predicted_recognition is not None and u.predicted_recognition is not None
            assert r.predicted_recognition >= u.predicted_recognition - 1e-12
            assert r.duration_s <= r.time_limit_s + 1e-9
            assert r.predicted_recognition == pytest.approx(
                model.probabilities(r.sequence())[prop])


def test_confusions_are_the_two_likeliest_rivals(data) -> None:
    cat, timings, table = data
    model = table_model(table, scale=1.5)
    plan = plan_sequence("cold", 2.0, catalogue=cat, timings=timings, utilities=table,
                         model=model)
    probs = model.probabilities(plan.sequence())
    rivals = sorted((p for p in PROPERTIES if p != "cold"), key=lambda p: -probs[p])
    assert [p for p, _ in plan.confusions] == rivals[:2]
    assert plan.confusions[0][1] == pytest.approx(probs[rivals[0]])
    assert plan.confusions[0][1] >= plan.confusions[1][1]


def test_without_a_model_there_is_no_prediction(data) -> None:
    cat, timings, table = data
    plan = plan_sequence("hot", 2.0, catalogue=cat, timings=timings, utilities=table)
    assert plan.predicted_recognition is None and plan.confusions == ()
    out = plan.to_dict()
    assert out["objective"] == "utility" and out["predicted_recognition"] is None
    assert out["confusions"] == [] and out["category"] is None
    with pytest.raises(PlanningError, match="recognition objective needs a recognition model"):
        plan_sequence("hot", 2.0, catalogue=cat, timings=timings, utilities=table,
                      objective="recognition")
    with pytest.raises(PlanningError, match="Unknown objective 'fun'"):
        plan_sequence("hot", 2.0, objective="fun")


def test_a_model_without_the_target_is_refused(data) -> None:
    cat, timings, table = data
    model = RecognitionModel(("cold", "sticky"), {"cold": 0.0, "sticky": 0.0}, 0.0, {})
    with pytest.raises(PlanningError, match="no property 'hot'"):
        plan_sequence("hot", 2.0, catalogue=cat, timings=timings, utilities=table,
                      objective="recognition", model=model)


def test_recognition_uses_only_modelled_elements_and_defaults(data) -> None:
    cat, timings, table = data
    model = RecognitionModel(tuple(PROPERTIES), dict.fromkeys(PROPERTIES, 0.0), 0.0,
                             {("touch and withdraw", 2): {"hot": 2.0},
                              ("fan", 1): {"hot": 1.0, "smelly": 3.0}})
    plan = plan_sequence("hot", 3.0, catalogue=cat, timings=timings, utilities=table,
                         objective="recognition", model=model)
    allowed = {"touch and withdraw", "fan", *cat.default_sequence}
    assert {name for name, _ in plan.sequence()} <= allowed
    # fan raises smelly by 3 and hot by 1: e^3 / (2 e^3 + 6) < e^2 / (e^2 + 7), it hurts.
    assert plan.sequence() == (("touch and withdraw", 2), ("grasp from middle", 1),
                               ("move", 1))


@pytest.mark.parametrize("transitions", MODES)
def test_category_recognition_sums_the_members(data, transitions) -> None:
    cat, timings, table = data
    model = table_model(table, scale=1.5)
    for ratio in (1.0, 2.0, 3.0):
        group = plan_sequence(None, ratio, catalogue=cat, timings=timings, utilities=table,
                              transitions=transitions, objective="recognition", model=model,
                              category="temperature")
        probs = model.probabilities(group.sequence())
        assert group.predicted_recognition == pytest.approx(probs["hot"] + probs["cold"])
        assert group.property == "temperature" and group.members == ("hot", "cold")
        assert all(p not in ("hot", "cold") for p, _ in group.confusions)
        for member in ("hot", "cold"):
            single = plan_sequence(member, ratio, catalogue=cat, timings=timings,
                                   utilities=table, transitions=transitions,
                                   objective="recognition", model=model)
            single_probs = model.probabilities(single.sequence())
            assert group.predicted_recognition is not None
            assert group.predicted_recognition >= \
                single_probs["hot"] + single_probs["cold"] - 1e-12


def test_category_utility_is_the_mean_over_members(data) -> None:
    cat, timings, table = data
    rows = group_utilities(table, ("hot", "cold"))
    # Rated for both: the mean; for one only: half of it (the other counts 0).
    assert rows["grasp from top"][0] == pytest.approx((0.3 + 0.1) / 2)
    assert rows["touch and withdraw"][1] == pytest.approx(2.1 / 2)
    assert rows["rub"][0] == pytest.approx(0.75 / 2)
    for ratio in DEFAULT_RATIOS:
        group = plan_sequence(None, ratio, catalogue=cat, timings=timings, utilities=table,
                              category="temperature")

        def mean_utility(plan) -> float:
            return math.fsum(rows[n][k - 1] for n, k in plan.sequence())

        assert group.utility == pytest.approx(mean_utility(group))
        for member in ("hot", "cold"):
            single = plan_sequence(member, ratio, catalogue=cat, timings=timings,
                                   utilities=table)
            if all(n in rows and rows[n][k - 1] is not None for n, k in single.sequence()):
                assert group.utility >= mean_utility(single) - 1e-9
    out = group.to_dict()
    assert out["category"] == "temperature" and out["members"] == ["hot", "cold"]
    assert out["category_rule"] == CATEGORY_RULE


def test_unknown_category_and_both_targets_are_refused(data) -> None:
    cat, timings, table = data
    with pytest.raises(PlanningError, match="Unknown property group 'temprature'"):
        plan_sequence(None, 2.0, catalogue=cat, timings=timings, utilities=table,
                      category="temprature")
    with pytest.raises(PlanningError, match="not both"):
        plan_sequence("hot", 2.0, catalogue=cat, timings=timings, utilities=table,
                      category="temperature")
    with pytest.raises(PlanningError, match="Name a property or a category"):
        plan_sequence(None, 2.0, catalogue=cat, timings=timings, utilities=table)


def test_plan_all_takes_the_objective_and_category(data) -> None:
    cat, timings, table = data
    model = table_model(table, scale=1.5)
    plans = plan_all(None, (1.0, 2.0), table, catalogue=cat, timings=timings,
                     objective="recognition", model=model)
    assert len(plans) == 16 and {p.objective for p in plans} == {"recognition"}
    group = plan_all(None, (1.0, 2.0), table, catalogue=cat, timings=timings,
                     category="temperature", model=model)
    assert [(p.property, p.time_ratio) for p in group] == [("temperature", 1.0),
                                                           ("temperature", 2.0)]
    assert all(p.predicted_recognition is not None for p in group)


def test_plan_json_round_trips_the_recognition_fields(tmp_path: Path, data) -> None:
    cat, timings, table = data
    model = table_model(table, scale=1.5)
    plan = plan_sequence(None, 2.0, catalogue=cat, timings=timings, utilities=table,
                         objective="recognition", model=model, category="temperature")
    path = save_plan(plan, tmp_path / "plan.json")
    again = load_plan(path)
    assert again == plan
    raw = json.loads(path.read_text())
    raw["objective"] = "beauty"
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(raw))
    with pytest.raises(PlanFormatError, match="objective"):
        load_plan(bad)
    raw["objective"] = "recognition"
    raw["predicted_recognition"] = 1.5
    bad.write_text(json.dumps(raw))
    with pytest.raises(PlanFormatError, match="must be a probability"):
        load_plan(bad)
