"""Time the planner's dfs and exact per query on Table II, and exact on a 10x catalogue.

The recognition objective (branch and bound) is timed the same way beside the utility
objective, on a model whose evidence is Table II's utilities x1.5 (an element rated for two
properties raises both, so plans face confusions), and checked against brute force.

`--baseline FILE` also times another version of planner/generator/recognition.py in the
same run, query by query beside the current one, and checks their answers agree, e.g.
`git show HEAD~1:planner/generator/recognition.py > /tmp/recognition_before.py`.
"""

from __future__ import annotations

import argparse
import importlib.util
import random
import statistics
import sys
import time
from collections.abc import Callable
from typing import Any

from planner.catalogue import load_catalogue
from planner.common.method import PROPERTIES
from planner.generator import (
    build_problem,
    build_recognition_problem,
    clear_model_cache,
    exact,
    model_inputs,
    solve,
    solve_recognition,
)
from planner.generator.problem import (
    Candidate,
    Problem,
    Solution,
    compile_problem,
    limit_units,
)
from planner.recognition import RecognitionModel
from planner.timings import load_timings
from planner.utilities import TABLE2_PATH, UtilityTable, load_utilities

RATIOS = (1.0, 1.5, 2.0, 2.5, 3.0, 5.0)
SCALE = 10
#: Stop repeating a query after this many seconds of it (the first run always counts).
REPEAT_BUDGET_S = 0.3
MAX_REPEATS = 25
#: One dfs query slower than this is timed once, and later dfs rows are skipped.
DFS_CAP_S = 20.0
TARGET_SPEEDUP_AT_3 = 1000.0
TARGET_EXACT_S = 1e-3
TARGET_SCALED_S = 10e-3
#: Recognition objective targets (issue 12), at the study's ratios 1..3.
TARGET_RECOGNITION_S = 10e-3
TARGET_RECOGNITION_SCALED_S = 100e-3
#: Brute force (every sequence) checks branch and bound up to this ratio.
BRUTE_MAX_RATIO = 2.0


def cold(problem: Problem, limit_s: float, algorithm: str) -> Solution | None:
    """Solve with every cache emptied, as a first query for this problem would."""
    exact.clear_cache()
    compile_problem.cache_clear()
    return solve(problem, limit_s, algorithm)


def median_time(query: Callable[[Problem, float, str], Solution | None], problem: Problem,
                limit_s: float, algorithm: str) -> tuple[float, Solution | None, int]:
    """Return the median seconds of repeated queries, the answer and the number of runs."""
    times: list[float] = []
    answer = None
    spent = 0.0
    while not times or (spent < REPEAT_BUDGET_S and len(times) < MAX_REPEATS):
        # CPU time of this process: the machine may be shared, and the query is one thread.
        start = time.process_time()
        answer = query(problem, limit_s, algorithm)
        times.append(time.process_time() - start)
        spent += times[-1]
    return statistics.median(times), answer, len(times)


def scaled(problem: Problem, factor: int, seed: str) -> Problem:
    """Return a problem with `factor` variants of every candidate, same stages and holds."""
    rng = random.Random(seed)
    candidates = list(problem.candidates)
    for c in problem.candidates:
        for k in range(1, factor):
            stretch = rng.uniform(0.8, 1.25)
            candidates.append(Candidate(
                f"{c.name} #{k}", c.stage, c.hold_in, c.hold_out,
                tuple(round(d * stretch, 3) for d in c.durations),
                tuple(None if u is None else round(u + rng.uniform(-0.3, 0.3), 3)
                      for u in c.utilities)))
    return Problem(tuple(candidates), problem.transitions, problem.initial_hold,
                   problem.charge_transitions)


def table_model(table: UtilityTable, scale: float = 1.5) -> RecognitionModel:
    """Return a model whose evidence for p is `scale` x p's utility of each rated element."""
    evidence: dict[tuple[str, int], dict[str, float]] = {}
    for p in table.properties:
        for name, values in table.elements(p).items():
            for k, u in enumerate(values):
                if u is not None:
                    evidence.setdefault((name, k + 1), {})[p] = scale * u
    return RecognitionModel(PROPERTIES, dict.fromkeys(PROPERTIES, 0.0), -1.0, evidence,
                            {"source": f"Table II utilities x{scale:g}", "simulated": True})


def scaled_recognition(problem: Problem, model: RecognitionModel, factor: int,
                       seed: str) -> tuple[Problem, RecognitionModel]:
    """Return the 10x problem and a model giving each variant its element's evidence +-0.3."""
    rng = random.Random(seed)
    candidates = list(problem.candidates)
    evidence = {k: dict(v) for k, v in model.evidence.items()}
    for c in problem.candidates:
        for k in range(1, factor):
            stretch = rng.uniform(0.8, 1.25)
            name = f"{c.name} #{k}"
            candidates.append(Candidate(name, c.stage, c.hold_in, c.hold_out,
                                        tuple(round(d * stretch, 3) for d in c.durations),
                                        c.utilities))
            for reps in range(1, len(c.durations) + 1):
                if (c.name, reps) in model.evidence:
                    evidence[(name, reps)] = {
                        p: round(v + rng.uniform(-0.3, 0.3), 3)
                        for p, v in model.evidence[(c.name, reps)].items()}
    return (Problem(tuple(candidates), problem.transitions, problem.initial_hold,
                    problem.charge_transitions),
            RecognitionModel(model.properties, model.bias, model.none_logit, evidence,
                             model.provenance))


#: A recognition query: problem, seconds, model, property -> the plan.
Solver = Callable[[Problem, float, RecognitionModel, str], Solution | None]


def load_baseline(path: str) -> Solver:
    """Return a query running the `solve` of another recognition.py (the baseline)."""
    spec = importlib.util.spec_from_file_location("plan_speed_baseline", path)
    if spec is None or spec.loader is None:
        raise SystemExit(f"cannot load {path}")
    module = importlib.util.module_from_spec(spec)
    # Dataclasses look their module up while the file is being executed.
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)

    def query(problem: Problem, limit_s: float, model: RecognitionModel,
              prop: str) -> Solution | None:
        found = module.solve(problem, limit_units(limit_s), *model_inputs(model, (prop,)))
        return None if found is None else Solution(found.steps, 0, found.duration)

    return query


def recognition_time(problem: Problem, limit_s: float, model: RecognitionModel, prop: str,
                     algorithm: str = "exact", repeat: bool = True,
                     solver: Solver | None = None) -> tuple[float, Any]:
    """Return the median CPU seconds of cold recognition queries and the answer."""
    times: list[float] = []
    answer = None
    spent = 0.0
    while not times or (repeat and spent < REPEAT_BUDGET_S and len(times) < MAX_REPEATS):
        compile_problem.cache_clear()
        clear_model_cache()
        start = time.process_time()
        answer = solve_recognition(problem, limit_s, model, (prop,), algorithm) \
            if solver is None else solver(problem, limit_s, model, prop)
        times.append(time.process_time() - start)
        spent += times[-1]
    return statistics.median(times), answer


def recognition_section(catalogue: Any, timings: Any, table: UtilityTable,
                        problems: dict[str, Problem], default_s: float,
                        baseline: Solver | None = None) -> tuple[int, list[float]]:
    """Print the recognition objective's timings; return mismatches and the worst figures.

    The figures are the slowest query on Table II (measured, --transitions none) and the
    slowest property on the 10x catalogue at ratios 1..3, then the same for `baseline`.
    """
    model = table_model(table)
    before = f" {'before ms':>10}" if baseline else ""
    print(f"\nRecognition objective (branch and bound), model: {model.provenance['source']} "
          f"as evidence; cold = compile and model caches emptied; utility = exact cold on "
          f"the same property (baseline); brute = every sequence (ratios <= "
          f"{BRUTE_MAX_RATIO:g}){'; before = --baseline' if baseline else ''}:")
    print(f"{'ratio':>5} {'property':<9} {'utility ms':>10} {'recog ms':>10}{before} "
          f"{'brute ms':>10}  same  predicted")
    recognition = {m: build_recognition_problem(catalogue, timings, model, m)
                   for m in ("measured", "none")}
    mismatches = 0
    # Slowest at ratios 1..3: Table II measured, none, 10x; then the baseline's.
    worst = [0.0] * 6
    for ratio in RATIOS:
        limit = ratio * default_s
        for prop in PROPERTIES:
            t_util, _, _ = median_time(cold, problems[prop], limit, "exact")
            t_rec, found = recognition_time(recognition["measured"], limit, model, prop)
            if ratio <= 3:
                worst[0] = max(worst[0], t_rec)
            if baseline:
                t_before, earlier = recognition_time(recognition["measured"], limit, model,
                                                     prop, solver=baseline)
                mismatches += earlier != found
                if ratio <= 3:
                    worst[3] = max(worst[3], t_before)
            brute, same = "", ""
            if ratio <= BRUTE_MAX_RATIO:
                t_brute, reference = recognition_time(recognition["measured"], limit, model,
                                                      prop, "dfs", repeat=False)
                ok = found == reference
                mismatches += not ok
                brute, same = ms(t_brute), "yes" if ok else "NO"
            p = model.probabilities(found.steps)[prop] if found else float("nan")
            print(f"{ratio:>5g} {prop:<9} {ms(t_util)} {ms(t_rec)}"
                  f"{' ' + ms(t_before) if baseline else ''} {brute:>10}  {same:<4}  "
                  f"{p:9.1%}")
    free_mismatches = 0
    for ratio in RATIOS:
        for prop in PROPERTIES:
            limit = ratio * default_s
            t_rec, found = recognition_time(recognition["none"], limit, model, prop)
            worst[1] = max(worst[1], t_rec) if ratio <= 3 else worst[1]
            if baseline:
                t_before, earlier = recognition_time(recognition["none"], limit, model, prop,
                                                     solver=baseline)
                free_mismatches += earlier != found
                worst[4] = max(worst[4], t_before) if ratio <= 3 else worst[4]
            if ratio <= BRUTE_MAX_RATIO:
                _, reference = recognition_time(recognition["none"], limit, model, prop, "dfs",
                                                repeat=False)
                free_mismatches += found != reference
    mismatches += free_mismatches
    print(f"--transitions none: slowest cold recognition query (ratios 1..3) "
          f"{worst[1] * 1e3:.3f} ms{f' (before: {worst[4] * 1e3:.3f} ms)' if baseline else ''}"
          f"; branch and bound == brute force{' and before' if baseline else ''}: "
          f"{'yes' if not free_mismatches else f'NO ({free_mismatches} differ)'}")

    big, big_model = scaled_recognition(recognition["measured"], model, SCALE, "recognition")
    print(f"\nRecognition objective on the {SCALE}x catalogue (variants' evidence +-0.3), "
          f"cold, per property the median of repeated queries"
          f"{'; before = --baseline, same = both give the same plans' if baseline else ''}:")
    print(f"{'ratio':>5} {'median ms':>10} {'max ms':>10} {'slowest':<9}"
          + (f" {'before med':>10} {'before max':>10} {'faster':>6}  same" if baseline else ""))
    for ratio in RATIOS:
        limit = ratio * default_s
        # Beyond the study's ratios one query can take seconds: time each once.
        timed = {p: recognition_time(big, limit, big_model, p, repeat=ratio <= 3)
                 for p in PROPERTIES}
        times = {p: t for p, (t, _) in timed.items()}
        slowest = max(times, key=lambda p: times[p])
        if ratio <= 3:
            worst[2] = max(worst[2], times[slowest])
        line = (f"{ratio:>5g} {ms(statistics.median(times.values()))} {ms(times[slowest])} "
                f"{slowest:<9}")
        if baseline:
            earlier = {p: recognition_time(big, limit, big_model, p, repeat=ratio <= 3,
                                           solver=baseline) for p in PROPERTIES}
            before_times = [t for t, _ in earlier.values()]
            differ = sum(earlier[p][1] != timed[p][1] for p in PROPERTIES)
            mismatches += differ
            if ratio <= 3:
                worst[5] = max(worst[5], max(before_times))
            line += (f" {ms(statistics.median(before_times))} {ms(max(before_times))} "
                     f"{max(before_times) / times[slowest]:5.1f}x  "
                     f"{'yes' if not differ else f'NO ({differ})'}")
        print(line + ("" if ratio <= 3 else " (timed once)"))
    return mismatches, worst


def ms(seconds: float) -> str:
    """Return seconds as milliseconds for the tables."""
    return f"{seconds * 1e3:10.3f}"


def main() -> int:
    """Print the tables and whether each target is met; return 1 on a utility mismatch."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", metavar="FILE",
                        help="another recognition.py to time beside this one")
    args = parser.parse_args()
    baseline = load_baseline(args.baseline) if args.baseline else None
    catalogue = load_catalogue()
    timings = load_timings()
    table = load_utilities(TABLE2_PATH, catalogue)
    default_s = timings.default_duration(catalogue.default_sequence)
    problems = {p: build_problem(p, catalogue, timings, table) for p in table.properties}
    print(f"Table II, timings {timings.status}, default sequence {default_s:.3f} s; "
          f"CPU time, median of up to {MAX_REPEATS} runs per query; exact 'cold' empties its "
          f"caches first, 'warm' reuses the cached front.")
    print(f"{'ratio':>5} {'property':<9} {'dfs ms':>10} {'exact ms':>10} {'warm ms':>10} "
          f"{'dfs/exact':>10} {'dfs/warm':>10}  same")
    mismatches = 0
    dfs_capped = False
    summary: dict[float, tuple[list[float], list[float], list[float]]] = {}
    for ratio in RATIOS:
        limit = ratio * default_s
        dfs_times, cold_times, warm_times = summary.setdefault(ratio, ([], [], []))
        for prop, problem in problems.items():
            t_cold, fast, _ = median_time(cold, problem, limit, "exact")
            t_warm, _, _ = median_time(solve, problem, limit, "exact")
            cold_times.append(t_cold)
            warm_times.append(t_warm)
            if dfs_capped:
                print(f"{ratio:>5g} {prop:<9} {'skipped':>10} {ms(t_cold)} {ms(t_warm)}")
                continue
            t_dfs, reference, runs = median_time(cold, problem, limit, "dfs")
            dfs_times.append(t_dfs)
            same = fast is not None and reference is not None and \
                fast.utility == reference.utility
            mismatches += not same
            print(f"{ratio:>5g} {prop:<9} {ms(t_dfs)} {ms(t_cold)} {ms(t_warm)} "
                  f"{t_dfs / t_cold:10.1f} {t_dfs / t_warm:10.0f}  "
                  f"{'yes' if same else 'NO'}{'' if runs > 1 else ' (dfs timed once)'}")
            if t_dfs > DFS_CAP_S:
                dfs_capped = True
                print(f"  dfs took over {DFS_CAP_S:.0f} s: later dfs queries are skipped")
    print("\nPer ratio over the 8 properties (median query; total dfs / total exact):")
    print(f"{'ratio':>5} {'dfs ms':>10} {'exact ms':>10} {'warm ms':>10} "
          f"{'dfs/exact':>10} {'dfs/warm':>10}")
    for ratio, (dfs_times, cold_times, warm_times) in summary.items():
        if len(dfs_times) < len(cold_times):
            print(f"{ratio:>5g} {'(dfs capped on some properties)':>32}")
            continue
        print(f"{ratio:>5g} {ms(statistics.median(dfs_times))} "
              f"{ms(statistics.median(cold_times))} {ms(statistics.median(warm_times))} "
              f"{sum(dfs_times) / sum(cold_times):10.1f} "
              f"{sum(dfs_times) / sum(warm_times):10.0f}")

    # The published planner's mode: the same search with regrasps costing no time.
    free = {p: build_problem(p, catalogue, timings, table, "none") for p in table.properties}
    free_worst, free_mismatches = 0.0, 0
    for ratio in RATIOS:
        for problem in free.values():
            t_cold, fast, _ = median_time(cold, problem, ratio * default_s, "exact")
            free_worst = max(free_worst, t_cold)
            if not dfs_capped:
                free_mismatches += fast != cold(problem, ratio * default_s, "dfs")
    mismatches += free_mismatches
    print(f"\n--transitions none (regrasps cost no time): slowest cold exact query "
          f"{free_worst * 1e3:.3f} ms; exact == dfs on every query: "
          f"{'yes' if not free_mismatches else f'NO ({free_mismatches} differ)'}"
          f"{' (dfs skipped)' if dfs_capped else ''}")

    print(f"\nexact on a synthetic catalogue {SCALE}x larger (every property's candidates "
          f"x{SCALE}, durations x0.8..1.25, utilities +-0.3), cold:")
    print(f"{'ratio':>5} {'median ms':>10} {'max ms':>10} {'slowest':<9}")
    big = {p: scaled(problem, SCALE, p) for p, problem in problems.items()}
    scaled_worst = 0.0
    for ratio in RATIOS:
        limit = ratio * default_s
        times = {p: median_time(cold, problem, limit, "exact")[0]
                 for p, problem in big.items()}
        slowest = max(times, key=lambda p: times[p])
        scaled_worst = max(scaled_worst, times[slowest]) if ratio <= 3 else scaled_worst
        print(f"{ratio:>5g} {ms(statistics.median(times.values()))} {ms(times[slowest])} "
              f"{slowest:<9}")

    rec_mismatches, rec_worst = recognition_section(catalogue, timings, table, problems,
                                                    default_s, baseline)
    mismatches += rec_mismatches

    dfs3, cold3, warm3 = summary[3.0]
    worst_exact = max(t for _, c, _ in summary.values() for t in c)
    print("\nTargets:")
    if len(dfs3) == len(cold3):
        print(f"  exact >= {TARGET_SPEEDUP_AT_3:.0f}x faster than dfs at ratio 3: total "
              f"{sum(dfs3) / sum(cold3):.0f}x cold, {sum(dfs3) / sum(warm3):.0f}x warm; "
              f"per property cold {min(d / c for d, c in zip(dfs3, cold3, strict=True)):.1f}"
              f"x to {max(d / c for d, c in zip(dfs3, cold3, strict=True)):.0f}x")
        need_us = statistics.median(dfs3) / TARGET_SPEEDUP_AT_3 * 1e6
        print(f"    (dfs's median query at ratio 3 takes {statistics.median(dfs3) * 1e3:.3f} ms, "
              f"so {TARGET_SPEEDUP_AT_3:.0f}x needs {need_us:.1f} us per query)")
    print(f"  exact <= {TARGET_EXACT_S * 1e3:g} ms per query: slowest cold query "
          f"{worst_exact * 1e3:.3f} ms")
    print(f"  exact <= {TARGET_SCALED_S * 1e3:g} ms on the {SCALE}x catalogue (ratios 1..3): "
          f"slowest property median {scaled_worst * 1e3:.3f} ms")
    def versus(now: float, then: float) -> str:
        return f" (before: {then * 1e3:.3f} ms, {then / now:.1f}x)" if baseline else ""

    print(f"  recognition <= {TARGET_RECOGNITION_S * 1e3:g} ms per query (ratios 1..3): "
          f"slowest cold query {rec_worst[0] * 1e3:.3f} ms{versus(rec_worst[0], rec_worst[3])};"
          f" --transitions none {rec_worst[1] * 1e3:.3f} ms{versus(rec_worst[1], rec_worst[4])}")
    print(f"  recognition <= {TARGET_RECOGNITION_SCALED_S * 1e3:g} ms on the {SCALE}x catalogue "
          f"(ratios 1..3): slowest property median {rec_worst[2] * 1e3:.3f} ms"
          f"{versus(rec_worst[2], rec_worst[5])}")
    print(f"  identical answers (utilities; recognition vs brute force"
          f"{' and the baseline' if baseline else ''}): "
          f"{'yes' if not mismatches else f'NO ({mismatches} differ)'}")
    return 1 if mismatches else 0


if __name__ == "__main__":
    sys.exit(main())
