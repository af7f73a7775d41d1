"""Exact planning from the Pareto front of (duration, utility) over all sequences.

Stage by stage, labels (duration, -utility, length, names, repetitions) are kept per hold
state; inside a set stage also per subset of used candidates, since order only matters
through holds.  A label is dropped when another with the same future (same hold, same
subset) is no longer and at least as good in the tie-break order, so the front keeps every
sequence that can be optimal for some time limit.  The front does not depend on the
limit, so it is built once per problem and a query is a binary search.
"""

from __future__ import annotations

import bisect
from collections import defaultdict
from functools import lru_cache

from planner.catalogue import SAME
from planner.generator.problem import Compiled, Problem, Solution, compile_problem, is_set_stage

Label = tuple[int, int, int, tuple[str, ...], tuple[int, ...]]
Layer = dict[str, list[Label]]


def prune(labels: list[Label]) -> list[Label]:
    """Keep labels no other label beats: sorted by duration, strictly rising utility."""
    labels.sort()
    kept: list[Label] = []
    for lab in labels:
        if not kept or lab[1] < kept[-1][1]:
            kept.append(lab)
    return kept


def _extend(cp: Compiled, i: int, hold: str, lab: Label) -> tuple[str, list[Label]] | None:
    """Return the hold after candidate `i` and the labels for each of its options."""
    link = cp.connect[hold][i]
    if link is None:
        return None
    cost, start = link
    after = start if cp.leave[i] == SAME else cp.leave[i]
    d, neg_u, n, names, reps = lab
    name = cp.names[i]
    return after, [(d + cost + o.duration, neg_u - o.utility, n + 1, (*names, name),
                    (*reps, o.repetitions)) for o in cp.options[i]]


def _one_stage(cp: Compiled, stage: tuple[int, ...], layer: Layer) -> Layer:
    """Append exactly one candidate of the stage to every label."""
    out: defaultdict[str, list[Label]] = defaultdict(list)
    for hold, labels in layer.items():
        for i in stage:
            for lab in labels:
                ext = _extend(cp, i, hold, lab)
                if ext is None:
                    break
                out[ext[0]].extend(ext[1])
    return {h: prune(labs) for h, labs in out.items()}


def _uniform_stage(cp: Compiled, stage: tuple[int, ...], layer: Layer) -> Layer:
    """Append any subset of a stage whose candidates share hold_in and keep the hold.

    Order cannot matter here: the first candidate (if the entry hold is not accepted)
    triggers the same cheapest transition whichever it is, and the rest run in that hold.
    So a 0/1 knapsack over the candidates in name order (the tie-break's best order) is
    exact, instead of a walk over all subsets.
    """
    ordered = sorted(stage, key=lambda i: cp.names[i])
    out: defaultdict[str, list[Label]] = defaultdict(list)
    for hold, labels in layer.items():
        out[hold].extend(labels)
        link = cp.connect[hold][ordered[0]]
        if link is None:
            continue
        cost, start = link
        # Shift by the transition once; it is paid only if some candidate follows.
        base = [(lab[0] + cost, lab[1], lab[2], lab[3], lab[4]) for lab in labels]
        chosen: list[Label] = []
        for i in ordered:
            grown: list[Label] = []
            for lab in (*base, *chosen):
                d, neg_u, n, names, reps = lab
                grown.extend((d + o.duration, neg_u - o.utility, n + 1, (*names, cp.names[i]),
                              (*reps, o.repetitions)) for o in cp.options[i])
            chosen = prune(chosen + grown)
        out[start].extend(chosen)
    return {h: prune(labs) for h, labs in out.items()}


def _set_stage(cp: Compiled, stage: tuple[int, ...], layer: Layer) -> Layer:
    """Append any ordered subset of the stage's candidates to every label."""
    if stage and all(cp.keeps_hold(i) and cp.accepts[i] == cp.accepts[stage[0]]
                     for i in stage):
        return _uniform_stage(cp, stage, layer)
    result: defaultdict[str, list[Label]] = defaultdict(list)
    frontier: dict[tuple[str, int], list[Label]] = {(h, 0): labs for h, labs in layer.items()}
    while frontier:
        nxt: defaultdict[tuple[str, int], list[Label]] = defaultdict(list)
        for (hold, used), labels in frontier.items():
            result[hold].extend(labels)
            for i in stage:
                bit = 1 << i
                if used & bit:
                    continue
                for lab in labels:
                    ext = _extend(cp, i, hold, lab)
                    if ext is None:
                        break
                    nxt[(ext[0], used | bit)].extend(ext[1])
        frontier = {k: prune(v) for k, v in nxt.items()}
    return {h: prune(labs) for h, labs in result.items()}


def build_front(cp: Compiled) -> list[Label]:
    """Return the Pareto front of complete executable sequences, shortest first."""
    layer: Layer = {cp.initial_hold: [(0, 0, 0, (), ())]}
    for index, stage in enumerate(cp.stages):
        step = _set_stage if is_set_stage(index) else _one_stage
        layer = step(cp, stage, layer)
    return prune([lab for labs in layer.values() for lab in labs])


@lru_cache(maxsize=256)
def front(problem: Problem) -> tuple[tuple[int, ...], tuple[Label, ...]]:
    """Return (durations, labels) of the problem's front, cached per problem."""
    labels = build_front(compile_problem(problem))
    return tuple(lab[0] for lab in labels), tuple(labels)


def solve(problem: Problem, limit: int) -> Solution | None:
    """Return the best sequence with duration <= `limit` units, or None if none fits."""
    durations, labels = front(problem)
    at = bisect.bisect_right(durations, limit)
    if at == 0:
        return None
    d, neg_u, _, names, reps = labels[at - 1]
    return Solution(tuple(zip(names, reps, strict=True)), -neg_u, d)


def shortest(problem: Problem) -> int | None:
    """Return the duration in units of the shortest executable sequence, if any."""
    durations, _ = front(problem)
    return durations[0] if durations else None
