"""Exact planning from the Pareto front of (duration, utility) over all sequences that fit.

Stage by stage, labels (duration, -utility, length, names, repetitions) are kept per hold
state.  A label is dropped when another with the same future is no longer and at least as
good in the tie-break order, or when it is already longer than the bound (durations are
positive, so it can only grow).  Within a set stage, candidates with the same hold_in and
hold_out behave identically wherever they stand, so swapping two of them changes neither
duration nor utility, and putting them in name order is best for the tie-break.  Hence
only sequences whose candidates of each such class come in name order are searched: the
state is the hold plus, per class, how far through its name-ordered list the sequence has
got.  With one class this is a 0/1 knapsack; with all-distinct classes, a walk over
subsets.  The front for a bound answers every limit up to it by binary search, so it is
cached per problem and rebuilt only for a larger limit.
"""

from __future__ import annotations

import bisect
import itertools
import threading
from collections import OrderedDict, defaultdict
from collections.abc import Callable
from typing import Any

from planner.generator.problem import (
    Compiled,
    Option,
    Problem,
    Solution,
    compile_problem,
    is_set_stage,
)

#: A path as nested pairs ((((), a), b), c): equal-length paths compare like flat tuples,
#: and growing one costs a pair instead of a copy.
Chain = tuple[Any, ...]
Label = tuple[int, int, int, Chain, Chain]
Layer = dict[str, list[Label]]
Prune = Callable[[list[Label]], list[Label]]
#: Problems whose fronts are kept; a plan --all touches one per property.
CACHE_SIZE = 256
_fronts: OrderedDict[Problem, tuple[float, tuple[int, ...], tuple[Label, ...]]] = OrderedDict()
_lock = threading.Lock()


def prune(labels: list[Label]) -> list[Label]:
    """Keep labels no other label beats: sorted by duration, strictly rising utility."""
    labels.sort()
    kept: list[Label] = []
    for lab in labels:
        if not kept or lab[1] < kept[-1][1]:
            kept.append(lab)
    return kept


def shortest_only(labels: list[Label]) -> list[Label]:
    """Keep only the shortest label (for finding the shortest executable sequence)."""
    return [min(labels)] if labels else []


def flatten(chain: Chain) -> tuple[Any, ...]:
    """Return the items of a nested-pair chain in order."""
    items = []
    while chain:
        chain, item = chain
        items.append(item)
    return tuple(reversed(items))


def _completion(cp: Compiled) -> list[dict[str, float]]:
    """Return, per stage, a lower bound on the time still needed from each hold.

    Entry s bounds what a label needs once it has chosen within stage s: for a one-of
    stage that is the rest after it, for a set stage it may still add more of that stage.
    Use-once is ignored, so these are bounds, not exact times.
    """
    holds = list(cp.connect)
    inf = float("inf")
    after_stage = dict.fromkeys(holds, 0.0)
    out: list[dict[str, float]] = [{} for _ in cp.stages]
    fastest = [min((o.duration for o in opts), default=inf) for opts in cp.options]
    for index in range(len(cp.stages) - 1, -1, -1):
        stage = cp.stages[index]

        def through(h: str, table: dict[str, float], i: int) -> float:
            link = cp.connect[h][i]
            if link is None or fastest[i] == inf:
                return inf
            return link.cost + fastest[i] + table.get(link.after, inf)

        if is_set_stage(index):
            table = dict(after_stage)
            # Positive durations: a few relaxation rounds over the holds settle the bound.
            for _ in range(len(holds)):
                new = {h: min([table[h], *(through(h, table, i) for i in stage)])
                       for h in holds}
                if new == table:
                    break
                table = new
            out[index] = table
            after_stage = table
        else:
            out[index] = after_stage
            after_stage = {h: min([inf, *(through(h, after_stage, i) for i in stage)])
                           for h in holds}
    return out


def useful_options(options: tuple[Option, ...]) -> tuple[Option, ...]:
    """Drop repetition counts another count of the same element beats.

    Swapping a count for one no longer and at least as useful (fewer repetitions on a
    tie) leaves holds alone and never loses in the tie-break order, so a best sequence
    never needs the beaten count.
    """
    ordered = sorted(options, key=lambda o: (o.duration, -o.utility, o.repetitions))
    kept: list[Option] = []
    for o in ordered:
        if not kept or o.utility > kept[-1].utility:
            kept.append(o)
    return tuple(kept)


class _Builder:
    """Build the front of one compiled problem under a duration bound."""

    def __init__(self, cp: Compiled, bound: float, keep: Prune) -> None:
        self.cp, self.limit, self.keep = cp, bound, keep
        self.completion = _completion(cp)
        self.need: dict[str, float] = {}
        self.options = tuple(useful_options(opts) for opts in cp.options)

    def extend(self, i: int, hold: str, labels: list[Label],
               optional: bool = False) -> tuple[str, list[Label]] | None:
        """Return the hold after candidate `i` and the labels for its options that fit.

        `labels` must be sorted by duration, as `keep` leaves them.  With `optional` (a
        set stage, where skipping the candidate keeps each label as it is) an option that
        leaves the hold alone and adds no utility is dropped: the skipped label beats it.
        """
        cp = self.cp
        link = cp.connect[hold][i]
        if link is None:
            return None
        cost, after = link.cost, link.after
        need = self.need.get(after, float("inf"))
        out: list[Label] = []
        if need == float("inf"):
            # No completion exists from this hold, so nothing built here could finish.
            return after, out
        name, room = cp.names[i], self.limit - need
        append = out.append
        pointless = optional and cost == 0 and after == hold
        for o in self.options[i]:
            step, gain, reps_k = cost + o.duration, o.utility, o.repetitions
            if pointless and gain <= 0:
                continue
            cap = room - step
            for d, neg_u, n, names, reps in labels:
                if d > cap:
                    break
                append((d + step, neg_u - gain, n + 1, (names, name), (reps, reps_k)))
        return after, out

    def one_stage(self, stage: tuple[int, ...], layer: Layer, last: bool = False) -> Layer:
        """Append exactly one candidate of the stage to every label.

        From one hold, an option (time it adds, utility, name, repetitions) that another
        one leaving the same hold beats can never be part of a best sequence, so only the
        unbeaten ones are appended.  After the last stage the hold no longer matters.
        """
        cp = self.cp
        inf = float("inf")
        out: defaultdict[str, list[Label]] = defaultdict(list)
        for hold, labels in layer.items():
            moves: defaultdict[str, list[tuple[int, int, str, int, str]]] = defaultdict(list)
            for i in stage:
                link = cp.connect[hold][i]
                if link is None:
                    continue
                after = link.after
                if self.need.get(after, inf) == inf:
                    continue
                moves["" if last else after].extend(
                    (link.cost + o.duration, -o.utility, cp.names[i], o.repetitions, after)
                    for o in self.options[i])
            for group, found in moves.items():
                found.sort()
                best = inf
                target = out[group]
                append = target.append
                for step, loss, name, reps_k, after in found:
                    if loss >= best:
                        continue
                    best = loss
                    cap = self.limit - self.need[after] - step
                    for d, neg_u, n, names, reps in labels:
                        if d > cap:
                            break
                        append((d + step, neg_u + loss, n + 1, (names, name),
                                (reps, reps_k)))
        return {h: kept for h, labs in out.items() if (kept := self.keep(labs))}

    def set_stage(self, stage: tuple[int, ...], layer: Layer) -> Layer:
        """Append any ordered subset of the stage, searching name order within each class."""
        cp = self.cp
        groups: defaultdict[tuple[frozenset[str], str], list[int]] = defaultdict(list)
        for i in stage:
            groups[(cp.accepts[i], cp.leave[i])].append(i)
        classes = [sorted(g, key=lambda i: cp.names[i]) for g in groups.values()]
        if not classes or not layer:
            return layer
        states: defaultdict[tuple[int, ...], defaultdict[str, list[Label]]] = \
            defaultdict(lambda: defaultdict(list))
        states[(0,) * len(classes)].update(layer)
        # Lexicographic order visits every state after all states it is reached from.
        for at in itertools.product(*(range(len(c) + 1) for c in classes)):
            here = states.pop(at, None)
            if here is None:
                continue
            if all(p == len(c) for p, c in zip(at, classes, strict=True)):
                return {h: kept for h, labs in here.items() if (kept := self.keep(labs))}
            for hold, labs in here.items():
                labels = self.keep(labs)
                for k, members in enumerate(classes):
                    if at[k] == len(members):
                        continue
                    nxt = states[(*at[:k], at[k] + 1, *at[k + 1:])]
                    # Skipping the class's next candidate keeps every label as it is.
                    nxt[hold].extend(labels)
                    ext = self.extend(members[at[k]], hold, labels, optional=True)
                    if ext is not None:
                        nxt[ext[0]].extend(ext[1])
        # Only an empty layer never reaches the last state: nothing is executable.
        return {}

    def front(self) -> list[Label]:
        """Return the front of complete executable sequences, shortest first."""
        cp = self.cp
        layer: Layer = {cp.initial_hold: [(0, 0, 0, (), ())]}
        for index, stage in enumerate(cp.stages):
            # A prefix must leave time for what any completion from its hold needs.
            self.need = self.completion[index]
            if is_set_stage(index):
                layer = self.set_stage(stage, layer)
            else:
                layer = self.one_stage(stage, layer, last=index == len(cp.stages) - 1)
        return self.keep([lab for labs in layer.values() for lab in labs])


def build_front(cp: Compiled, bound: float = float("inf"), keep: Prune = prune) -> list[Label]:
    """Return the Pareto front of executable sequences no longer than `bound` units."""
    return _Builder(cp, bound, keep).front()


def front(problem: Problem, limit: int) -> tuple[tuple[int, ...], tuple[Label, ...]]:
    """Return (durations, labels) of a front valid up to `limit`, cached per problem."""
    with _lock:
        cached = _fronts.get(problem)
        if cached is not None and cached[0] >= limit:
            _fronts.move_to_end(problem)
            return cached[1], cached[2]
    labels = tuple(build_front(compile_problem(problem), limit))
    durations = tuple(lab[0] for lab in labels)
    with _lock:
        # A concurrent query may have built a front for a larger limit meanwhile.
        if problem not in _fronts or _fronts[problem][0] < limit:
            _fronts[problem] = (limit, durations, labels)
        _fronts.move_to_end(problem)
        while len(_fronts) > CACHE_SIZE:
            _fronts.popitem(last=False)
    return durations, labels


def clear_cache() -> None:
    """Forget every cached front (the benchmark times cold queries with it)."""
    with _lock:
        _fronts.clear()


def solve(problem: Problem, limit: int) -> Solution | None:
    """Return the best sequence with duration <= `limit` units, or None if none fits."""
    durations, labels = front(problem, limit)
    at = bisect.bisect_right(durations, limit)
    if at == 0:
        return None
    d, neg_u, _, names, reps = labels[at - 1]
    return Solution(tuple(zip(flatten(names), flatten(reps), strict=True)), -neg_u, d)


def shortest(problem: Problem) -> int | None:
    """Return the duration in units of the shortest executable sequence, if any."""
    labels = build_front(compile_problem(problem), keep=shortest_only)
    return labels[0][0] if labels else None
