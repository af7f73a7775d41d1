"""The published generator: depth-first enumeration of every ordered sequence that fits."""

from __future__ import annotations

from collections.abc import Callable

from planner.generator.problem import Compiled, Option, Solution, is_set_stage

#: One key element of a sequence: its candidate index and the option (repetitions) taken.
Step = tuple[int, Option]
#: Ties of utility go to the shorter duration, then fewer elements, then names, repetitions.
TieBreak = tuple[int, int, tuple[str, ...], tuple[int, ...]]


def each_fit(cp: Compiled, limit: int,
             take: Callable[[int, int, tuple[Step, ...]], None]) -> None:
    """Call `take(utility, duration, steps)` for each ordered executable sequence in `limit`."""
    last = len(cp.stages)

    def visit(stage: int, used: int, hold: str, u: int, d: int,
              steps: tuple[Step, ...]) -> None:
        if stage == last:
            take(u, d, steps)
            return
        set_stage = is_set_stage(stage)
        if set_stage:
            visit(stage + 1, 0, hold, u, d, steps)
        links = cp.connect[hold]
        for i in cp.stages[stage]:
            link = links[i]
            if used & (1 << i) or link is None:
                continue
            for opt in cp.options[i]:
                nd = d + link.cost + opt.duration
                # Durations are positive, so nothing below an over-long prefix can fit.
                if nd > limit:
                    continue
                visit(stage if set_stage else stage + 1, used | (1 << i), link.after,
                      u + opt.utility, nd, (*steps, (i, opt)))

    visit(0, 0, cp.initial_hold, 0, 0, ())


def tie_break(cp: Compiled, d: int, steps: tuple[Step, ...]) -> TieBreak:
    """Return the planner's order after utility: duration, length, names, repetitions."""
    names = cp.names
    return (d, len(steps), tuple([names[i] for i, _ in steps]),
            tuple([o.repetitions for _, o in steps]))


def solve(cp: Compiled, limit: int) -> Solution | None:
    """Return the best sequence with duration <= `limit` units, or None if none fits."""
    best: list[tuple[int, int, tuple[Step, ...]]] = []

    def take(u: int, d: int, steps: tuple[Step, ...]) -> None:
        if not best:
            best.append((u, d, steps))
            return
        bu, bd, bsteps = best[0]
        if u > bu or (u == bu and tie_break(cp, d, steps) < tie_break(cp, bd, bsteps)):
            best[0] = (u, d, steps)

    each_fit(cp, limit, take)
    if not best:
        return None
    u, d, steps = best[0]
    return Solution(tuple((cp.names[i], o.repetitions) for i, o in steps), u, d)
