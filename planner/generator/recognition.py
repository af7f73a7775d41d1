"""Branch and bound for the sequence a recognition model predicts is recognised best.

The objective is the probability P that the viewer chooses the target (for a category, any
member G) under the model's softmax. P = 1 / (1 + F) with

    F = sum over rivals q not in G of 1 / (sum over g in G of exp(L_g - L_q)),

where L is bias plus summed evidence, so the search minimises F. F depends only on the
pair gaps L_g - L_q, and falls whenever any gap grows. Each option (a candidate at one
repetition count) adds a fixed vector of gap changes; gaps are integers in units of 1e-9
so that equal multisets of options give bit-equal F whatever the order of summation.

Pair bound: from a node, a completion can grow gap (g, q) by at most the most any one
option of each one-of stage still open adds, plus what the set stages may still add: no
more than the sum of their remaining candidates' positive gains, and no more than a
fractional knapsack over the upper concave hulls of the set-stage candidates' (duration,
gain) options within the seconds left once the one-of stages' shortest options are paid
for. Putting these maxima into F gives a value no completion beats (every step of F is
monotone in floating point too), so a node whose bound exceeds the best F found is cut.
Ties are broken as the utility planner breaks them (shorter, fewer elements, names in
order, repetitions), so a node is also cut when its bound only equals the best F but it
is already longer than the best sequence. Children are bounded together as integer
arrays with F estimated in float64; an estimate decides only when further than a
relative 1e-9 from the best F, nearer the exact sum in fixed order does, so these cuts
are those of the exact bound.

Tangent plane (one member, a property): F(x) = sum_k exp(-x_k) is convex in the gaps, so
its tangent plane at any gaps x0 lies below it everywhere. How far a completion can push
the plane's weighted sum of gaps is found by a dynamic programme over a grid of time
budgets (per stage from the end, the most the options' weighted gains can add; holds and
regrasps ignored, durations rounded down), so the plane's value there bounds the F of
every completion too, and far more tightly where many elements fit. The plane is laid at
the root and again at the best sequence found whenever F has fallen by half since the
last one; its value carries a rounding allowance, so it cuts only when clearly above the
best F (never on a tie). A node takes the higher of the two bounds (the pair bound only
where the plane does not cut already), and children are tried in order of the plane's
value, which points to good sequences sooner.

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

import math
import operator
from collections import defaultdict
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from planner.generator.dfs import Step, TieBreak, each_fit, tie_break
from planner.generator.exact import _completion
from planner.generator.problem import SCALE, Compiled, Problem, compile_problem, is_set_stage

#: Evidence per candidate name and repetition count, as integer logits per property.
Evidence = dict[tuple[str, int], tuple[int, ...]]
#: An estimate of F this close to the best (relative, plus subnormal slack) is summed exactly.
_MARGIN = 1e-9
_TINY = 1e-300
_INF = float("inf")
#: What `_pruned` says of a child: visit it, skip it, or skip it and the rest.
_VISIT, _SKIP, _STOP = 0, 1, 2
#: The tangent plane's value of "no option fits": sums with it stay far below any real one.
_NONE = -1e30
#: The tangent plane's grid divides the time limit into about this many budgets.
_CELLS = 400
#: A new tangent plane is laid at the best sequence once F has fallen below this share
#: of F at the last one (each plane costs a dynamic programme).
_RETANGENT = 0.5
#: With a plane, the pair bound joins once a search has visited this many nodes.
_PAIRS_AFTER = 300
#: Gaps no completion reaches: the pair bound of a row it was not worked out for is F's
#: least value, which bounds every completion.
_FAR = 2 ** 60
#: numpy arrays (the project's mypy setup has no numpy stubs to check their shapes).
_Array = Any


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


def _nonzero(mask: _Array) -> _Array:
    """Return the indices where a 1-d mask is true (np.flatnonzero without its wrapping)."""
    result: _Array = mask.nonzero()[0]
    return result


def _estimate(grown: _Array, members: int, rivals: int) -> _Array:
    """Return `_bound` of each row of pair gaps in float64, to within a few ulps."""
    with np.errstate(over="ignore", divide="ignore"):
        if members == 1:
            return np.exp(grown / -SCALE).sum(axis=1)
        inner = np.exp(np.minimum(grown / SCALE, 700.0))
        inner = inner.reshape(len(grown), rivals, members).sum(axis=2)
        return (1.0 / inner).sum(axis=1)


class _Knapsacks:
    """Fractional knapsacks over hull steps, one per pair, asked for many budgets at once.

    The pairs' cumulative durations are laid end to end with offsets, so one sorted
    search finds every (budget, pair) step.
    """

    def __init__(self, steps: list[tuple[_Array, _Array]], limit: int) -> None:
        ends, starts, offsets = [], [], []
        cum_d, cum_g, slopes = [], [], []
        offset = at = 0
        for durations, gains in steps:
            slope = gains / durations if len(durations) else np.zeros(0)
            order = np.argsort(-slope, kind="stable")
            d = np.concatenate(([0], np.cumsum(durations[order])))
            cum_d.append(d + offset)
            cum_g.append(np.concatenate(([0], np.cumsum(gains[order]))))
            # The padding slope is never used: a budget past the last step gets it all.
            slopes.append(np.concatenate((slope[order], [0.0])))
            starts.append(at)
            offsets.append(offset)
            at += len(d)
            ends.append(at)
            offset += max(int(d[-1]), limit) + 1
        self.durations = np.concatenate(cum_d) if cum_d else np.zeros(0, np.int64)
        self.gains = np.concatenate(cum_g).astype(np.int64) if cum_g else np.zeros(0, np.int64)
        self.slopes = np.concatenate(slopes) if slopes else np.zeros(0)
        self.offsets = np.array(offsets, dtype=np.int64)
        self.ends = np.array(ends, dtype=np.intp)

    def most(self, budgets: _Array) -> _Array:
        """Return per budget and pair an integer no packing of whole options exceeds."""
        query = budgets[:, None] + self.offsets[None, :]
        at = np.searchsorted(self.durations, query, side="right")
        last = at - 1
        full = self.gains[last]
        # Whole steps before `at`, then the fitting fraction of the next (rounded up).
        part = full + np.floor(self.slopes[last] * (query - self.durations[last])
                               ).astype(np.int64) + 1
        result: _Array = np.where(at == self.ends[None, :], full, part)
        return result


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


@dataclass(frozen=True)
class _Rows:
    """Option rows a node at one (stage, hold) may take, with what follows each."""

    hold: str
    #: Flat option row, name and repetitions per row.
    row: _Array
    names: list[str]
    reps: list[int]
    #: Regrasp + option duration, and the least time still needed after it; their sum;
    #: the cost in whole cells of the tangent plane's time grid.
    cost: _Array
    need_list: list[float]
    total: _Array
    cells: _Array
    after: list[str]
    gains: _Array
    #: Set stages only: class, position in it, last earlier member beating the row.
    cls: _Array | None = None
    owner: _Array | None = None
    dominator: _Array | None = None
    cls_list: list[int] | None = None
    owner_list: list[int] | None = None


class _Labels:
    """Nodes seen with one future: gaps, and duration, length and tie-break order.

    A few labels are scanned in Python; many (long limits) through numpy copies of them.
    """

    __slots__ = ("durations", "gaps", "items", "sizes")

    #: Up to this many labels a Python scan is cheaper than numpy's fixed costs.
    FEW = 24

    def __init__(self, n: int) -> None:
        self.items: list[tuple[list[int], tuple[Any, ...]]] = []
        self.gaps = np.empty((self.FEW * 2, n), dtype=np.int64)
        self.durations = np.empty(self.FEW * 2, dtype=np.int64)
        self.sizes = np.empty(self.FEW * 2, dtype=np.int64)

    def beaten(self, row: _Array, order: tuple[Any, ...]) -> bool:
        """Return whether a label beats this node; else drop the labels it beats, add it."""
        d, size, k = order[0], order[1], len(self.items)
        gaps = row.tolist()
        if k <= self.FEW:
            for other_gaps, other in self.items:
                if other[0] <= d and other[1] <= size and other < order \
                        and all(map(operator.ge, other_gaps, gaps)):
                    return True
            worse = [c for c, (g, o) in enumerate(self.items)
                     if d <= o[0] and size <= o[1] and order < o
                     and all(map(operator.ge, gaps, g))]
        else:
            seen, durations, sizes = self.gaps[:k], self.durations[:k], self.sizes[:k]
            for c in _nonzero((durations <= d) & (sizes <= size)
                              & (seen >= row).all(axis=1)).tolist():
                if self.items[c][1] < order:
                    return True
            worse = [c for c in _nonzero((durations >= d) & (sizes >= size)
                                         & (seen <= row).all(axis=1)).tolist()
                     if order < self.items[c][1]]
        if worse:
            keep = np.ones(k, dtype=bool)
            keep[worse] = False
            self.items = [item for item, kept in zip(self.items, keep.tolist(), strict=True)
                          if kept]
            k = len(self.items)
            self.gaps[:k] = self.gaps[:len(keep)][keep]
            self.durations[:k] = self.durations[:len(keep)][keep]
            self.sizes[:k] = self.sizes[:len(keep)][keep]
        if k == len(self.durations):
            self.gaps = np.concatenate((self.gaps, np.empty_like(self.gaps)))
            self.durations = np.concatenate((self.durations, np.empty_like(self.durations)))
            self.sizes = np.concatenate((self.sizes, np.empty_like(self.sizes)))
        self.gaps[k] = row
        self.durations[k] = d
        self.sizes[k] = size
        self.items.append((gaps, order))
        return False


class _Bounds:
    """Per stage, the most open stages can add to each pair's gap (each column of gains)."""

    def __init__(self, search: _Search, gains: _Array) -> None:
        self.search, self.gains = search, gains
        cp, n = search.cp, gains.shape[1]
        stages = cp.stages
        zero = np.zeros(n, dtype=np.int64)
        # Per class, the most its members from position j on can add to each column.
        self.class_suffix: list[list[_Array]] = []
        for classes in search.classes:
            suffixes = []
            for members in classes:
                rows, owner = search._member_rows(members)
                starts = np.searchsorted(owner, np.arange(len(members)))
                best = np.maximum(np.maximum.reduceat(gains[rows], starts, axis=0), 0) \
                    if n else np.zeros((len(members), 0), dtype=np.int64)
                suffix = np.zeros((len(members) + 1, n), dtype=np.int64)
                suffix[:-1] = np.cumsum(best[::-1], axis=0)[::-1]
                suffixes.append(suffix)
            self.class_suffix.append(suffixes)
        # From stage s on (s included): what the one-of stages add at most, what the set
        # stages add at most, and per column a fractional knapsack over the set stages'
        # options.
        count = len(stages)
        self.later_oneof = [zero] * (count + 1)
        self.later_set = [zero] * (count + 1)
        steps: list[tuple[list[int], list[int]]] = [([], []) for _ in range(n)]
        empty = np.zeros(0, np.int64)
        knapsacks = [_Knapsacks([(empty, empty)] * n, search.limit)]
        for index in range(count - 1, -1, -1):
            if is_set_stage(index):
                total = sum((s[0] for s in self.class_suffix[index]), zero)
                self.later_set[index] = self.later_set[index + 1] + total
                self.later_oneof[index] = self.later_oneof[index + 1]
                own = self._hull_steps(stages[index])
                steps = [(a[0] + b[0], a[1] + b[1]) for a, b in zip(steps, own, strict=True)]
                knapsacks.insert(0, _Knapsacks(
                    [(np.array(d, dtype=np.int64), np.array(g, dtype=np.int64))
                     for d, g in steps], search.limit))
            else:
                rows = [k for i in stages[index] for k in range(search.lo[i], search.hi[i])]
                self.later_oneof[index] = self.later_oneof[index + 1] + gains[rows].max(axis=0)
                self.later_set[index] = self.later_set[index + 1]
                knapsacks.insert(0, knapsacks[0])
        self.knapsacks = knapsacks
        self._next: dict[tuple[int, str], _Array] = {}

    def _hull_steps(self, stage: tuple[int, ...]) -> list[tuple[list[int], list[int]]]:
        """Return per column the hull steps (durations, gains) of a set stage's candidates."""
        search, n = self.search, self.gains.shape[1]
        steps: list[tuple[list[int], list[int]]] = [([], []) for _ in range(n)]
        live = [i for i in stage if search.hi[i] > search.lo[i]]
        if not live or not n:
            return steps
        rows, owner = search._member_rows(live)
        dur, gains = search.o_dur[rows], self.gains[rows]
        useful = (gains > 0) & (dur > 0)[:, None]
        starts = np.searchsorted(owner, np.arange(len(live)))
        count = np.add.reduceat(useful.astype(np.int64), starts, axis=0)
        # One useful option: its hull is the single step from the origin to it.
        one_d = np.add.reduceat(np.where(useful, dur[:, None], 0), starts, axis=0)
        one_g = np.add.reduceat(np.where(useful, gains, 0), starts, axis=0)
        for k in range(n):
            single = count[:, k] == 1
            steps[k][0].extend(one_d[single, k].tolist())
            steps[k][1].extend(one_g[single, k].tolist())
        for j, k in zip(*np.nonzero(count > 1), strict=True):
            i = live[j]
            block = slice(int(starts[j]), int(starts[j]) + search.hi[i] - search.lo[i])
            points = list(zip(dur[block].tolist(), gains[block, k].tolist(), strict=True))
            for d, g in _hull(points):
                steps[k][0].append(d)
                steps[k][1].append(g)
        return steps

    def added(self, stage: int, budget: _Array,
              rows: tuple[_Rows, _Array, tuple[int, ...] | None] | None) -> _Array:
        """Return per row the most the stages from `stage` on can still add per column.

        With `rows` (table, taken rows, class positions) `stage` is the set stage the
        rows were taken in: the row's class adds only after its member, the others from
        their positions.
        """
        cap = self.knapsacks[stage].most(budget)
        if rows is None:
            gain = self.later_set[stage]
        else:
            table, sel, pos = rows
            assert pos is not None
            key = (stage, table.hold)
            nxt = self._next.get(key)
            if nxt is None:
                nxt = self._next[key] = self.suffix_next(stage, table)
            gain = self.later_set[stage + 1] + nxt[sel]
            if len(pos) > 1:
                assert table.cls is not None
                suffix = self.class_suffix[stage]
                at = np.stack([suffix[c][pos[c]] for c in range(len(pos))])
                gain = gain + (at.sum(axis=0) - at)[table.cls[sel]]
        # Both are at least 0, so the cap only binds where the stages may add something.
        result: _Array = self.later_oneof[stage] + np.minimum(gain, cap)
        return result

    def suffix_next(self, stage: int, table: _Rows) -> _Array:
        """Return per table row what its class may still add after the row's member."""
        assert table.cls is not None and table.owner is not None
        suffix = self.class_suffix[stage]
        nxt = np.zeros((len(table.row), self.gains.shape[1]), dtype=np.int64)
        for c in range(len(suffix)):
            mine = table.cls == c
            nxt[mine] = suffix[c][table.owner[mine] + 1]
        return nxt


class _Plane:
    """The tangent plane of F at some gaps x0, and how far completions can push along it.

    With one member F(x) = sum_k exp(-x_k / SCALE) is convex, so for every x

        F(x) >= F(x0) + sum_k c_k (x0_k - x_k) / SCALE,  c_k = exp(-x0_k / SCALE).

    A completion adds to sum_k c_k x_k at most what a dynamic programme over time finds:
    per stage from the end, the most the option scalars (c . gains, rounded up) can add
    within a budget, holds and regrasps ignored, durations rounded down to a grid (so
    every real completion fits its budget there).
    """

    def __init__(self, search: _Search, gaps: _Array, weights: _Array) -> None:
        self.weights = weights
        f0 = float(weights.sum())
        gains = search.o_gains
        scalar = np.ceil(gains @ weights + 1e-12 * (np.abs(gains) @ weights) + 1.0)
        # The programme's sums are exact in float64 while no sum of scalars reaches 2^53.
        self.exact = bool(np.abs(scalar).sum() < 2.0 ** 52)
        if not self.exact:
            return
        # No node's gaps exceed, in weighted absolute value, the root's plus every
        # candidate's largest gain; rounding (of the weights, the dot products, and the
        # sums here) stays far inside 1e-12 of that.
        largest = np.abs(np.maximum.reduceat(np.abs(gains), _nonzero(
            np.diff(search.o_cand, prepend=-1)), axis=0)) if len(gains) else gains
        reach = float((np.abs(search.gaps0) + largest.sum(axis=0)) @ weights)
        error = 1e-12 * (f0 + (float(np.abs(gaps) @ weights) + 3 * reach + 2 * len(gains))
                         / SCALE)
        self.constant = f0 + float(gaps @ weights) / SCALE - error
        cells = search.limit // search.step + 1
        width = search.o_dur // search.step
        widths, scalars = width.tolist(), scalar.tolist()
        stages = search.cp.stages
        # Tables over the budget grid, each after `cells` entries of "nothing fits" so
        # that an option's shift is a slice.
        end = np.concatenate((np.full(cells, _NONE), np.zeros(cells)))
        after: list[_Array] = [end] * (len(stages) + 1)
        self.within: list[_Array | None] = [None] * len(stages)
        self.offsets: list[list[int]] = [[] for _ in stages]
        for index in range(len(stages) - 1, -1, -1):
            later = after[index + 1]
            if not is_set_stage(index):
                rows = np.array([k for i in stages[index]
                                 for k in range(search.lo[i], search.hi[i])], dtype=np.intp)
                rows = _front(rows, width, scalar)
                after[index] = _shifted(later, width[rows].tolist(), scalar[rows].tolist(),
                                        False)
                continue
            # Set stage: members of all classes in class order, each taken at most once;
            # the table from member j on covers every member a node there may still take.
            members = [i for members in search.classes[index] for i in members]
            offsets = [0]
            for c in search.classes[index]:
                offsets.append(offsets[-1] + len(c))
            self.offsets[index] = offsets
            table = [later]
            for i in reversed(members):
                # A scalar of 0 or less never beats leaving the member out.
                useful = [k for k in range(search.lo[i], search.hi[i]) if scalars[k] > 0]
                table.append(_shifted(table[-1], [widths[k] for k in useful],
                                      [scalars[k] for k in useful], True)
                             if useful else table[-1])
            table.reverse()
            self.within[index] = np.stack([t[cells:] for t in table])
            after[index] = table[0]
        self.after = [a[cells:] for a in after]

    def bound(self, gaps: _Array, most: _Array) -> _Array:
        """Return the plane's value, less its rounding error, where the scalar grows `most`.

        Where no completion fits even here (`most` is the -1e30 of no option), the value
        is huge: any value bounds an empty set of completions.
        """
        result: _Array = self.constant - (gaps @ self.weights + most) / SCALE
        return result

    def most(self, stage: int, cells: _Array,
             taken: tuple[_Rows, _Array, tuple[int, ...] | None] | None) -> _Array:
        """Return per row the most completions can add to the scalar within `cells`.

        Without `taken` the rows start stage `stage`; with it they took table rows at
        class positions `pos` of set stage `stage`.
        """
        if taken is None:
            result: _Array = self.after[stage][cells]
            return result
        table, sel, pos = taken
        within = self.within[stage]
        assert within is not None and table.owner is not None and pos is not None
        if not len(sel):
            # Also where every class is done (or the stage has none).
            return np.zeros(0)
        if len(pos) == 1:
            return within[table.owner[sel] + 1, cells]
        assert table.cls is not None
        offsets = self.offsets[stage]
        # The table from the first member still open in class order covers all a child
        # may take: the parent's first open class, or after the member a row takes there.
        first = next(c for c in range(len(pos)) if pos[c] < offsets[c + 1] - offsets[c])
        index = np.where(table.cls[sel] == first, offsets[first] + table.owner[sel] + 1,
                         offsets[first] + pos[first])
        return within[index, cells]


def _front(rows: _Array, width: _Array, scalar: _Array) -> _Array:
    """Return the rows no other row beats (no wider on the grid and a scalar as large)."""
    if len(rows) < 2:
        return rows
    rows = rows[np.lexsort((-scalar[rows], width[rows]))]
    best = np.maximum.accumulate(scalar[rows])
    keep = np.ones(len(rows), dtype=bool)
    keep[1:] = scalar[rows][1:] > best[:-1]
    result: _Array = rows[keep]
    return result


def _shifted(values: _Array, width: list[int], scalar: list[float], skip: bool) -> _Array:
    """Return the best over options (and, with `skip`, none) of the table once one is
    taken; tables hold their grid after as many entries of "nothing fits"."""
    cells = len(values) // 2
    best: _Array = values.copy() if skip else np.full(2 * cells, _NONE)
    top = best[cells:]
    for w, v in zip(width, scalar, strict=True):
        if w < cells:
            np.maximum(top, values[cells - w:2 * cells - w] + v, out=top)
    return best


class _Search:
    """One branch-and-bound query over a compiled problem."""

    def __init__(self, cp: Compiled, limit: int, evidence: Evidence, bias: Sequence[int],
                 members: Sequence[int], rivals: Sequence[int]) -> None:
        self.cp, self.limit, self.evidence = cp, limit, evidence
        self.members, self.rivals = tuple(members), tuple(rivals)
        self.m, self.r = len(self.members), len(self.rivals)
        self.npairs = self.m * self.r
        firsts = [g for _ in self.rivals for g in self.members]
        seconds = [q for q in self.rivals for _ in self.members]
        self.logits0 = tuple(bias)
        self.gaps0 = np.array([bias[g] - bias[q] for g, q in zip(firsts, seconds, strict=True)],
                              dtype=np.int64)
        self._options(evidence, firsts, seconds, len(bias))
        self._drop_beaten_one_of()
        self.completion = _completion(cp)
        self.best: tuple[float, int, int, tuple[str, ...], tuple[int, ...]] | None = None
        self.feasible = all(self._has_any(stage) for index, stage in enumerate(cp.stages)
                            if not is_set_stage(index))
        if not self.feasible:
            return
        self._classes()
        self._find_dominators()
        self.tangent: _Plane | None = None
        self.tangent_f = _INF
        # The tangent plane's time grid.
        self.step = limit // _CELLS + 1
        if self.m == 1:
            # Any point gives a valid plane; the root's orders the first dive.
            self._tangent_at(self.gaps0)
        # With a plane the pair bound is built only for long searches (it costs a setup).
        self.pairs = _Bounds(self, self.o_gains) if self.tangent is None else None
        self.visits = 0
        self._tables: dict[tuple[int, str], _Rows] = {}
        self._holds = list(cp.connect)
        self._hold_index = {h: k for k, h in enumerate(self._holds)}
        self._link_arrays: dict[str, tuple[_Array, _Array]] = {}
        # Per stage and hold left, the least time still needed (inf: cannot finish).
        self._needs = [np.array([table.get(h, _INF) for h in self._holds], dtype=np.float64)
                       for table in self.completion]
        self._seen: dict[tuple[int, str, tuple[int, ...] | None], _Labels] = {}

    def _options(self, evidence: Evidence, firsts: list[int], seconds: list[int],
                 nprops: int) -> None:
        """Lay out every option as a row: candidate, repetitions, duration, gap gains.

        A repetition count is dropped when another count of the same candidate is no
        longer, grows every gap at least as much, and is shorter or has fewer repetitions:
        swapping it in never loses in the tie-break. Rows end sorted by candidate, then
        duration, then repetitions.
        """
        cp = self.cp
        zero = (0,) * nprops
        flat = [(i, o) for i, opts in enumerate(cp.options) for o in opts]
        most = max(map(len, cp.options), default=0)
        c = np.array([i for i, _ in flat], dtype=np.intp)
        r = np.array([o.repetitions for _, o in flat], dtype=np.int64)
        d = np.array([o.duration for _, o in flat], dtype=np.int64)
        names = cp.names
        vecs = [evidence.get((names[i], o.repetitions), zero) for i, o in flat]
        logits = np.array(vecs, dtype=np.int64).reshape(len(vecs), nprops)
        g = logits[:, firsts] - logits[:, seconds]
        beaten = np.zeros(len(c), dtype=bool)
        # A candidate's rows are adjacent, so shifts below its option count meet every pair.
        for shift in range(1, most):
            a = np.arange(len(c) - shift)
            b = a + shift
            same = c[a] == c[b]
            for j, k in ((a, b), (b, a)):
                beats = (same & (d[j] <= d[k]) & ((d[j] < d[k]) | (r[j] < r[k]))
                         & (g[j] >= g[k]).all(axis=1))
                beaten[k[beats]] = True
        kept = _nonzero(~beaten)
        kept = kept[np.lexsort((r[kept], d[kept], c[kept]))]
        self._set_rows(c[kept], r[kept], d[kept], g[kept])

    def _set_rows(self, cand: _Array, reps: _Array, dur: _Array, gains: _Array) -> None:
        """Keep option rows (sorted by candidate) and each candidate's row range."""
        self.o_cand, self.o_reps, self.o_dur, self.o_gains = cand, reps, dur, gains
        count = len(self.cp.names)
        self.lo = np.searchsorted(cand, np.arange(count), side="left").tolist()
        self.hi = np.searchsorted(cand, np.arange(count), side="right").tolist()

    def _has_any(self, stage: tuple[int, ...]) -> bool:
        """Return whether a stage has a candidate with an option left."""
        return any(self.hi[i] > self.lo[i] for i in stage)

    def _groups(self, stage: tuple[int, ...]) -> list[list[int]]:
        """Return a stage's candidates with options, grouped by hold behaviour, by name."""
        cp = self.cp
        groups: defaultdict[tuple[frozenset[str], str], list[int]] = defaultdict(list)
        for i in stage:
            if self.hi[i] > self.lo[i]:
                groups[(cp.accepts[i], cp.leave[i])].append(i)
        return [sorted(g, key=lambda i: cp.names[i]) for g in groups.values()]

    def _member_rows(self, members: list[int]) -> tuple[_Array, _Array]:
        """Return the members' option rows in member order and each row's member position."""
        rows = [k for i in members for k in range(self.lo[i], self.hi[i])]
        owner = [j for j, i in enumerate(members) for _ in range(self.lo[i], self.hi[i])]
        return np.array(rows, dtype=np.intp), np.array(owner, dtype=np.intp)

    def _no_worse(self, rows: _Array, beats: _Array) -> _Array:
        """Return `beats` [a, b] where also row a grows every gap at least as much as b."""
        gains = self.o_gains[rows]
        for k in range(self.npairs):
            column = gains[:, k]
            beats &= column[:, None] >= column[None, :]
        return beats

    def _drop_beaten_one_of(self) -> None:
        """Drop a one-of stage's options another candidate's option beats.

        Option A beats option B of another candidate with the same hold behaviour when it
        is no longer, grows every gap at least as much, and is shorter or sorts first by
        name: putting A in B's place never loses in the tie-break order.
        """
        beaten = np.zeros(len(self.o_cand), dtype=bool)
        for index, stage in enumerate(self.cp.stages):
            if is_set_stage(index):
                continue
            for members in self._groups(stage):
                if len(members) < 2:
                    continue
                rows, owner = self._member_rows(members)
                durations = self.o_dur[rows]
                beats = self._no_worse(rows, (durations[:, None] <= durations[None, :])
                                       & ((durations[:, None] < durations[None, :])
                                          | (owner[:, None] < owner[None, :])))
                beaten[rows[beats.any(axis=0)]] = True
        if beaten.any():
            kept = _nonzero(~beaten)
            self._set_rows(self.o_cand[kept], self.o_reps[kept], self.o_dur[kept],
                           self.o_gains[kept])

    def _find_dominators(self) -> None:
        """Record, per set-stage option row, the last earlier class member that beats it.

        If a member A earlier in B's class (so first by name) has an option no longer than
        B's that grows every gap at least as much, a sequence that skipped A and took B
        loses to the same sequence with A in B's place, so that branch is not searched.
        """
        self.dominator = np.full(len(self.o_cand), -1, dtype=np.intp)
        for classes in self.classes:
            for members in classes:
                rows, owner = self._member_rows(members)
                durations = self.o_dur[rows]
                beats = self._no_worse(rows, (durations[:, None] <= durations[None, :])
                                       & (owner[:, None] < owner[None, :]))
                self.dominator[rows] = np.where(beats, owner[:, None], -1).max(axis=0)

    def _classes(self) -> None:
        """Group set stages' candidates by hold behaviour; sum one-of stages' shortest times.

        Classes are in name order; later_min[s] is the least the one-of stages from s on
        take together.
        """
        cp = self.cp
        self.classes = [self._groups(stage) if is_set_stage(index) else []
                        for index, stage in enumerate(cp.stages)]
        count = len(cp.stages)
        self.later_min = [0] * (count + 1)
        for index in range(count - 1, -1, -1):
            self.later_min[index] = self.later_min[index + 1]
            if not is_set_stage(index):
                rows = [k for i in cp.stages[index] for k in range(self.lo[i], self.hi[i])]
                self.later_min[index] += int(self.o_dur[rows].min())

    def _grown(self, stage: int, left: int, nd: _Array, gaps: _Array,
               taken: tuple[_Rows, _Array, tuple[int, ...] | None] | None,
               ) -> tuple[_Array | None, _Array, _Array, _Array]:
        """Return per child the most a completion can make each gap, a bound on F, which
        children to keep (some completion fits, the best does not clearly cut) and the
        order to try them in. Without grown gaps (None) no pair bound was worked out.

        `stage` is the first stage not yet closed, `left` the time the parent has left.
        Children are the rows `sel` of `taken` = (table, sel, pos): at class positions
        `pos` in set stage `stage`, or (pos None) one-of options moving on to `stage`;
        without `taken`, the node itself. The bound is the pair bound's estimate or, with
        one member, the tangent plane's where that is higher.
        """
        fits = nd + self.later_min[stage] <= self.limit
        inside = taken if taken is not None and taken[2] is not None else None
        budget = np.maximum(self.limit - nd - self.later_min[stage], 0)
        tangent = self.tangent
        best_f = self.best[0] if self.best is not None else _INF
        high = best_f + best_f * _MARGIN + _TINY
        if tangent is None:
            assert self.pairs is not None
            grown = gaps + self.pairs.added(stage, budget, inside)
            estimate = order = _estimate(grown, self.m, self.r)
        else:
            # A row's cost rounded down keeps every budget cell at least the true one.
            cells = np.array([left // self.step]) if taken is None else \
                left // self.step - taken[0].cells[taken[1]]
            estimate = tangent.bound(gaps, tangent.most(stage, cells, inside))
            order = estimate.copy()
            # The pair bound only where the plane does not already cut, and once there is
            # a best to cut against; elsewhere gaps past any reach stand for "no bound".
            grown = None
            if self.pairs is None and self.visits > _PAIRS_AFTER:
                self.pairs = _Bounds(self, self.o_gains)
            open_ = _nonzero(fits & ~(estimate > high)) \
                if self.pairs is not None and self.best is not None else ()
            if len(open_) and len(open_) == len(fits):
                assert self.pairs is not None
                grown = gaps + self.pairs.added(stage, budget, inside)
                estimate = np.maximum(estimate, _estimate(grown, self.m, self.r))
            elif len(open_):
                assert self.pairs is not None
                grown = np.full_like(gaps, _FAR)
                part = None if inside is None else (inside[0], inside[1][open_], inside[2])
                grown[open_] = gaps[open_] + self.pairs.added(stage, budget[open_], part)
                estimate[open_] = np.maximum(estimate[open_],
                                             _estimate(grown[open_], self.m, self.r))
        if best_f < _INF:
            fits &= ~((estimate > high) & (estimate < _INF))
        return grown, estimate, _nonzero(fits), order

    def offer(self, f: float, d: int, names: tuple[str, ...], reps: tuple[int, ...],
              gaps: _Array) -> None:
        """Keep a complete sequence if it beats the best in the tie-break order."""
        key = (f, d, len(names), names, reps)
        if self.best is None or key < self.best:
            self.best = key
            if self.m == 1 and (self.tangent is None
                                or f < self.tangent_f * _RETANGENT):
                self._tangent_at(gaps)

    def _tangent_at(self, gaps: _Array) -> None:
        """Bound F also by its tangent plane at these gaps (see `_Plane`)."""
        with np.errstate(over="ignore"):
            weights = np.exp(gaps / -SCALE)
        f0 = float(weights.sum())
        # Huge weights would make the option scalars lose integer precision.
        if not np.isfinite(f0) or f0 <= 0.0 or f0 > 1e3:
            return
        plane = _Plane(self, gaps, weights)
        if plane.exact:
            self.tangent, self.tangent_f = plane, f0

    def _cut(self, estimate: float, grown: _Array | None, d: int, need: float) -> bool:
        """Return whether no completion of a node with this bound can beat the best.

        The estimate decides when it is clearly above or below the best F; otherwise the
        exact bound (the same integers summed in fixed order) is compared as the rule says.
        """
        best = self.best
        if best is None:
            return False
        best_f = best[0]
        slack = best_f * _MARGIN + _TINY
        if estimate < best_f - slack:
            return False
        if best_f + slack < estimate < _INF:
            return True
        # No pair bound: F's least value, 0, bounds every completion.
        bound = 0.0 if grown is None else _bound(grown.tolist(), self.m, self.r)
        return bound > best_f or (bound == best_f and d + need > best[1])

    def run(self) -> Found | None:
        """Search every executable sequence that fits, cutting by the bound."""
        if self.feasible:
            self.visit(0, self.cp.initial_hold, 0, self.gaps0, (), (), None)
        if self.best is None:
            return None
        f, d, _, names, reps = self.best
        logits = self.logits0
        zero = (0,) * len(logits)
        for name, r in zip(names, reps, strict=True):
            vec = self.evidence.get((name, r), zero)
            logits = tuple(a + b for a, b in zip(logits, vec, strict=True))
        return Found(tuple(zip(names, reps, strict=True)), f, d, logits)

    def beaten(self, stage: int, hold: str, pos: tuple[int, ...] | None, gaps: _Array, d: int,
               names: tuple[str, ...], reps: tuple[int, ...]) -> bool:
        """Return whether a node seen before with the same future beats this one.

        Nodes with the same stage, hold and class positions can be completed by the same
        suffixes. One with every gap at least as large, no longer, no more elements and
        first in the tie-break order wins with every suffix, so this node is not expanded
        (whether the other was expanded or cut: its completions all lose to the best).
        """
        key = (stage, hold, pos)
        labels = self._seen.get(key)
        if labels is None:
            labels = self._seen[key] = _Labels(self.npairs)
        return labels.beaten(gaps, (d, len(names), names, reps))

    def visit(self, stage: int, hold: str, d: int, gaps: _Array, names: tuple[str, ...],
              reps: tuple[int, ...], pos: tuple[int, ...] | None) -> None:
        """Expand one node: at a set stage `pos` says how far through each class it is."""
        cp = self.cp
        self.visits += 1
        if stage == len(cp.stages):
            self.offer(_bound(gaps.tolist(), self.m, self.r), d, names, reps, gaps)
            return
        setstage = is_set_stage(stage)
        if setstage and pos is None:
            pos = (0,) * len(self.classes[stage])
        if self.beaten(stage, hold, pos if setstage else None, gaps, d, names, reps):
            return
        if stage == len(cp.stages) - 1 and not setstage:
            self._complete(stage, hold, d, gaps, names, reps)
        elif setstage:
            assert pos is not None
            self._set_children(stage, hold, d, gaps, names, reps, pos)
        else:
            self._stage_children(stage, hold, d, gaps, names, reps)

    def _rows(self, stage: int, hold: str) -> _Rows:
        """Return (cached) the option rows a node at `stage` and `hold` may take."""
        key = (stage, hold)
        table = self._tables.get(key)
        if table is not None:
            return table
        cp = self.cp
        setstage = is_set_stage(stage)
        rows, cls, owner = self._stage_rows(stage)
        cand = self.o_cand[rows]
        links = self._links(hold)
        linked = links[0][cand] >= 0
        rows, cand = rows[linked], cand[linked]
        cost = links[0][cand] + self.o_dur[rows]
        after = links[1][cand]
        needs = self._needs[stage][after]
        gains = self.o_gains[rows]
        keep = cost + needs <= self.limit
        if setstage:
            # An option that keeps the hold at no regrasp cost and grows no gap is not
            # worth taking: the node without it is no longer and no worse.
            still = (links[0][cand] == 0) & (after == self._hold_index[hold])
            grows = gains.max(axis=1) > 0 if self.npairs else np.zeros(len(rows), dtype=bool)
            keep &= ~(still & ~grows)
        sel = _nonzero(keep)
        rows, cand = rows[sel], cand[sel]
        fields: dict[str, Any] = {}
        if setstage:
            cls_a, owner_a = cls[linked][sel], owner[linked][sel]
            fields = {"cls": cls_a, "owner": owner_a, "dominator": self.dominator[rows],
                      "cls_list": cls_a.tolist(), "owner_list": owner_a.tolist()}
        names, holds = cp.names, self._holds
        table = _Rows(hold=hold, row=rows, names=[names[i] for i in cand.tolist()],
                      reps=self.o_reps[rows].tolist(), cost=cost[sel],
                      need_list=needs[sel].tolist(), total=cost[sel] + needs[sel],
                      cells=cost[sel] // self.step,
                      after=[holds[h] for h in after[sel].tolist()], gains=gains[sel],
                      **fields)
        self._tables[key] = table
        return table

    def _stage_rows(self, stage: int) -> tuple[_Array, _Array, _Array]:
        """Return a stage's option rows (set stages: by class and member) and, for set
        stages, each row's class and position in it."""
        if is_set_stage(stage):
            members = [i for c in self.classes[stage] for i in c]
            rows, _ = self._member_rows(members)
            cls = [c for c, group in enumerate(self.classes[stage]) for i in group
                   for _ in range(self.lo[i], self.hi[i])]
            owner = [j for group in self.classes[stage] for j, i in enumerate(group)
                     for _ in range(self.lo[i], self.hi[i])]
            return rows, np.array(cls, dtype=np.intp), np.array(owner, dtype=np.intp)
        rows, _ = self._member_rows(list(self.cp.stages[stage]))
        empty = np.zeros(len(rows), dtype=np.intp)
        return rows, empty, empty

    def _links(self, hold: str) -> tuple[_Array, _Array]:
        """Return per candidate the regrasp cost from `hold` (-1: cannot follow it) and
        the index of the hold it leaves."""
        links = self._link_arrays.get(hold)
        if links is None:
            row = self.cp.connect[hold]
            index = self._hold_index
            links = (np.array([-1 if link is None else link.cost for link in row],
                              dtype=np.int64),
                     np.array([0 if link is None else index[link.after] for link in row],
                              dtype=np.intp))
            self._link_arrays[hold] = links
        return links

    def _set_children(self, stage: int, hold: str, d: int, gaps: _Array,
                      names: tuple[str, ...], reps: tuple[int, ...],
                      pos: tuple[int, ...]) -> None:
        """Visit a set-stage node's children: close the stage, or move one class on."""
        table = self._rows(stage, hold)
        assert table.cls is not None and table.owner is not None
        assert table.dominator is not None
        assert table.cls_list is not None and table.owner_list is not None
        room = self.limit - d
        # The rows that fit, are not beaten by a skipped member, and are not before the
        # class's position.
        if len(pos) == 1:
            start: Any = pos[0]
        else:
            start = np.array(pos, dtype=np.intp)[table.cls]
        sel = _nonzero((table.owner >= start) & (table.dominator < start)
                             & (table.total <= room))
        nd = d + table.cost[sel]
        ngaps = gaps + table.gains[sel]
        grown, estimate, keep, order = self._grown(stage, room, nd, ngaps, (table, sel, pos))
        # Closing the stage here: the next stage starts from this hold.
        close_grown, close_est, close_keep, close_order = self._grown(
            stage + 1, room, np.array([d], dtype=np.int64), gaps[None, :], None)
        est = [*close_est[close_keep].tolist(), *estimate[keep].tolist()]
        key = [*close_order[close_keep].tolist(), *order[keep].tolist()]
        durations = [*([d] if len(close_keep) else []), *nd[keep].tolist()]
        rows = [-1] * len(close_keep) + keep.tolist()
        close_need = self._need(stage + 1, hold, False)
        def bound(o: int) -> tuple[_Array | None, float]:
            i = rows[o]
            if i < 0:
                return None if close_grown is None else close_grown[0], close_need
            return None if grown is None else grown[i], table.need_list[int(sel[i])]

        # The closing child first among equals.
        for o in self._unpruned(est, key, durations, bound):
            i = rows[o]
            if i < 0:
                self.visit(stage + 1, hold, d, gaps, names, reps, None)
                continue
            row = int(sel[i])
            c, j = table.cls_list[row], table.owner_list[row]
            self.visit(stage, table.after[row], durations[o], ngaps[i],
                       (*names, table.names[row]), (*reps, table.reps[row]),
                       (*pos[:c], j + 1, *pos[c + 1:]))

    def _unpruned(self, est: list[float], key: list[Any], durations: list[int],
                  bound: Callable[[int], tuple[_Array | None, float]]) -> Iterator[int]:
        """Yield the children to visit, most promising first, leaving out those cut.

        Most promising first, so a good sequence is found early and cuts the rest; each
        child is judged when its turn comes, against the best found by then.
        """
        for o in sorted(range(len(est)), key=lambda o: (key[o], durations[o])):
            grown, need = bound(o)
            verdict = self._pruned(est[o], grown, durations[o], need)
            if verdict == _STOP:
                return
            if verdict == _VISIT:
                yield o

    def _pruned(self, estimate: float, grown: _Array | None, d: int, need: float) -> int:
        """Return whether to visit a child, skip it, or skip it and every later child."""
        if not self._cut(estimate, grown, d, need):
            return _VISIT
        return _STOP if self._stop(estimate) else _SKIP

    def _stop(self, estimate: float) -> bool:
        """Return whether every later child is cut too: children in order of estimate (no
        plane) have estimates not below this one."""
        if self.tangent is not None:
            return False
        assert self.best is not None
        best_f = self.best[0]
        return best_f + best_f * _MARGIN + _TINY < estimate < _INF

    def _stage_children(self, stage: int, hold: str, d: int, gaps: _Array,
                        names: tuple[str, ...], reps: tuple[int, ...]) -> None:
        """Visit an ordered stage's children: each option that fits, one stage on."""
        table = self._rows(stage, hold)
        sel = _nonzero(table.total <= self.limit - d)
        nd = d + table.cost[sel]
        ngaps = gaps + table.gains[sel]
        grown, estimate, keep, order = self._grown(stage + 1, self.limit - d, nd, ngaps,
                                                   (table, sel, None))
        est, durations = estimate[keep].tolist(), nd[keep].tolist()
        key = order[keep].tolist()
        def bound(o: int) -> tuple[_Array | None, float]:
            i = int(keep[o])
            return None if grown is None else grown[i], table.need_list[int(sel[i])]

        for o in self._unpruned(est, key, durations, bound):
            i = int(keep[o])
            row = int(sel[i])
            self.visit(stage + 1, table.after[row], durations[o], ngaps[i],
                       (*names, table.names[row]), (*reps, table.reps[row]), None)

    def _complete(self, stage: int, hold: str, d: int, gaps: _Array,
                  names: tuple[str, ...], reps: tuple[int, ...]) -> None:
        """Offer every option of the last stage that fits: each completes a sequence.

        Offering in any order keeps the least key, so they are taken by estimate and
        the rest skipped once the estimate is clearly above the best.
        """
        table = self._rows(stage, hold)
        sel = _nonzero(table.cost <= self.limit - d)
        final = gaps + table.gains[sel]
        est, durations = _estimate(final, self.m, self.r).tolist(), (d + table.cost[sel]).tolist()
        for o in sorted(range(len(est)), key=lambda o: (est[o], durations[o])):
            if self.best is not None and self._stop(est[o]):
                break
            f = _bound(final[o].tolist(), self.m, self.r)
            if self.best is not None and (f, durations[o]) > self.best[:2]:
                continue
            row = int(sel[o])
            self.offer(f, durations[o], (*names, table.names[row]), (*reps, table.reps[row]),
                       final[o])

    def _need(self, stage: int, hold: str, in_set: bool) -> float:
        """Return a lower bound on the time a node still needs."""
        if stage == len(self.cp.stages):
            return 0
        table = self.completion[stage] if in_set else (
            self.completion[stage - 1] if stage > 0 else self.completion[0])
        return table.get(hold, _INF)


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
