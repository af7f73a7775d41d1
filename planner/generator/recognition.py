"""Branch and bound for the sequence a recognition model predicts is recognised best.

The objective is the probability P that the viewer chooses the target (for a category, any
member G) under the model's softmax. P = 1 / (1 + F) with

    F = sum over rivals q not in G of 1 / (sum over g in G of exp(L_g - L_q)),

where L is bias plus summed evidence, so the search minimises F. F depends only on the
pair gaps L_g - L_q, and falls whenever any gap grows. Each option (a candidate at one
repetition count) adds a fixed vector of gap changes; gaps are integers in units of 1e-9
so that equal multisets of options give bit-equal F whatever the order of summation.

Bound: from a node, a completion can grow gap (g, q) by at most the sum over the stages
still open of the most any one candidate of a one-of stage adds, plus what the set stages
may still add: the sum of their remaining candidates' positive gains, and no more than the
best gain per second of any of those options times the seconds left once the one-of
stages' shortest options are paid for (a fractional knapsack bound). Putting these maxima
into F gives a value no completion beats, so a node whose bound exceeds the best F found
is cut. Ties are broken as the utility planner breaks them (shorter, fewer elements, names
in order, repetitions), so a node is also cut when its bound only equals the best F but
it is already longer than the best sequence.

Like the exact utility planner, within a set stage candidates with the same hold_in and
hold_out are taken in name order only (swapping two changes neither F nor duration, and
name order wins the tie-break); an option that leaves the hold alone at no regrasp cost
and grows no gap is never added (skipping it is shorter and no worse); and a repetition
count is dropped when another count of the same candidate is no longer and grows every
gap at least as much.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass

from planner.generator.exact import _completion
from planner.generator.problem import SCALE, Compiled, Problem, compile_problem, is_set_stage

#: Evidence per candidate name and repetition count, as integer logits per property.
Evidence = dict[tuple[str, int], tuple[int, ...]]
#: A node to expand: bound, order, stage, hold, duration, gaps, logits, names, repetitions
#: and, inside a set stage, how far through each class it is.
Child = tuple[float, int, int, str, int, tuple[int, ...], tuple[int, ...], tuple[str, ...],
              tuple[int, ...], "tuple[int, ...] | None"]


@dataclass(frozen=True)
class Found:
    """The best sequence: its steps, F, duration in units, and its logits per property."""

    steps: tuple[tuple[str, int], ...]
    f: float
    duration: int
    logits: tuple[int, ...]


def objective(logits: Sequence[int], members: Sequence[int], rivals: Sequence[int]) -> float:
    """Return F = 1/P - 1 for integer logits (units of 1e-9), members and rivals by index."""
    total = 0.0
    for q in rivals:
        lq = logits[q]
        total += 1.0 / math.fsum(math.exp((logits[g] - lq) / SCALE) for g in members)
    return total


def _bound(gaps: Sequence[int], members: int, rivals: int) -> float:
    """Return F for pair gaps laid out rival-major (gap[q * members + g])."""
    total = 0.0
    for q in range(rivals):
        row = gaps[q * members:(q + 1) * members]
        total += 1.0 / math.fsum(math.exp(v / SCALE) for v in row)
    return total


class _Search:
    """One branch-and-bound query over a compiled problem."""

    def __init__(self, cp: Compiled, limit: int, evidence: Evidence, bias: Sequence[int],
                 members: Sequence[int], rivals: Sequence[int]) -> None:
        self.cp, self.limit = cp, limit
        self.members, self.rivals = tuple(members), tuple(rivals)
        self.m, self.r = len(self.members), len(self.rivals)
        pairs = [(g, q) for q in self.rivals for g in self.members]
        self.npairs = len(pairs)
        zero = (0,) * len(bias)
        # Per candidate: (repetitions, duration, logits, gains) for each kept option.
        self.options: list[list[tuple[int, int, tuple[int, ...], tuple[int, ...]]]] = []
        for i, opts in enumerate(cp.options):
            raw = []
            for o in opts:
                vec = evidence.get((cp.names[i], o.repetitions), zero)
                gains = tuple(vec[g] - vec[q] for g, q in pairs)
                raw.append((o.repetitions, o.duration, vec, gains))
            self.options.append(_undominated(raw))
        self.completion = _completion(cp)
        self.gaps0 = tuple(bias[g] - bias[q] for g, q in pairs)
        self.logits0 = tuple(bias)
        self._prepare_bounds()
        self.best: tuple[float, int, int, tuple[str, ...], tuple[int, ...]] | None = None
        self.best_logits: tuple[int, ...] = ()

    def _prepare_bounds(self) -> None:
        """Precompute per stage the gap growth later stages and each class can give."""
        cp, n = self.cp, self.npairs
        stages = cp.stages
        # Set stages: classes of candidates with equal hold behaviour, in name order.
        self.classes: list[list[list[int]]] = []
        self.class_suffix: list[list[list[tuple[int, ...]]]] = []
        self.rate: list[tuple[float, ...]] = []
        for index, stage in enumerate(stages):
            if not is_set_stage(index):
                self.classes.append([])
                self.class_suffix.append([])
                continue
            groups: defaultdict[tuple[frozenset[str], str], list[int]] = defaultdict(list)
            for i in stage:
                if self.options[i]:
                    groups[(cp.accepts[i], cp.leave[i])].append(i)
            classes = [sorted(g, key=lambda i: cp.names[i]) for g in groups.values()]
            self.classes.append(classes)
            suffixes = []
            for members in classes:
                acc = [(0,) * n]
                for i in reversed(members):
                    best = tuple(max([0, *(o[3][k] for o in self.options[i])])
                                 for k in range(n))
                    acc.append(tuple(a + b for a, b in zip(acc[-1], best, strict=True)))
                suffixes.append(list(reversed(acc)))
            self.class_suffix.append(suffixes)
        # From stage s on (s included): best gain per unit of time of any set option,
        # the most the one-of stages add, and their shortest total duration.
        inf = float("inf")
        self.later_oneof: list[tuple[int, ...]] = [(0,) * n] * (len(stages) + 1)
        self.later_min: list[int] = [0] * (len(stages) + 1)
        self.later_set: list[tuple[int, ...]] = [(0,) * n] * (len(stages) + 1)
        rates: list[tuple[float, ...]] = [(0.0,) * n] * (len(stages) + 1)
        for index in range(len(stages) - 1, -1, -1):
            live = [i for i in stages[index] if self.options[i]]
            if is_set_stage(index):
                total = tuple(sum(s[0][k] for s in self.class_suffix[index]) for k in range(n))
                rate = tuple(max([0.0, *(o[3][k] / o[1] for i in live
                                         for o in self.options[i] if o[1] > 0)])
                             for k in range(n))
                self.later_set[index] = tuple(
                    a + b for a, b in zip(self.later_set[index + 1], total, strict=True))
                rates[index] = tuple(max(a, b) for a, b in
                                     zip(rates[index + 1], rate, strict=True))
                self.later_oneof[index] = self.later_oneof[index + 1]
                self.later_min[index] = self.later_min[index + 1]
            else:
                most = tuple(max([-(10 ** 30), *(o[3][k] for i in live
                                                 for o in self.options[i])])
                             for k in range(n))
                shortest = min([inf, *(o[1] for i in live for o in self.options[i])])
                self.later_oneof[index] = tuple(
                    a + b for a, b in zip(self.later_oneof[index + 1], most, strict=True))
                self.later_min[index] = (self.later_min[index + 1] + int(shortest)
                                         if shortest < inf else 10 ** 30)
                self.later_set[index] = self.later_set[index + 1]
                rates[index] = rates[index + 1]
        self.rates = rates

    def lower(self, gaps: tuple[int, ...], stage: int, set_extra: tuple[int, ...] | None,
              d: int) -> float:
        """Return a value of F no completion of this node beats.

        `set_extra` is what the current set stage may still add (None at a one-of stage);
        `stage` is the first stage not yet closed.
        """
        n = self.npairs
        room = self.limit - d - self.later_min[stage]
        if room < 0:
            return float("inf")
        oneof = self.later_oneof[stage]
        later = self.later_set[stage + 1] if set_extra is not None else self.later_set[stage]
        rate = self.rates[stage]
        grown = []
        for k in range(n):
            set_gain = later[k] + (set_extra[k] if set_extra is not None else 0)
            if set_gain > 0:
                cap = rate[k] * room
                if cap < set_gain:
                    set_gain = math.floor(cap) + 1
            grown.append(gaps[k] + oneof[k] + set_gain)
        return _bound(grown, self.m, self.r)

    def offer(self, f: float, d: int, names: tuple[str, ...], reps: tuple[int, ...],
              logits: tuple[int, ...]) -> None:
        """Keep a complete sequence if it beats the best in the tie-break order."""
        key = (f, d, len(names), names, reps)
        if self.best is None or key < self.best:
            self.best, self.best_logits = key, logits

    def cut(self, bound: float, d: int, need: float) -> bool:
        """Return whether no completion of a node with this bound can beat the best."""
        if self.best is None:
            return False
        best_f, best_d = self.best[0], self.best[1]
        return bound > best_f or (bound == best_f and d + need > best_d)

    def run(self) -> Found | None:
        """Search every executable sequence that fits, cutting by the bound."""
        self.visit(0, self.cp.initial_hold, 0, self.gaps0, self.logits0, (), (), None)
        if self.best is None:
            return None
        f, d, _, names, reps = self.best
        return Found(tuple(zip(names, reps, strict=True)), f, d, self.best_logits)

    def visit(self, stage: int, hold: str, d: int, gaps: tuple[int, ...],
              logits: tuple[int, ...], names: tuple[str, ...], reps: tuple[int, ...],
              pos: tuple[int, ...] | None) -> None:
        """Expand one node: at a set stage `pos` says how far through each class it is."""
        cp = self.cp
        if stage == len(cp.stages):
            self.offer(_bound(gaps, self.m, self.r), d, names, reps, logits)
            return
        setstage = is_set_stage(stage)
        if setstage and pos is None:
            pos = (0,) * len(self.classes[stage])
        children: list[Child] = []
        link_row = cp.connect[hold]
        if setstage:
            assert pos is not None
            # Closing the stage here: the next stage starts from this hold.
            children.append((self.lower(gaps, stage + 1, None, d), 0, stage + 1, hold, d,
                             gaps, logits, names, reps, None))
            here = self.completion[stage]
            for c, members in enumerate(self.classes[stage]):
                for j in range(pos[c], len(members)):
                    i = members[j]
                    link = link_row[i]
                    if link is None:
                        continue
                    free = link.cost == 0 and link.after == hold
                    npos = (*pos[:c], j + 1, *pos[c + 1:])
                    extra = tuple(sum(self.class_suffix[stage][k][npos[k]][p]
                                      for k in range(len(npos)))
                                  for p in range(self.npairs))
                    need = here.get(link.after, float("inf"))
                    for r, dur, vec, gain in self.options[i]:
                        if free and max(gain, default=0) <= 0:
                            continue
                        nd = d + link.cost + dur
                        if nd + need > self.limit:
                            continue
                        ngaps = tuple(a + b for a, b in zip(gaps, gain, strict=True))
                        bound = self.lower(ngaps, stage, extra, nd)
                        children.append((bound, 1, stage, link.after, nd, ngaps,
                                         tuple(a + b for a, b in zip(logits, vec, strict=True)),
                                         (*names, cp.names[i]), (*reps, r), npos))
        else:
            after_need = self.completion[stage]
            for i in cp.stages[stage]:
                link = link_row[i]
                if link is None:
                    continue
                need = after_need.get(link.after, float("inf"))
                for r, dur, vec, gain in self.options[i]:
                    nd = d + link.cost + dur
                    if nd + need > self.limit:
                        continue
                    ngaps = tuple(a + b for a, b in zip(gaps, gain, strict=True))
                    bound = self.lower(ngaps, stage + 1, None, nd)
                    children.append((bound, 1, stage + 1, link.after, nd, ngaps,
                                     tuple(a + b for a, b in zip(logits, vec, strict=True)),
                                     (*names, cp.names[i]), (*reps, r), None))
        # Most promising first, so a good sequence is found early and cuts the rest.
        children.sort(key=lambda ch: (ch[0], ch[4]))
        for bound, _, nstage, nhold, nd, ngaps, nlogits, nnames, nreps, cpos in children:
            need = self._need(nstage, nhold, cpos is not None)
            if self.cut(bound, nd, need):
                continue
            self.visit(nstage, nhold, nd, ngaps, nlogits, nnames, nreps, cpos)

    def _need(self, stage: int, hold: str, in_set: bool) -> float:
        """Return a lower bound on the time a node still needs."""
        if stage == len(self.cp.stages):
            return 0
        table = self.completion[stage] if in_set else (
            self.completion[stage - 1] if stage > 0 else self.completion[0])
        return table.get(hold, float("inf"))


def _undominated(options: list[tuple[int, int, tuple[int, ...], tuple[int, ...]]],
                 ) -> list[tuple[int, int, tuple[int, ...], tuple[int, ...]]]:
    """Drop repetition counts another count of the same candidate beats.

    Count j beats count k when it is no longer, grows every gap at least as much, and is
    shorter or has fewer repetitions: swapping k for j then never loses in the tie-break.
    """
    kept = []
    for k in options:
        beaten = any(
            j is not k and j[1] <= k[1] and (j[1] < k[1] or j[0] < k[0])
            and all(a >= b for a, b in zip(j[3], k[3], strict=True))
            for j in options)
        if not beaten:
            kept.append(k)
    return kept


def solve(problem: Problem, limit: int, evidence: Evidence, bias: Sequence[int],
          members: Sequence[int], rivals: Sequence[int]) -> Found | None:
    """Return the sequence fitting `limit` units with the least F (highest P), or None."""
    cp = compile_problem(problem)
    if not rivals:
        # Every property is a member: P is 1 for every sequence, so the shortest wins.
        rivals = ()
    return _Search(cp, limit, evidence, bias, members, rivals).run()


def brute_force(problem: Problem, limit: int, evidence: Evidence, bias: Sequence[int],
                members: Sequence[int], rivals: Sequence[int]) -> Found | None:
    """Return the same answer as `solve` by scoring every ordered sequence that fits."""
    cp = compile_problem(problem)
    pairs = [(g, q) for q in rivals for g in members]
    zero = (0,) * len(bias)
    best: list[tuple[float, int, int, tuple[str, ...], tuple[int, ...], tuple[int, ...]]] = []
    last = len(cp.stages)

    def visit(stage: int, used: int, hold: str, d: int, logits: tuple[int, ...],
              names: tuple[str, ...], reps: tuple[int, ...]) -> None:
        if stage == last:
            gaps = [logits[g] - logits[q] for g, q in pairs]
            key = (_bound(gaps, len(members), len(rivals)), d, len(names), names, reps, logits)
            if not best or key < best[0]:
                best[:] = [key]
            return
        setstage = is_set_stage(stage)
        if setstage:
            visit(stage + 1, 0, hold, d, logits, names, reps)
        for i in cp.stages[stage]:
            link = cp.connect[hold][i]
            if used & (1 << i) or link is None:
                continue
            for o in cp.options[i]:
                nd = d + link.cost + o.duration
                if nd > limit:
                    continue
                vec = evidence.get((cp.names[i], o.repetitions), zero)
                visit(stage if setstage else stage + 1, used | (1 << i), link.after, nd,
                      tuple(a + b for a, b in zip(logits, vec, strict=True)),
                      (*names, cp.names[i]), (*reps, o.repetitions))

    visit(0, 0, cp.initial_hold, 0, tuple(bias), (), ())
    if not best:
        return None
    f, d, _, names, reps, logits = best[0]
    return Found(tuple(zip(names, reps, strict=True)), f, d, logits)
