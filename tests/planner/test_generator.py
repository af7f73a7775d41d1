"""The generator on the real catalogue, its tie-breaking, and exact == dfs on random problems."""

from __future__ import annotations

import itertools
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from planner.catalogue import SAME, STAGES, load_catalogue
from planner.generator import ALGORITHMS, PlanningError, build_problem, plan_sequence, solve
from planner.generator.problem import SCALE, Candidate, Problem, evaluate, limit_units
from planner.plan import load_plan
from planner.timings import load_timings
from planner.utilities import load_utilities

from .helpers import edited

RATIOS = (1, 1.5, 2, 2.5, 3)


@pytest.fixture(scope="module")
def data():
    cat = load_catalogue()
    return cat, load_timings(), load_utilities(catalogue=cat)


def plan(data, prop: str, ratio: float, algorithm: str = "exact"):
    cat, timings, table = data
    return plan_sequence(prop, ratio, algorithm=algorithm, catalogue=cat, timings=timings,
                         utilities=table)


def test_light_at_ratio_1_is_one_grasp_and_one_transport(data) -> None:
    p = plan(data, "light", 1)
    assert [e.stage for e in p.key_elements()] == ["grasp", "transport"]


def test_light_with_more_time_adds_raise_and_lower(data) -> None:
    names = {e.element for e in plan(data, "light", 2).key_elements()}
    assert "raise and lower" in names
    assert {e.stage for e in plan(data, "light", 2).key_elements()} >= {"handle"}


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_all_plans_fit_are_well_formed_and_monotone(data, algorithm: str) -> None:
    cat, _, table = data
    for prop in table.properties:
        previous = None
        for ratio in RATIOS:
            p = plan(data, prop, ratio, algorithm)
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
                assert e.hold_in == holds
                if motion is not None:
                    assert e.hold_in in motion.hold_in
                    assert e.utility == table.utility(prop, e.element, e.repetitions)
                holds = e.hold_out
            assert load_plan(p.to_dict()) == p
            if previous is not None:
                assert p.utility >= previous - 1e-9
            previous = p.utility


def test_exact_and_dfs_agree_on_the_real_catalogue(data) -> None:
    _, _, table = data
    for prop in table.properties:
        for ratio in (*RATIOS, 5):
            assert plan(data, prop, ratio, "exact").elements == \
                plan(data, prop, ratio, "dfs").elements


def test_transition_is_inserted_with_its_time(data) -> None:
    p = plan(data, "light", 1.5)
    stages = [e.stage for e in p.elements]
    assert "transition" in stages
    t = p.elements[stages.index("transition")]
    assert t.utility == 0 and t.motion.startswith("regrasp_")
    assert t.duration_s == load_timings().transition(t.hold_in, t.hold_out)


def test_subgoals_follow_repetitions(data) -> None:
    p = plan(data, "smelly", 2.5)
    fan = next(e for e in p.elements if e.element == "fan while cover")
    motion = load_catalogue().motion("fan while cover")
    assert len(fan.subgoals) == len(motion.subgoals.expand(fan.repetitions))
    assert {s.frame for s in fan.subgoals} == {"object"}
    move = p.elements[-1]
    assert {s.frame for s in move.subgoals} == {"goal"}


def test_ratio_below_one_is_refused(data) -> None:
    with pytest.raises(PlanningError, match="Time ratio must be a number >= 1"):
        plan(data, "hot", 0.9)


def test_unknown_property_and_algorithm(data) -> None:
    with pytest.raises(ValueError, match="Did you mean 'fragile'"):
        plan(data, "fragil", 2)
    with pytest.raises(PlanningError, match="Unknown algorithm 'bfs'"):
        plan(data, "hot", 2, "bfs")


def test_nothing_fits_names_limit_and_shortest(tmp_path: Path, data) -> None:
    # Without both_middle, move needs a regrasp after grasp from middle: longer than ratio 1.
    def edit(d: dict) -> None:
        d["motions"][1]["hold_in"] = ["both_top"]
    cat = load_catalogue(edited(tmp_path, "catalogue", edit))
    timings = load_timings()
    with pytest.raises(PlanningError, match=r"limit is 8\.000 s, the shortest executable "
                                            r"sequence takes 10\.000 s"):
        plan_sequence("light", 1, catalogue=cat, timings=timings,
                      utilities=load_utilities(catalogue=cat))


def cand(name: str, stage: str, d: float, u: float, hold_in=("none",), hold_out=SAME):
    return Candidate(name, stage, tuple(hold_in), hold_out, (d,), (u,))


def base(extra=()):
    return (cand("g", "grasp", 1, 0, ("none",), "h"), cand("t", "transport", 1, 0, ("h",)),
            *extra)


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_ties_prefer_shorter_then_fewer_then_names(algorithm: str) -> None:
    # Same utility: the shorter grasp wins.
    p = Problem(base((cand("b", "grasp", 0.5, 0, ("none",), "h"),)), ())
    assert solve(p, 10, algorithm).steps == (("b", 1), ("t", 1))
    # Same utility and duration: one transport beats a handle plus a transport.
    p = Problem(base((cand("h1", "handle", 1, 1, ("h",)),
                      cand("t2", "transport", 2, 1, ("h",)))), ())
    assert solve(p, 3, algorithm).steps == (("g", 1), ("t2", 1))
    assert solve(p, 4, algorithm).steps == (("g", 1), ("h1", 1), ("t2", 1))
    # Same utility, duration and length: lexicographic by names in execution order.
    p = Problem(base((cand("p2", "prepare", 1, 1, ("none",), "none"),
                      cand("p1", "prepare", 1, 1, ("none",), "none"))), ())
    assert solve(p, 3, algorithm).steps == (("p1", 1), ("g", 1), ("t", 1))
    assert solve(p, 4, algorithm).steps == (("p1", 1), ("p2", 1), ("g", 1), ("t", 1))


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_cheapest_transition_is_chosen(algorithm: str) -> None:
    cands = (cand("g", "grasp", 1, 0, ("none",), "a"),
             cand("t", "transport", 1, 1, ("b", "c")))
    p = Problem(cands, (("a", "b", 3.0), ("a", "c", 2.0)))
    best = solve(p, 10, algorithm)
    assert best.duration == 4 * SCALE
    assert solve(p, 3.9, algorithm) is None


# Random problems: a few holds, small stages, durations and utilities on coarse grids so
# that ties are frequent and the tie-break is exercised.
HOLDS = ("none", "a", "b", "c")


@st.composite
def problems(draw) -> Problem:
    sizes = {"prepare": draw(st.integers(0, 4)), "grasp": draw(st.integers(1, 3)),
             "handle": draw(st.integers(0, 4)), "transport": draw(st.integers(1, 2))}
    names = draw(st.permutations([f"e{i:02d}" for i in range(16)]))
    cands = []
    for stage, count in sizes.items():
        # Like the real catalogue, a set stage often shares one hold_in and keeps the hold.
        uniform = stage in ("prepare", "handle") and draw(st.booleans())
        shared = tuple(draw(st.lists(st.sampled_from(HOLDS), min_size=1, max_size=2,
                                     unique=True)))
        for _ in range(count):
            reps = draw(st.sampled_from([1, 4])) if stage in ("prepare", "handle") else 1
            hold_in = shared if uniform else tuple(draw(st.lists(
                st.sampled_from(HOLDS), min_size=1, max_size=3, unique=True)))
            hold_out = SAME if uniform else draw(st.sampled_from((*HOLDS, SAME)))
            durations = tuple(draw(st.integers(1, 8)) * 0.5 for _ in range(reps))
            utilities = tuple(draw(st.one_of(st.none(), st.integers(-4, 12).map(lambda x: x / 4)))
                              for _ in range(reps))
            cands.append(Candidate(names.pop(), stage, hold_in, hold_out, durations, utilities))
    pairs = [(a, b) for a in HOLDS[1:] for b in HOLDS[1:] if a != b]
    chosen = draw(st.lists(st.sampled_from(pairs), unique=True, max_size=len(pairs)))
    transitions = tuple((a, b, draw(st.integers(1, 4)) * 0.5) for a, b in chosen)
    return Problem(tuple(cands), transitions)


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
            scored = evaluate(problem, steps)
            if scored is None or scored[1] > limit_units(limit_s):
                continue
            key = (-scored[0], scored[1], len(steps), tuple(n for n, _ in steps), reps)
            best = key if best is None or key < best else best
    return best


@settings(max_examples=250, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(problems(), st.integers(0, 40).map(lambda x: x / 2))
def test_exact_equals_dfs_and_fits(problem: Problem, limit_s: float) -> None:
    fast, reference = solve(problem, limit_s, "exact"), solve(problem, limit_s, "dfs")
    assert fast == reference
    if fast is not None:
        assert fast.duration <= limit_units(limit_s)
        assert evaluate(problem, fast.steps) == (fast.utility, fast.duration)


@settings(max_examples=40, deadline=None)
@given(problems(), st.integers(0, 30).map(lambda x: x / 2))
def test_dfs_matches_itertools_brute_force(problem: Problem, limit_s: float) -> None:
    small = Problem(tuple(c for c in problem.candidates
                          if c.stage in ("grasp", "transport") or len(c.utilities) == 1),
                    problem.transitions)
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
