"""The abstract planning problem both algorithms solve, and how sequences are scored.

A sequence is: any prepare candidates (each at most once, any order), exactly one grasp
candidate, any handle candidates (each at most once), exactly one transport candidate.
Where the hold left by one element is not in the next one's `hold_in`, the cheapest
transition from that hold to an accepted one is inserted (`planner.holds.regrasp`); if none
exists the sequence is not executable.  With `charge_transitions` False (the published
planner, which knows no holds) the same transitions are chosen but cost no time, so a
sequence's duration is the sum of its elements' times.

Ties between sequences of equal utility are broken, in this order, by: shorter duration,
fewer key elements, then the tuple of key-element names in execution order compared
lexicographically, then the tuple of repetition counts.  Utilities and durations are
compared as integers in units of 1e-9 so that ties are exact whatever the summation order.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import NamedTuple

from planner.catalogue import STAGES
from planner.holds import INITIAL_HOLD, SAME, leaves, regrasp

#: Utilities and seconds are compared in these integer units (1e-9).
SCALE = 1_000_000_000
#: Set stages allow any subset in any order; the others take exactly one candidate.
SET_STAGES = frozenset({"prepare", "handle"})


@dataclass(frozen=True)
class Candidate:
    """A key element the sequence may use, with durations and utilities per repetition."""

    name: str
    stage: str
    hold_in: tuple[str, ...]
    hold_out: str
    durations: tuple[float, ...]
    utilities: tuple[float | None, ...]


@dataclass(frozen=True)
class Problem:
    """Candidates and transition durations; the same for every time limit."""

    candidates: tuple[Candidate, ...]
    transitions: tuple[tuple[str, str, float], ...]
    initial_hold: str = INITIAL_HOLD
    #: False: transitions are still chosen by their times but add none to a sequence's.
    charge_transitions: bool = True


@dataclass(frozen=True)
class Solution:
    """A chosen sequence of (key element, repetitions) in execution order."""

    steps: tuple[tuple[str, int], ...]
    utility: int
    duration: int


class Link(NamedTuple):
    """How a candidate follows a hold: regrasp cost (units), start hold, hold it leaves."""

    cost: int
    start: str
    after: str


class Option(NamedTuple):
    """One candidate at one repetition count, in integer units."""

    repetitions: int
    utility: int
    duration: int


@dataclass(frozen=True)
class Compiled:
    """A problem indexed for fast search: candidates per stage and hold connections."""

    names: tuple[str, ...]
    stages: tuple[tuple[int, ...], ...]
    options: tuple[tuple[Option, ...], ...]
    #: connect[hold][candidate] = how the candidate follows that hold, or None.
    connect: dict[str, tuple[Link | None, ...]]
    #: leave[candidate] = hold out, or SAME.
    leave: tuple[str, ...]
    initial_hold: str
    #: accepts[candidate] = the holds it may start from.
    accepts: tuple[frozenset[str], ...] = ()


def units(value: float) -> int:
    """Return `value` in integer units of 1e-9."""
    return round(value * SCALE)


def limit_units(limit_s: float) -> int:
    """Return the time limit in units, with the 1e-9 s tolerance."""
    return units(limit_s) + 1


@lru_cache(maxsize=256)
def compile_problem(problem: Problem) -> Compiled:
    """Index a problem: options per candidate, candidates per stage, hold connections."""
    cands = problem.candidates
    options = []
    for c in cands:
        # units() inlined: a large catalogue has thousands of options.
        durations = c.durations
        options.append(tuple([Option(k + 1, round(u * SCALE), round(durations[k] * SCALE))
                              for k, u in enumerate(c.utilities)
                              if u is not None and k < len(durations)]))
    stages = tuple(tuple(i for i, c in enumerate(cands) if c.stage == s and options[i])
                   for s in STAGES)
    holds = {problem.initial_hold}
    for c in cands:
        holds.update(c.hold_in)
        if c.hold_out != SAME:
            holds.add(c.hold_out)
    for a, b, _ in problem.transitions:
        holds.update((a, b))
    cost = {(a, b): units(d) for a, b, d in problem.transitions}
    connect: dict[str, tuple[Link | None, ...]] = {}
    seconds = {(a, b): d for a, b, d in problem.transitions}
    for h in holds:
        # Candidates share hold behaviour (a large catalogue has many variants of each).
        links: dict[tuple[tuple[str, ...], str], Link | None] = {}
        row: list[Link | None] = []
        for c in cands:
            key = (c.hold_in, c.hold_out)
            if key not in links:
                link = regrasp(h, c.hold_in, seconds)
                if link is None:
                    links[key] = None
                else:
                    start = link[1]
                    charged = cost[(h, start)] if start != h and problem.charge_transitions \
                        else 0
                    links[key] = Link(charged, start, leaves(c.hold_out, start))
            row.append(links[key])
        connect[h] = tuple(row)
    return Compiled(names=tuple(c.name for c in cands), stages=stages,
                    options=tuple(options), connect=connect,
                    leave=tuple(c.hold_out for c in cands), initial_hold=problem.initial_hold,
                    accepts=tuple(frozenset(c.hold_in) for c in cands))


def is_set_stage(index: int) -> bool:
    """Return whether stage `index` allows any subset rather than exactly one."""
    return STAGES[index] in SET_STAGES


def evaluate(problem: Problem, steps: Sequence[tuple[str, int]]) -> tuple[int, int] | None:
    """Return (utility, duration) in units of an executable sequence, else None."""
    cp = compile_problem(problem)
    index = {n: i for i, n in enumerate(cp.names)}
    hold, u, d = cp.initial_hold, 0, 0
    for name, reps in steps:
        i = index[name]
        link = cp.connect.get(hold, ())[i] if hold in cp.connect else None
        if link is None:
            return None
        opt = next((o for o in cp.options[i] if o.repetitions == reps), None)
        if opt is None:
            return None
        u, d = u + opt.utility, d + link.cost + opt.duration
        hold = link.after
    return u, d
