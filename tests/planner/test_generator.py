"""The generator on the real catalogue, its tie-breaking, and exact == dfs on random problems."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from planner.catalogue import SAME, STAGES, load_catalogue
from planner.common.method import DEFAULT_RATIOS
from planner.generator import (
    ALGORITHMS,
    PlanningError,
    build_problem,
    exact,
    plan_sequence,
    solve,
)
from planner.generator import draws as draws_module
from planner.generator.problem import (
    SCALE,
    Candidate,
    Problem,
    evaluate,
    limit_units,
    units,
)
from planner.plan import load_plan
from planner.timings import load_timings
from planner.utilities import load_utilities

from .helpers import edited

RATIOS = DEFAULT_RATIOS
MODES = ("measured", "none")


@pytest.fixture(scope="module")
def data():
    cat = load_catalogue()
    return cat, load_timings(), load_utilities(catalogue=cat)


def plan(data, prop: str, ratio: float, algorithm: str = "exact",
         transitions: str = "measured"):
    cat, timings, table = data
    return plan_sequence(prop, ratio, algorithm=algorithm, catalogue=cat, timings=timings,
                         utilities=table, transitions=transitions)


def test_light_at_ratio_1_is_one_grasp_and_one_transport(data) -> None:
    p = plan(data, "light", 1)
    assert [e.stage for e in p.key_elements()] == ["grasp", "transport"]


def test_light_with_more_time_adds_handle_elements_such_as_raise_and_lower(data) -> None:
    # As published: more time brings handle elements (raise and lower among them) and a
    # higher utility.  Which ratio first fits them depends on the measured timings.
    plans = [plan(data, "light", ratio) for ratio in RATIOS]
    handles = [{e.element for e in p.key_elements() if e.stage == "handle"} for p in plans]
    assert not handles[0]
    assert "raise and lower" in set().union(*handles[1:])
    assert plans[-1].utility > plans[0].utility


@pytest.mark.parametrize("transitions", MODES)
@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_all_plans_fit_are_well_formed_and_monotone(data, algorithm: str,
                                                    transitions: str) -> None:
    cat, _, table = data
    for prop in table.properties:
        previous = None
        for ratio in RATIOS:
            p = plan(data, prop, ratio, algorithm, transitions)
            assert p.transitions == transitions
            assert p.duration_s <= p.time_limit_s + 1e-6
            assert p.time_limit_s == pytest.approx(ratio * load_timings().default_duration())
            stages = [e.stage for e in p.key_elements()]
            assert stages.count("grasp") == 1 and stages.count("transport") == 1
            order = [STAGES.index(s) for s in stages]
            assert order == sorted(order)
            names = [e.element for e in p.key_elements()]
            assert len(names) == len(set(names))
            holds = "none"
            for e in p.elements:
                motion = cat.motion(e.element) if e.stage != "transition" else None
                if transitions == "measured":
                    assert e.hold_in == holds
                elif e.hold_in != holds:
                    # Unplanned regrasp: the catalogue must have it, or sim cannot render.
                    cat.transition(holds, e.hold_in)
                if motion is not None:
                    assert e.hold_in in motion.hold_in
                    assert e.hold_out == motion.leaves(e.hold_in)
                    assert e.utility == table.utility(prop, e.element, e.repetitions)
                holds = e.hold_out
            assert load_plan(p.to_dict()) == p
            if previous is not None:
                assert p.utility >= previous - 1e-9
            previous = p.utility


@pytest.mark.parametrize("transitions", MODES)
def test_exact_and_dfs_agree_on_the_real_catalogue(data, transitions: str) -> None:
    _, _, table = data
    for prop in table.properties:
        for ratio in (*RATIOS, 5):
            assert plan(data, prop, ratio, "exact", transitions).elements == \
                plan(data, prop, ratio, "dfs", transitions).elements


def test_without_transitions_a_sequence_takes_its_elements_time(data) -> None:
    cat, timings, table = data
    for prop in table.properties:
        for ratio in RATIOS:
            measured = plan(data, prop, ratio)
            published = plan(data, prop, ratio, transitions="none")
            assert all(e.stage != "transition" for e in published.elements)
            assert published.duration_s == pytest.approx(
                sum(timings.duration(e.element, e.repetitions) for e in published.elements))
            # Dropping regrasp times only frees time, so the utility cannot fall.
            assert published.utility >= measured.utility - 1e-9
            assert published.to_dict()["transitions"] == "none"
            assert "exclude the regrasps" in published.to_dict()["note"]
            assert load_plan(published.to_dict()) == published


def test_without_transitions_a_one_hand_grasp_fits_beside_the_default(tmp_path: Path,
                                                                       data) -> None:
    # Give grasp with one hand the default grasp's time and let move start only from a
    # two-hand hold: with transitions none the one-hand grasp fits at ratio 1 although
    # move needs a regrasp after it; measured, the regrasp's time does not fit.
    def same_time(d: dict) -> None:
        d["motions"]["grasp with one hand"] = list(d["motions"]["grasp from middle"])

    cat = two_hand_move(tmp_path)
    equal = load_timings(edited(tmp_path, "timings", same_time))
    table = only(tmp_path, "light", {"grasp with one hand": {1: 2.0}})
    none = plan_sequence("light", 1, catalogue=cat, timings=equal, utilities=table,
                         transitions="none")
    assert [e.element for e in none.elements] == ["grasp with one hand", "move"]
    assert none.elements[1].hold_in in cat.motion("move").hold_in
    measured = plan_sequence("light", 1, catalogue=cat, timings=equal, utilities=table)
    assert [e.element for e in measured.elements] == ["grasp from middle", "move"]


def test_unknown_transition_mode_is_refused(data) -> None:
    with pytest.raises(PlanningError, match="Unknown transition mode 'some'.*'measured', 'none'"):
        plan(data, "hot", 2, transitions="some")


def only(tmp_path: Path, prop: str, keep: dict[str, dict[int, float]]):
    """Return a copy of Table II where `prop` rates only the given elements and counts."""
    def edit(d: dict) -> None:
        d["utilities"] = [e for e in d["utilities"] if e["property"] != prop] + [
            {"property": prop, "element": name, "repetitions": k, "utility": u}
            for name, counts in keep.items() for k, u in counts.items()]
    return load_utilities(edited(tmp_path, "utilities", edit))


def two_hand_move(tmp_path: Path):
    """Return the catalogue with move starting only from two-hand holds."""
    def edit(d: dict) -> None:
        move = next(m for m in d["motions"] if m["name"] == "move")
        move["hold_in"] = [h for h in move["hold_in"] if h != "left"]
    return load_catalogue(edited(tmp_path, "catalogue", edit))


def test_transition_is_inserted_with_its_time(tmp_path: Path, data) -> None:
    _, timings, _ = data
    # Grasping with one hand leaves the left hand holding; this move needs both hands.
    cat = two_hand_move(tmp_path)
    table = only(tmp_path, "light", {"grasp with one hand": {1: 2.0}})
    grasp = cat.motion("grasp with one hand")
    move = cat.motion("move")
    assert grasp.hold_out not in move.hold_in
    needed = min(timings.transition(grasp.hold_out, h) for h in move.hold_in
                 if (grasp.hold_out, h) in timings.transitions)
    total = timings.duration(grasp.name) + needed + timings.duration(move.name)
    p = plan_sequence("light", total / timings.default_duration() + 1e-6, catalogue=cat,
                      timings=timings, utilities=table)
    assert [e.stage for e in p.elements] == ["grasp", "transition", "transport"]
    t = p.elements[1]
    assert t.utility == 0 and t.motion == f"regrasp_{t.hold_in}_to_{t.hold_out}"
    assert (t.hold_in, t.duration_s) == (grasp.hold_out, needed)
    assert t.hold_out in move.hold_in and p.elements[2].hold_in == t.hold_out
    assert p.duration_s == pytest.approx(total)


def test_subgoals_follow_repetitions(tmp_path: Path, data) -> None:
    cat, timings, _ = data
    table = only(tmp_path, "light", {"grasp with one hand": {1: 0.5},
                                      "raise and lower": {3: 2.0}})
    p = plan_sequence("light", 10, catalogue=cat, timings=timings, utilities=table)
    raise_ = next(e for e in p.elements if e.element == "raise and lower")
    motion = cat.motion("raise and lower")
    assert raise_.repetitions == 3
    expected = motion.subgoals.expand(3)
    assert [(s.name, s.phase, s.repetition) for s in raise_.subgoals] == list(expected)
    assert sum(s.phase == "cycle" for s in raise_.subgoals) == 3 * len(motion.subgoals.cycle)
    for e in p.key_elements():
        assert {s.frame for s in e.subgoals} == {"goal" if e.stage == "transport" else "object"}


def test_every_planned_element_lists_its_subgoal_poses(data) -> None:
    cat, _, table = data
    for prop in table.properties:
        for e in plan(data, prop, 3).key_elements():
            poses = cat.motion(e.element).subgoals.expand(e.repetitions)
            assert [s.name for s in e.subgoals] == [name for name, _, _ in poses]


def test_ratio_below_one_is_refused(data) -> None:
    with pytest.raises(PlanningError, match="Time ratio must be a number >= 1"):
        plan(data, "hot", 0.9)


def test_unknown_property_and_algorithm(data) -> None:
    with pytest.raises(ValueError, match="Did you mean 'fragile'"):
        plan(data, "fragil", 2)
    with pytest.raises(PlanningError, match="Unknown algorithm 'bfs'"):
        plan(data, "hot", 2, "bfs")


def test_nothing_fits_names_limit_and_shortest(tmp_path: Path, data) -> None:
    # If move only started from both_top, light's grasps would each need a regrasp first.
    def edit(d: dict) -> None:
        move = next(m for m in d["motions"] if m["name"] == "move")
        move["hold_in"] = ["both_top"]
    cat = load_catalogue(edited(tmp_path, "catalogue", edit))
    timings = load_timings()
    table = load_utilities(catalogue=cat)
    grasps = [cat.motion(n) for n in table.elements("light") if cat.motion(n).stage == "grasp"]
    assert all(g.hold_out != "both_top" for g in grasps)
    shortest = min(timings.duration(g.name) + timings.transition(g.hold_out, "both_top")
                   for g in grasps) + timings.duration("move")
    limit = timings.default_duration()
    assert shortest > limit
    with pytest.raises(PlanningError, match=rf"limit is {limit:.3f} s, the shortest "
                                            rf"executable sequence takes {shortest:.3f} s"):
        plan_sequence("light", 1, catalogue=cat, timings=timings, utilities=table)
    assert plan_sequence("light", shortest / limit + 1e-6, catalogue=cat, timings=timings,
                         utilities=table).duration_s == pytest.approx(shortest)


def cand(name: str, stage: str, d: float, u: float, hold_in=("none",), hold_out=SAME):
    return Candidate(name, stage, tuple(hold_in), hold_out, (d,), (u,))


def base(extra=()):
    return (cand("g", "grasp", 1, 0, ("none",), "h"), cand("t", "transport", 1, 0, ("h",)),
            *extra)


def steps(problem: Problem, limit_s: float, algorithm: str) -> tuple[tuple[str, int], ...]:
    best = solve(problem, limit_s, algorithm)
    assert best is not None
    return best.steps


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_ties_prefer_shorter_then_fewer_then_names(algorithm: str) -> None:
    # Same utility: the shorter grasp wins.
    p = Problem(base((cand("b", "grasp", 0.5, 0, ("none",), "h"),)), ())
    assert steps(p, 10, algorithm) == (("b", 1), ("t", 1))
    # Same utility and duration: one transport beats a handle plus a transport.
    p = Problem(base((cand("h1", "handle", 1, 1, ("h",)),
                      cand("t2", "transport", 2, 1, ("h",)))), ())
    assert steps(p, 3, algorithm) == (("g", 1), ("t2", 1))
    assert steps(p, 4, algorithm) == (("g", 1), ("h1", 1), ("t2", 1))
    # Same utility, duration and length: lexicographic by names in execution order.
    p = Problem(base((cand("p2", "prepare", 1, 1, ("none",), "none"),
                      cand("p1", "prepare", 1, 1, ("none",), "none"))), ())
    assert steps(p, 3, algorithm) == (("p1", 1), ("g", 1), ("t", 1))
    assert steps(p, 4, algorithm) == (("p1", 1), ("p2", 1), ("g", 1), ("t", 1))


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_cheapest_transition_is_chosen(algorithm: str) -> None:
    cands = (cand("g", "grasp", 1, 0, ("none",), "a"),
             cand("t", "transport", 1, 1, ("b", "c")))
    p = Problem(cands, (("a", "b", 3.0), ("a", "c", 2.0)))
    best = solve(p, 10, algorithm)
    assert best is not None and best.duration == 4 * SCALE
    assert solve(p, 3.9, algorithm) is None


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_order_against_names_when_hold_out_differs(algorithm: str) -> None:
    # h1 and h2 start from the same holds but leave different ones: only h2 then h1 ends
    # in the hold the transport needs, although h1 sorts first.
    cands = (cand("g", "grasp", 1, 0, ("none",), "a"),
             cand("h1", "handle", 1, 1, ("a", "c"), "c"),
             cand("h2", "handle", 1, 1, ("a", "c"), "a"),
             cand("t", "transport", 1, 0, ("c",)))
    assert steps(Problem(cands, ()), 10, algorithm) == (("g", 1), ("h2", 1), ("h1", 1),
                                                         ("t", 1))


# Random problems: a few holds, small stages, durations and utilities on coarse grids so
# that ties are frequent and the tie-break is exercised.
HOLDS = ("none", "a", "b", "c")
SET_STAGES = ("prepare", "handle")


@st.composite
def problems(draw) -> Problem:
    sizes = {"prepare": draw(st.integers(0, 4)), "grasp": draw(st.integers(1, 3)),
             "handle": draw(st.integers(0, 5)), "transport": draw(st.integers(1, 2))}
    names = draw(st.permutations([f"e{i:02d}" for i in range(16)]))
    holds = st.lists(st.sampled_from(HOLDS), min_size=1, max_size=3, unique=True)
    cands = []
    for stage, count in sizes.items():
        # Elements before the grasp mostly start from the table, as in the real catalogue.
        from_table = stage in ("prepare", "grasp") and draw(st.integers(0, 3)) > 0

        def hold_in(extra: list[str], table: bool = from_table) -> tuple[str, ...]:
            return tuple(dict.fromkeys(["none", *extra] if table else extra))

        # A set stage's candidates often fall into a few classes sharing hold_in and
        # hold_out (the exact search orders each class by name); classes may share hold_in
        # and differ in hold_out only.
        first = hold_in(draw(holds))
        templates = [(first, draw(st.sampled_from((*HOLDS, SAME)))),
                     (first if draw(st.booleans()) else hold_in(draw(holds)),
                      draw(st.sampled_from((*HOLDS, SAME))))]
        mode = draw(st.sampled_from(("classes", "random"))) if stage in SET_STAGES \
            else "random"
        for _ in range(count):
            reps = draw(st.sampled_from([1, 4])) if stage in SET_STAGES else 1
            if mode == "classes":
                accepts, leaves = draw(st.sampled_from(templates))
            else:
                accepts, leaves = hold_in(draw(holds)), draw(st.sampled_from((*HOLDS, SAME)))
            durations = tuple(draw(st.integers(1, 8)) * 0.5 for _ in range(reps))
            utilities = tuple(draw(st.one_of(st.none(), st.integers(-4, 12).map(lambda x: x / 4)))
                              for _ in range(reps))
            cands.append(Candidate(names.pop(), stage, accepts, leaves, durations, utilities))
    pairs = [(a, b) for a in HOLDS[1:] for b in HOLDS[1:] if a != b]
    chosen = draw(st.lists(st.sampled_from(pairs), unique=True, max_size=len(pairs)))
    transitions = tuple((a, b, draw(st.integers(1, 4)) * 0.5) for a, b in chosen)
    return Problem(tuple(cands), transitions, charge_transitions=draw(st.booleans()))


def score(problem: Problem, steps) -> tuple[int, int] | None:
    """Return (utility, duration) in units of a sequence, walking its holds directly."""
    by_name = {c.name: c for c in problem.candidates}
    cost = {(a, b): d for a, b, d in problem.transitions}
    hold, utility, duration = problem.initial_hold, 0, 0
    for name, reps in steps:
        c = by_name[name]
        if hold not in c.hold_in:
            reachable = sorted((cost[(hold, h)], h) for h in c.hold_in if (hold, h) in cost)
            if not reachable:
                return None
            paid, hold = reachable[0]
            if problem.charge_transitions:
                duration += units(paid)
        if reps > len(c.durations) or c.utilities[reps - 1] is None:
            return None
        utility += units(c.utilities[reps - 1])
        duration += units(c.durations[reps - 1])
        hold = hold if c.hold_out == SAME else c.hold_out
    return utility, duration


def brute_force(problem: Problem, limit_s: float):
    """Enumerate every ordered sequence with itertools and return the best key."""
    by_stage = {s: [c for c in problem.candidates if c.stage == s] for s in STAGES}

    def orderings(stage: str):
        pool = by_stage[stage]
        if stage in ("grasp", "transport"):
            return [(c,) for c in pool]
        return [p for k in range(len(pool) + 1) for p in itertools.permutations(pool, k)]

    best = None
    for parts in itertools.product(*(orderings(s) for s in STAGES)):
        seq = [c for part in parts for c in part]
        for reps in itertools.product(*(range(1, len(c.utilities) + 1) for c in seq)):
            steps = tuple((c.name, k) for c, k in zip(seq, reps, strict=True))
            scored = score(problem, steps)
            if scored is None or scored[1] > limit_units(limit_s):
                continue
            key = (-scored[0], scored[1], len(steps), tuple(n for n, _ in steps), reps)
            best = key if best is None or key < best else best
    return best


@pytest.mark.slow
@settings(max_examples=250, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(problems(), st.integers(0, 40).map(lambda x: x / 2))
def test_exact_equals_dfs_and_fits(problem: Problem, limit_s: float) -> None:
    fast, reference = solve(problem, limit_s, "exact"), solve(problem, limit_s, "dfs")
    assert fast == reference
    if fast is not None:
        assert fast.duration <= limit_units(limit_s)
        assert evaluate(problem, fast.steps) == (fast.utility, fast.duration)
        assert score(problem, fast.steps) == (fast.utility, fast.duration)


@settings(max_examples=80, deadline=None)
@given(problems(), st.integers(0, 40).map(lambda x: x / 2))
def test_free_transitions_never_lower_the_best_utility(problem: Problem,
                                                       limit_s: float) -> None:
    charged = Problem(problem.candidates, problem.transitions, charge_transitions=True)
    free = Problem(problem.candidates, problem.transitions, charge_transitions=False)
    for algorithm in ALGORITHMS:
        with_cost, without = solve(charged, limit_s, algorithm), solve(free, limit_s, algorithm)
        if with_cost is not None:
            assert without is not None and without.utility >= with_cost.utility
            # Free transitions: the sequence takes exactly its elements' time.
        if without is not None:
            by_name = {c.name: c for c in free.candidates}
            assert without.duration == sum(units(by_name[n].durations[k - 1])
                                           for n, k in without.steps)


@settings(max_examples=40, deadline=None)
@given(problems(), st.integers(0, 30).map(lambda x: x / 2))
def test_dfs_matches_itertools_brute_force(problem: Problem, limit_s: float) -> None:
    small = Problem(tuple(c for c in problem.candidates
                          if c.stage in ("grasp", "transport") or len(c.utilities) == 1),
                    problem.transitions, charge_transitions=problem.charge_transitions)
    got = solve(small, limit_s, "dfs")
    expected = brute_force(small, limit_s)
    if expected is None:
        assert got is None
    else:
        assert got is not None
        assert (-got.utility, got.duration, len(got.steps),
                tuple(n for n, _ in got.steps), tuple(k for _, k in got.steps)) == expected


@settings(max_examples=60, deadline=None)
@given(problems(), st.lists(st.integers(0, 40).map(lambda x: x / 2), min_size=2, max_size=6))
def test_utility_never_falls_as_the_limit_grows(problem: Problem, limits: list[float]) -> None:
    utilities = []
    for limit_s in sorted(limits):
        best = solve(problem, limit_s, "exact")
        utilities.append(None if best is None else best.utility)
    found = [u for u in utilities if u is not None]
    assert found == sorted(found)
    # Once something fits, something keeps fitting.
    assert utilities[len(utilities) - len(found):] == found


def test_build_problem_uses_only_rated_elements(data) -> None:
    cat, timings, table = data
    problem = build_problem("light", cat, timings, table)
    assert {c.name for c in problem.candidates} == set(table.elements("light"))


@settings(max_examples=80, deadline=None)
@given(problems(), st.lists(st.integers(0, 40).map(lambda x: x / 2), min_size=2, max_size=6))
def test_cached_fronts_answer_later_queries_in_any_order(problem: Problem,
                                                         limits: list[float]) -> None:
    exact.clear_cache()
    for limit_s in limits:
        assert solve(problem, limit_s, "exact") == solve(problem, limit_s, "dfs")


@settings(max_examples=80, deadline=None)
@given(problems())
def test_shortest_is_the_first_duration_anything_fits_in(problem: Problem) -> None:
    shortest = exact.shortest(problem)
    if shortest is None:
        assert solve(problem, 1000.0, "dfs") is None
        return
    best = solve(problem, shortest / SCALE, "dfs")
    assert best is not None
    # Durations lie on a 0.5 s grid, so a quarter second less leaves nothing that fits.
    assert solve(problem, shortest / SCALE - 0.25, "dfs") is None


def _with_utilities(problem: Problem, values: dict[tuple[str, int], float]) -> Problem:
    """Return `problem` with each offered option's utility replaced from `values`."""
    cands = tuple(Candidate(c.name, c.stage, c.hold_in, c.hold_out, c.durations,
                            tuple(None if u is None else values[(c.name, k + 1)]
                                  for k, u in enumerate(c.utilities)))
                  for c in problem.candidates)
    return Problem(cands, problem.transitions, problem.initial_hold, problem.charge_transitions)


@pytest.mark.slow
@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(problems(), st.lists(st.integers(0, 40).map(lambda x: x / 2), min_size=1, max_size=4),
       st.lists(st.lists(st.integers(-8, 12).map(lambda x: x / 4), min_size=60, max_size=60),
                min_size=1, max_size=4))
def test_draws_pick_what_exact_and_dfs_pick_under_each_draw(problem: Problem,
                                                            limits: list[float],
                                                            draws: list[list[float]]) -> None:
    sequences = draws_module.enumerate_sequences(problem, max(limits))
    values = np.array([row[:len(sequences.columns)] for row in draws])
    best = sequences.best(values, limits)
    for k, row in enumerate(values):
        edited_problem = _with_utilities(problem, dict(zip(sequences.columns, row, strict=True)))
        for j, limit_s in enumerate(limits):
            expected = solve(edited_problem, limit_s, "dfs")
            assert expected == solve(edited_problem, limit_s, "exact")
            got = () if best[k, j] < 0 else sequences.steps[best[k, j]]
            assert got == (() if expected is None else expected.steps)


@pytest.mark.parametrize("transitions", MODES)
def test_draws_on_the_real_catalogue_match_the_planner(data, transitions: str) -> None:
    cat, timings, table = data
    default_s = timings.default_duration(cat.default_sequence)
    rng = np.random.default_rng(3)
    for prop in table.properties:
        problem = build_problem(prop, cat, timings, table, transitions)
        sequences = draws_module.enumerate_sequences(problem, RATIOS[-1] * default_s)
        point = sequences.point(table.elements(prop))
        values = np.vstack([point, point + np.round(rng.normal(0, 0.4, (5, len(point))), 2)])
        best = sequences.best(values, [r * default_s for r in RATIOS])
        for k, row in enumerate(values):
            edited_problem = _with_utilities(problem, dict(zip(sequences.columns, row,
                                                               strict=True)))
            for j, ratio in enumerate(RATIOS):
                found = solve(edited_problem, ratio * default_s, "exact")
                assert found is not None and sequences.steps[best[k, j]] == found.steps
        # Row 0 is the table itself: the plans `propcomm plan` makes.
        for j, ratio in enumerate(RATIOS):
            assert sequences.steps[best[0, j]] == \
                plan(data, prop, ratio, transitions=transitions).sequence()


def test_draws_refuse_a_limit_beyond_the_enumerated_one(data) -> None:
    cat, timings, table = data
    sequences = draws_module.enumerate_sequences(build_problem("hot", cat, timings, table), 20.0)
    with pytest.raises(ValueError, match="beyond the 20.000 s"):
        sequences.fitting(25.0)
    with pytest.raises(ValueError, match="columns"):
        sequences.best(np.zeros((1, len(sequences.columns) + 1)), [10.0])
