"""Best sequences under many utility draws at once, for value of information and stability.

Which sequences are executable and how long they take does not depend on utilities, so
every executable sequence that fits the longest limit is enumerated once per problem.
Sequences using the same (key element, repetitions) options have the same utility under
every draw; of those only the one first in the planner's tie-break order (shorter, fewer
elements, names, repetitions) can win, so one row per option set is kept. Rows are sorted
in that order, which starts with duration, so the rows fitting a limit are a prefix, and
the first row of highest utility within it is the planner's answer. Utilities are summed
in the planner's integer units (1e-9) held in float64, where sums of a few options are
exact, so ties resolve exactly as `exact.solve` and `dfs.solve` resolve them.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from planner.generator.dfs import Step, TieBreak, each_fit, tie_break
from planner.generator.problem import SCALE, Compiled, Problem, compile_problem, limit_units

#: More rows than this means a catalogue too large to enumerate; plan per draw instead.
MAX_SEQUENCES = 500_000
#: Draws scored per block, so the (draws x sequences) matrix stays small.
BLOCK = 512

@dataclass(frozen=True)
class SequenceSet:
    """Every distinct executable option set fitting a limit, in the planner's tie-break order."""

    #: (key element, repetitions) of each utility column.
    columns: tuple[tuple[str, int], ...]
    #: Each row's sequence in execution order.
    steps: tuple[tuple[tuple[str, int], ...], ...]
    #: Each row's duration in units of 1e-9 s, rising.
    durations: np.ndarray[Any, np.dtype[np.int64]]
    #: incidence[row, column] = 1 where the row uses that option.
    incidence: np.ndarray[Any, np.dtype[np.float64]]
    limit: int

    def fitting(self, limit_s: float) -> int:
        """Return how many rows fit `limit_s` seconds (a prefix of the rows)."""
        limit = limit_units(limit_s)
        if limit > self.limit:
            raise ValueError(f"limit {limit_s:.3f} s is beyond the {self.limit / SCALE:.3f} s "
                             f"these sequences were enumerated for")
        return int(np.searchsorted(self.durations, limit, side="right"))

    def column_index(self) -> dict[tuple[str, int], int]:
        """Return the column of each (key element, repetitions)."""
        return {c: i for i, c in enumerate(self.columns)}

    def point(self, rows: Mapping[str, Sequence[float | None]]) -> np.ndarray[Any, Any]:
        """Return a table's utilities as one row of columns (a missing entry counts 0)."""
        out = np.zeros(len(self.columns))
        for j, (name, reps) in enumerate(self.columns):
            values = rows.get(name, ())
            value = values[reps - 1] if reps <= len(values) else None
            out[j] = 0.0 if value is None else float(value)
        return out

    def best(self, utilities: np.ndarray[Any, Any],
             limits_s: Sequence[float]) -> np.ndarray[Any, np.dtype[np.intp]]:
        """Return, per draw (row of `utilities`) and limit, the best row (-1: nothing fits)."""
        draws = np.atleast_2d(np.asarray(utilities, dtype=np.float64))
        if draws.shape[1] != len(self.columns):
            raise ValueError(f"utility draws have {draws.shape[1]} columns; these sequences "
                             f"have {len(self.columns)} options")
        fits = [self.fitting(s) for s in limits_s]
        out = np.full((len(draws), len(fits)), -1, dtype=np.intp)
        widest = max(fits, default=0)
        if widest == 0:
            return out
        scores_of = self.incidence[:widest].T
        for start in range(0, len(draws), BLOCK):
            block = np.rint(draws[start:start + BLOCK] * SCALE) @ scores_of
            for j, n in enumerate(fits):
                if n:
                    # argmax returns the first maximum: the tie-break winner.
                    out[start:start + BLOCK, j] = np.argmax(block[:, :n], axis=1)
        return out


def _walk(cp: Compiled, limit: int) -> list[TieBreak]:
    """Return the tie-break key of each option set's first executable sequence that fits."""
    # An option set is keyed by its steps: a candidate's option is fixed by its repetitions.
    found: dict[frozenset[Step], TieBreak] = {}

    def take(_: int, d: int, steps: tuple[Step, ...]) -> None:
        options = frozenset(steps)
        old = found.get(options)
        # The same option set has the same length, so a longer duration cannot come first.
        if old is not None and d > old[0]:
            return
        key = tie_break(cp, d, steps)
        if old is None or key < old:
            found[options] = key
            if len(found) > MAX_SEQUENCES:
                raise ValueError(f"over {MAX_SEQUENCES} executable sequences fit "
                                 f"{limit / SCALE:.3f} s; plan draws one by one instead")

    each_fit(cp, limit, take)
    return sorted(found.values())


def enumerate_sequences(problem: Problem, limit_s: float) -> SequenceSet:
    """Return every distinct executable option set of `problem` fitting `limit_s` seconds."""
    cp = compile_problem(problem)
    limit = limit_units(limit_s)
    found = _walk(cp, limit)
    columns = tuple((cp.names[i], o.repetitions) for i, opts in enumerate(cp.options)
                    for o in opts)
    index = {c: j for j, c in enumerate(columns)}
    incidence = np.zeros((len(found), len(columns)))
    steps = []
    for row, (_, _, names, reps) in enumerate(found):
        step = tuple(zip(names, reps, strict=True))
        steps.append(step)
        for s in step:
            incidence[row, index[s]] = 1.0
    durations = np.array([key[0] for key in found], dtype=np.int64)
    return SequenceSet(columns, tuple(steps), durations, incidence, limit)
