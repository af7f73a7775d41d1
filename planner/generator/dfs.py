"""The published generator: depth-first enumeration of every ordered sequence that fits."""

from __future__ import annotations

from planner.generator.problem import Compiled, Solution, is_set_stage

_Key = tuple[int, int, int, tuple[str, ...], tuple[int, ...]]


def solve(cp: Compiled, limit: int) -> Solution | None:
    """Return the best sequence with duration <= `limit` units, or None if none fits."""
    best: list[_Key] = []
    last = len(cp.stages)

    def visit(stage: int, used: int, hold: str, u: int, d: int,
              names: tuple[str, ...], reps: tuple[int, ...]) -> None:
        if stage == last:
            key = (-u, d, len(names), names, reps)
            if not best or key < best[0]:
                best[:] = [key]
            return
        repeatable_stage = is_set_stage(stage)
        if repeatable_stage:
            visit(stage + 1, 0, hold, u, d, names, reps)
        links = cp.connect[hold]
        for i in cp.stages[stage]:
            bit = 1 << i
            link = links[i]
            if used & bit or link is None:
                continue
            for opt in cp.options[i]:
                nd = d + link.cost + opt.duration
                # Durations are positive, so nothing below an over-long prefix can fit.
                if nd > limit:
                    continue
                visit(stage if repeatable_stage else stage + 1, used | bit, link.after,
                      u + opt.utility, nd, (*names, cp.names[i]), (*reps, opt.repetitions))

    visit(0, 0, cp.initial_hold, 0, 0, (), ())
    if not best:
        return None
    neg_u, d, _, names, reps = best[0]
    return Solution(tuple(zip(names, reps, strict=True)), -neg_u, d)
