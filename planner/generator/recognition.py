"""Branch and bound for the sequence a recognition model predicts is recognised best.

The objective is the probability P that the viewer chooses the target (for a category, any
member G) under the model's softmax. P = 1 / (1 + F) with

    F = sum over rivals q not in G of 1 / (sum over g in G of exp(L_g - L_q)),

where L is bias plus summed evidence, so the search minimises F. F depends only on the
pair gaps L_g - L_q, and falls whenever any gap grows. Each option (a candidate at one
repetition count) adds a fixed vector of gap changes; gaps are integers in units of 1e-9
so that equal multisets of options give bit-equal F whatever the order of summation.

Bound: from a node, a completion can grow gap (g, q) by at most the most any one option of
each one-of stage still open adds, plus what the set stages may still add: no more than
the sum of their remaining candidates' positive gains, and no more than a fractional
knapsack over the upper concave hulls of the set-stage candidates' (duration, gain)
options within the seconds left once the one-of stages' shortest options are paid for.
Putting these maxima into F gives a value no completion beats (every step of F is
monotone in floating point too), so a node whose bound exceeds the best F found is cut.
Ties are broken as the utility planner breaks them (shorter, fewer elements, names in
order, repetitions), so a node is also cut when its bound only equals the best F but it
is already longer than the best sequence.

Cuts that keep an optimum:
- within a set stage, candidates with the same hold_in and hold_out are taken in name
  order only (swapping two changes neither F nor duration, and name order wins ties);
- an option that leaves the hold alone at no regrasp cost and grows no gap is not added;
- a repetition count is dropped when another count of the same candidate is no longer
  and grows every gap at least as much; in a one-of stage, so is an option another
  candidate with the same holds beats that way (and is shorter or first by name);
- in a set stage, an option is not taken when a class member this branch skipped (so
  first by name) has an option that beats it that way: swapping them wins;
- a node is dropped when one seen earlier with the same future (stage, hold, class
  positions) has every gap at least as large, is no longer, has no more elements and
  comes first in the tie-break order.
"""

from __future__ import annotations

import bisect
import math
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from planner.generator.dfs import Step, TieBreak, each_fit, tie_break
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
    """Return F for pair gaps laid out rival-major (gap[q * members + g]).

    Every step is monotone in floating point (exp, a sum in fixed order, 1/x), so larger
    gaps never give a larger F, and equal gaps give bit-equal F.
    """
    if members == 1:
        try:
            return sum(math.exp(-v / SCALE) for v in gaps)
        except OverflowError:
            # A rival over 709 logits ahead: the target is as good as never chosen.
            return math.inf
    total = 0.0
    for q in range(rivals):
        # Clamping (monotone) keeps exp finite; a member 700 logits ahead leaves ~0.
        inner = sum(math.exp(min(v / SCALE, 700.0))
                    for v in gaps[q * members:(q + 1) * members])
        total += 1.0 / inner if inner > 0.0 else math.inf
    return total


@dataclass(frozen=True)
class _Table:
    """One set-stage class's options from one hold: arrays to filter a node's children."""

    owner: Any
    #: Regrasp + option duration + the least time still needed after it (inf: cannot).
    total: Any
    dominator: Any
    pointless: Any
    owner_list: list[int]
    option_list: list[int]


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
        self._drop_beaten_one_of()
        self.completion = _completion(cp)
        self.gaps0 = tuple(bias[g] - bias[q] for g, q in pairs)
        self.logits0 = tuple(bias)
        self._prepare_bounds()
        self._find_dominators()
        self._tables: dict[tuple[int, int, str], _Table] = {}
        self._seen: dict[tuple[int, str, tuple[int, ...] | None],
                         list[tuple[tuple[int, ...], tuple[Any, ...]]]] = {}
        self.best: tuple[float, int, int, tuple[str, ...], tuple[int, ...]] | None = None
        self.best_logits: tuple[int, ...] = ()

    def _groups(self, stage: tuple[int, ...]) -> list[list[int]]:
        """Return a stage's candidates with options, grouped by hold behaviour, by name."""
        cp = self.cp
        groups: defaultdict[tuple[frozenset[str], str], list[int]] = defaultdict(list)
        for i in stage:
            if self.options[i]:
                groups[(cp.accepts[i], cp.leave[i])].append(i)
        return [sorted(g, key=lambda i: cp.names[i]) for g in groups.values()]

    def _rows(self, members: list[int]) -> tuple[Any, Any, Any]:
        """Return gains, durations and member positions of the members' options as arrays."""
        gains = [o[3] for i in members for o in self.options[i]]
        durations = [o[1] for i in members for o in self.options[i]]
        owner = [j for j, i in enumerate(members) for _ in self.options[i]]
        return (np.array(gains, dtype=np.int64).reshape(len(gains), self.npairs),
                np.array(durations, dtype=np.int64), np.array(owner, dtype=np.intp))

    def _table(self, stage: int, c: int, hold: str) -> _Table:
        """Return (cached) the option rows of one set-stage class as seen from `hold`."""
        key = (stage, c, hold)
        table = self._tables.get(key)
        if table is None:
            members = self.classes[stage][c]
            row_of = self.cp.connect[hold]
            need = self.completion[stage]
            owner, option, total, dominator, pointless = [], [], [], [], []
            never = float("inf")
            for j, i in enumerate(members):
                link = row_of[i]
                for k, (_, dur, _, gain) in enumerate(self.options[i]):
                    owner.append(j)
                    option.append(k)
                    dominator.append(self.dominator[i][k])
                    if link is None:
                        total.append(never)
                        pointless.append(True)
                        continue
                    total.append(float(link.cost + dur + need.get(link.after, never)))
                    pointless.append(link.cost == 0 and link.after == hold
                                     and max(gain, default=0) <= 0)
            table = _Table(np.array(owner, dtype=np.intp), np.array(total, dtype=np.float64),
                           np.array(dominator, dtype=np.intp),
                           np.array(pointless, dtype=bool), owner, option)
            self._tables[key] = table
        return table

    def _drop_beaten_one_of(self) -> None:
        """Drop a one-of stage's options another candidate's option beats.

        Option A beats option B of another candidate with the same hold behaviour when it
        is no longer, grows every gap at least as much, and is shorter or sorts first by
        name: putting A in B's place never loses in the tie-break order.
        """
        for index, stage in enumerate(self.cp.stages):
            if is_set_stage(index):
                continue
            for members in self._groups(stage):
                if len(members) < 2:
                    continue
                gains, durations, owner = self._rows(members)
                beats = ((gains[:, None, :] >= gains[None, :, :]).all(axis=2)
                         & (durations[:, None] <= durations[None, :])
                         & ((durations[:, None] < durations[None, :])
                            | (owner[:, None] < owner[None, :])))
                beaten = beats.any(axis=0)
                row = 0
                for i in members:
                    kept = []
                    for o in self.options[i]:
                        if not beaten[row]:
                            kept.append(o)
                        row += 1
                    self.options[i] = kept

    def _find_dominators(self) -> None:
        """Record, per set-stage option, the last earlier class member that beats it.

        If a member A earlier in B's class (so first by name) has an option no longer than
        B's that grows every gap at least as much, a sequence that skipped A and took B
        loses to the same sequence with A in B's place, so that branch is not searched.
        """
        self.dominator: dict[int, list[int]] = {}
        for classes in self.classes:
            for members in classes:
                gains, durations, owner = self._rows(members)
                beats = ((gains[:, None, :] >= gains[None, :, :]).all(axis=2)
                         & (durations[:, None] <= durations[None, :])
                         & (owner[:, None] < owner[None, :]))
                last = np.where(beats, owner[:, None], -1).max(axis=0) if len(owner) else []
                row = 0
                for i in members:
                    self.dominator[i] = [int(v) for v in last[row:row + len(self.options[i])]]
                    row += len(self.options[i])

    def _prepare_bounds(self) -> None:
        """Precompute per stage the gap growth later stages and each class can give."""
        cp, n = self.cp, self.npairs
        stages = cp.stages
        # Set stages: classes of candidates with equal hold behaviour, in name order.
        self.classes: list[list[list[int]]] = []
        self.class_suffix: list[list[list[tuple[int, ...]]]] = []
        for index, stage in enumerate(stages):
            if not is_set_stage(index):
                self.classes.append([])
                self.class_suffix.append([])
                continue
            classes = self._groups(stage)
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
        # From stage s on (s included): what the one-of stages add at most and their
        # shortest total duration, what the set stages add at most, and per pair a
        # fractional knapsack over the set stages' options.
        inf = float("inf")
        self.later_oneof: list[tuple[int, ...]] = [(0,) * n] * (len(stages) + 1)
        self.later_min: list[int] = [0] * (len(stages) + 1)
        self.later_set: list[tuple[int, ...]] = [(0,) * n] * (len(stages) + 1)
        hulls: list[list[list[tuple[int, int]]]] = [[[] for _ in range(n)]]
        for index in range(len(stages) - 1, -1, -1):
            live = [i for i in stages[index] if self.options[i]]
            if is_set_stage(index):
                total = tuple(sum(s[0][k] for s in self.class_suffix[index]) for k in range(n))
                self.later_set[index] = tuple(
                    a + b for a, b in zip(self.later_set[index + 1], total, strict=True))
                self.later_oneof[index] = self.later_oneof[index + 1]
                self.later_min[index] = self.later_min[index + 1]
                steps = [list(h) for h in hulls[0]]
                for i in live:
                    for k in range(n):
                        steps[k].extend(_hull([(o[1], o[3][k]) for o in self.options[i]]))
                hulls.insert(0, steps)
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
                hulls.insert(0, hulls[0])
        self.knapsacks = [[_Knapsack(h) for h in per_pair] for per_pair in hulls]

    def point(self, gaps: tuple[int, ...], stage: int, set_extra: tuple[int, ...] | None,
              d: int) -> list[int] | None:
        """Return, per pair, the most a completion of this node can make its gap; None if none fits.

        `set_extra` is what the current set stage may still add (None at a one-of stage);
        `stage` is the first stage not yet closed.
        """
        room = self.limit - d - self.later_min[stage]
        if room < 0:
            return None
        oneof = self.later_oneof[stage]
        later = self.later_set[stage + 1] if set_extra is not None else self.later_set[stage]
        knapsacks = self.knapsacks[stage]
        grown = []
        for k in range(self.npairs):
            set_gain = later[k] + (set_extra[k] if set_extra is not None else 0)
            if set_gain > 0:
                cap = knapsacks[k].most(room)
                if cap < set_gain:
                    set_gain = cap
            grown.append(gaps[k] + oneof[k] + set_gain)
        return grown

    def lower(self, gaps: tuple[int, ...], stage: int, set_extra: tuple[int, ...] | None,
              d: int) -> float:
        """Return a value of F no completion of this node beats (pairs bounded one by one)."""
        grown = self.point(gaps, stage, set_extra, d)
        return float("inf") if grown is None else _bound(grown, self.m, self.r)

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

    def beaten(self, stage: int, hold: str, pos: tuple[int, ...] | None,
               gaps: tuple[int, ...], d: int, names: tuple[str, ...],
               reps: tuple[int, ...]) -> bool:
        """Return whether a node seen before with the same future beats this one.

        Nodes with the same stage, hold and class positions can be completed by the same
        suffixes. One with every gap at least as large, no longer, no more elements and
        first in the tie-break order wins with every suffix, so this node is not expanded
        (whether the other was expanded or cut: its completions all lose to the best).
        """
        key = (stage, hold, pos)
        labels = self._seen.setdefault(key, [])
        order = (d, len(names), names, reps)
        for other_gaps, other in labels:
            if other[0] <= d and other[1] <= order[1] and other < order \
                    and all(a >= b for a, b in zip(other_gaps, gaps, strict=True)):
                return True
        labels[:] = [(g, o) for g, o in labels
                     if not (d <= o[0] and order[1] <= o[1] and order < o
                             and all(a >= b for a, b in zip(gaps, g, strict=True)))]
        labels.append((gaps, order))
        return False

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
        if self.beaten(stage, hold, pos if setstage else None, gaps, d, names, reps):
            return
        if setstage:
            assert pos is not None
            children = self._set_children(stage, hold, d, gaps, logits, names, reps, pos)
        else:
            children = self._stage_children(stage, hold, d, gaps, logits, names, reps)
        # Most promising first, so a good sequence is found early and cuts the rest.
        children.sort(key=lambda ch: (ch[0], ch[4]))
        for bound, _, nstage, nhold, nd, ngaps, nlogits, nnames, nreps, cpos in children:
            need = self._need(nstage, nhold, cpos is not None)
            if self.cut(bound, nd, need):
                continue
            self.visit(nstage, nhold, nd, ngaps, nlogits, nnames, nreps, cpos)

    def _set_children(self, stage: int, hold: str, d: int, gaps: tuple[int, ...],
                      logits: tuple[int, ...], names: tuple[str, ...], reps: tuple[int, ...],
                      pos: tuple[int, ...]) -> list[Child]:
        """Return a set-stage node's children: close the stage, or move one class on."""
        cp = self.cp
        link_row = cp.connect[hold]
        children: list[Child] = []
        # Closing the stage here: the next stage starts from this hold.
        children.append((self.lower(gaps, stage + 1, None, d), 0, stage + 1, hold, d,
                         gaps, logits, names, reps, None))
        suffix = self.class_suffix[stage]
        n = self.npairs
        # What the stage's classes may still add from here; a child moves one class on.
        base = [sum(suffix[k][pos[k]][p] for k in range(len(pos))) for p in range(n)]
        room = self.limit - d
        for c, members in enumerate(self.classes[stage]):
            own, start = suffix[c], pos[c]
            table = self._table(stage, c, hold)
            # The options that fit, are not beaten by a skipped member, and are not
            # pointless (no regrasp, no hold change, no gap grown), in one sweep.
            fits = np.flatnonzero((table.owner >= start) & (table.total <= room)
                                  & (table.dominator < start) & ~table.pointless)
            previous = -1
            extra: tuple[int, ...] = ()
            for row in fits.tolist():
                j = table.owner_list[row]
                i = members[j]
                link = link_row[i]
                assert link is not None
                r, dur, vec, gain = self.options[i][table.option_list[row]]
                if j != previous:
                    previous = j
                    extra = tuple(base[p] - own[start][p] + own[j + 1][p]
                                  for p in range(n))
                    npos = (*pos[:c], j + 1, *pos[c + 1:])
                nd = d + link.cost + dur
                ngaps = tuple(a + b for a, b in zip(gaps, gain, strict=True))
                bound = self.lower(ngaps, stage, extra, nd)
                # The best only improves, so a child cut now would be cut when its turn came.
                if self.best is not None and self.cut(bound, nd,
                                                      self._need(stage, link.after, True)):
                    continue
                children.append((bound, 1, stage, link.after, nd, ngaps,
                                 tuple(a + b for a, b in zip(logits, vec, strict=True)),
                                 (*names, cp.names[i]), (*reps, r), npos))
        return children

    def _stage_children(self, stage: int, hold: str, d: int, gaps: tuple[int, ...],
                        logits: tuple[int, ...], names: tuple[str, ...],
                        reps: tuple[int, ...]) -> list[Child]:
        """Return an ordered stage's children: each option that fits, one stage on."""
        cp = self.cp
        link_row = cp.connect[hold]
        children: list[Child] = []
        after_need = self.completion[stage]
        if stage == len(cp.stages) - 1:
            self._complete(stage, hold, d, gaps, logits, names, reps)
            return children
        for i in cp.stages[stage]:
            link = link_row[i]
            if link is None:
                continue
            need = after_need.get(link.after, float("inf"))
            for r, dur, vec, gain in self.options[i]:
                nd = d + link.cost + dur
                if nd + need > self.limit:
                    break  # options are sorted by duration
                ngaps = tuple(a + b for a, b in zip(gaps, gain, strict=True))
                bound = self.lower(ngaps, stage + 1, None, nd)
                if self.best is not None and self.cut(bound, nd,
                                                      self._need(stage + 1, link.after, False)):
                    continue
                children.append((bound, 1, stage + 1, link.after, nd, ngaps,
                                 tuple(a + b for a, b in zip(logits, vec, strict=True)),
                                 (*names, cp.names[i]), (*reps, r), None))
        return children

    def _complete(self, stage: int, hold: str, d: int, gaps: tuple[int, ...],
                  logits: tuple[int, ...], names: tuple[str, ...],
                  reps: tuple[int, ...]) -> None:
        """Offer every option of the last stage that fits: each completes a sequence.

        Visiting them as children would only offer each; offering in any order keeps the
        least key, so sorting and cutting them first changes nothing.
        """
        cp = self.cp
        link_row = cp.connect[hold]
        for i in cp.stages[stage]:
            link = link_row[i]
            if link is None:
                continue
            for r, dur, vec, gain in self.options[i]:
                nd = d + link.cost + dur
                if nd > self.limit:
                    break  # options are sorted by duration
                f = _bound([a + b for a, b in zip(gaps, gain, strict=True)], self.m, self.r)
                if self.best is not None and (f, nd) > self.best[:2]:
                    continue
                self.offer(f, nd, (*names, cp.names[i]), (*reps, r),
                           tuple(a + b for a, b in zip(logits, vec, strict=True)))

    def _need(self, stage: int, hold: str, in_set: bool) -> float:
        """Return a lower bound on the time a node still needs."""
        if stage == len(self.cp.stages):
            return 0
        table = self.completion[stage] if in_set else (
            self.completion[stage - 1] if stage > 0 else self.completion[0])
        return table.get(hold, float("inf"))


def _hull(points: list[tuple[int, int]]) -> list[tuple[int, int]]:
    """Return the (duration, gain) steps of the upper concave hull from (0, 0), gains > 0.

    Taking one option of a candidate, the most a fraction of its time can earn lies on
    this hull, so its steps (slopes falling) can be packed greedily as separate items.
    """
    hull = [(0, 0)]
    for dur, gain in sorted(p for p in points if p[1] > 0 and p[0] > 0):
        while len(hull) >= 2:
            (d0, g0), (d1, g1) = hull[-2], hull[-1]
            # Drop the last corner when it lies on or under the chord to the new point.
            if (g1 - g0) * (dur - d0) <= (gain - g0) * (d1 - d0):
                hull.pop()
            else:
                break
        if gain > hull[-1][1]:
            hull.append((dur, gain))
    return [(b[0] - a[0], b[1] - a[1]) for a, b in zip(hull, hull[1:], strict=False)]


class _Knapsack:
    """The fractional knapsack over hull steps: an upper bound on gain within a time budget."""

    def __init__(self, steps: list[tuple[int, int]]) -> None:
        steps = sorted(steps, key=lambda s: -s[1] / s[0])
        self.durations, self.gains, self.slopes = [0], [0], []
        for dur, gain in steps:
            self.durations.append(self.durations[-1] + dur)
            self.gains.append(self.gains[-1] + gain)
            self.slopes.append(gain / dur)

    def most(self, budget: int) -> int:
        """Return an integer no packing of whole options within `budget` units exceeds."""
        at = bisect.bisect_right(self.durations, budget)
        if at == len(self.durations):
            return self.gains[-1]
        # Whole steps before `at`, then the fitting fraction of the next (rounded up).
        return self.gains[at - 1] + math.floor(
            self.slopes[at - 1] * (budget - self.durations[at - 1])) + 1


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
    return sorted(kept, key=lambda o: (o[1], o[0]))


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
    best: list[tuple[float, TieBreak, tuple[int, ...]]] = []

    def take(_: int, d: int, steps: tuple[Step, ...]) -> None:
        logits = tuple(bias)
        for i, o in steps:
            vec = evidence.get((cp.names[i], o.repetitions), zero)
            logits = tuple(a + b for a, b in zip(logits, vec, strict=True))
        gaps = [logits[g] - logits[q] for g, q in pairs]
        key = (_bound(gaps, len(members), len(rivals)), tie_break(cp, d, steps), logits)
        if not best or key < best[0]:
            best[:] = [key]

    each_fit(cp, limit, take)
    if not best:
        return None
    f, (d, _, names, reps), logits = best[0]
    return Found(tuple(zip(names, reps, strict=True)), f, d, logits)
