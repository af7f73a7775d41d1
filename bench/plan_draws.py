"""Time all 40 plans (8 properties x 5 ratios) under 1,000 utility draws.

Value of information and plan stability replan under many posterior draws of the
utilities. The draw planner (planner.generator.draws) enumerates each property's
executable sequences once and scores every draw with one matrix product; the baseline in
the same run is the exact planner asked once per draw and ratio (a new utility table is a
new problem, so its front is built afresh), timed on a subset of the draws and scaled to
1,000. Both must give identical plans on that subset.
"""

from __future__ import annotations

import sys
import time

import numpy as np

from planner.catalogue import load_catalogue
from planner.common.method import DEFAULT_RATIOS
from planner.generator import build_problem, exact, solve
from planner.generator.draws import enumerate_sequences
from planner.generator.problem import Candidate, Problem, compile_problem
from planner.timings import load_timings
from planner.utilities import TABLE2_PATH, load_utilities

DRAWS = 1000
BASELINE_DRAWS = 40
TARGET_S = 10.0
#: Posterior-like spread of the draws around Table II (sd of a clip mean from ~5 raters).
SPREAD = 0.4


def with_utilities(problem: Problem, columns: tuple[tuple[str, int], ...],
                   row: np.ndarray) -> Problem:
    """Return `problem` with every offered option's utility taken from one draw."""
    value = dict(zip(columns, row.tolist(), strict=True))
    cands = tuple(Candidate(c.name, c.stage, c.hold_in, c.hold_out, c.durations,
                            tuple(None if u is None else value[(c.name, k + 1)]
                                  for k, u in enumerate(c.utilities)))
                  for c in problem.candidates)
    return Problem(cands, problem.transitions, problem.initial_hold, problem.charge_transitions)


def main() -> int:
    """Print both timings, the speed-up, the target and whether the plans agree."""
    catalogue = load_catalogue()
    timings = load_timings()
    table = load_utilities(TABLE2_PATH, catalogue)
    default_s = timings.default_duration(catalogue.default_sequence)
    limits = [r * default_s for r in DEFAULT_RATIOS]
    rng = np.random.default_rng(0)
    compile_problem.cache_clear()
    fast_s, base_s, mismatches, rows = 0.0, 0.0, 0, []
    for prop in table.properties:
        problem = build_problem(prop, catalogue, timings, table)
        start = time.process_time()
        sequences = enumerate_sequences(problem, max(limits))
        point = sequences.point(table.elements(prop))
        draws = point + rng.normal(0.0, SPREAD, (DRAWS, len(point)))
        best = sequences.best(draws, limits)
        spent = time.process_time() - start
        fast_s += spent
        start = time.process_time()
        for k in range(BASELINE_DRAWS):
            edited = with_utilities(problem, sequences.columns, draws[k])
            exact.clear_cache()
            for j, limit in enumerate(limits):
                found = solve(edited, limit, "exact")
                mismatches += found is None or found.steps != sequences.steps[best[k, j]]
        base = (time.process_time() - start) * DRAWS / BASELINE_DRAWS
        base_s += base
        rows.append((prop, len(sequences.steps), spent, base))
    print(f"{len(table.properties)} properties x {len(limits)} ratios under {DRAWS} draws "
          f"(Table II + N(0, {SPREAD}^2) per option); CPU seconds")
    print(f"{'property':<9} {'sequences':>9} {'draws s':>9} {'exact/draw s':>13}")
    for prop, n, spent, base in rows:
        print(f"{prop:<9} {n:>9d} {spent:>9.3f} {base:>13.2f}")
    print(f"\nall 40 plans x {DRAWS} draws: draw planner {fast_s:.3f} s; exact once per draw "
          f"and ratio {base_s:.1f} s (timed on {BASELINE_DRAWS} draws, scaled); "
          f"{base_s / fast_s:.0f}x faster")
    print(f"target <= {TARGET_S:g} s: {'met' if fast_s <= TARGET_S else 'MISSED'}; "
          f"identical plans on the timed draws: "
          f"{'yes' if not mismatches else f'NO ({mismatches} differ)'}")
    return 1 if mismatches else 0


if __name__ == "__main__":
    sys.exit(main())
