"""Compose rating, recognition and familiarisation clips out of segments."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from planner.catalogue import DEFAULT_SEQUENCE, Catalogue, CatalogueError
from planner.common.files import did_you_mean
from planner.holds import INITIAL_HOLD, HoldError, regrasp_costs
from planner.holds import chain as chain_steps
from planner.plan import TRANSITION, Plan
from planner.timings import Timings
from planner.utilities import UtilityTable
from sim.segments import SegmentSpec

GRASP_FROM_MIDDLE, MOVE = DEFAULT_SEQUENCE


class CompositionError(ValueError):
    """A clip cannot be composed from the catalogue (unknown name, no transition)."""


@dataclass(frozen=True)
class ClipJob:
    """A clip to assemble: what the manifest says about it, and its segments in order."""

    id: str
    kind: str
    segments: tuple[SegmentSpec, ...]
    property: str | None = None
    element: str | None = None
    repetitions: int | None = None
    time_ratio: float | None = None
    plan: dict[str, Any] | None = None


def chain(catalogue: Catalogue, steps: Sequence[tuple[str, int]],
          timings: Timings | None = None) -> tuple[SegmentSpec, ...]:
    """Turn (element, repetitions) steps into segments, inserting regrasps where needed."""
    # The planner's rule, so rating clips regrasp the way planned sequences do.
    try:
        chained = chain_steps(catalogue, steps, regrasp_costs(catalogue, timings))
    except HoldError as exc:
        raise CompositionError(str(exc)) from None
    return _terminate([SegmentSpec(s.motion, s.repetitions, s.hold_in, s.hold_out,
                                   transition=s.transition) for s in chained])


def _terminate(specs: list[SegmentSpec]) -> tuple[SegmentSpec, ...]:
    """Mark the last segment as the clip's end (shows and holds the final state)."""
    last = specs[-1]
    specs[-1] = SegmentSpec(last.motion, last.repetitions, last.hold_in, last.hold_out,
                            last.transition, terminal=True)
    return tuple(specs)


def rating_steps(catalogue: Catalogue, element: str, repetitions: int) -> list[tuple[str, int]]:
    """Return the published embedding of one element in a pick-from-table and move-to-goal."""
    stage = catalogue.motion(element).stage
    if stage == "prepare":
        return [(element, repetitions), (GRASP_FROM_MIDDLE, 1), (MOVE, 1)]
    if stage == "grasp":
        return [(element, 1), (MOVE, 1)]
    if stage == "handle":
        return [(GRASP_FROM_MIDDLE, 1), (element, repetitions), (MOVE, 1)]
    return [(GRASP_FROM_MIDDLE, 1), (element, 1)]


def slug(text: str) -> str:
    """Return an id-safe form of a name (letters, digits and '-')."""
    return "-".join("".join(c if c.isalnum() else " " for c in text.lower()).split())


def check_elements(catalogue: Catalogue, names: Sequence[str]) -> list[str]:
    """Return the Table II names, failing on the first unknown one with the valid names."""
    valid = catalogue.names
    for name in names:
        if name not in valid:
            raise CompositionError(f"unknown key element {name!r}." + did_you_mean(name, valid))
    return list(names)


def rating_jobs(catalogue: Catalogue, table: UtilityTable, timings: Timings | None,
                properties: Sequence[str] | None = None, elements: Sequence[str] | None = None,
                repetitions: Sequence[int] | None = None) -> list[ClipJob]:
    """Return one rating clip per property x rated element x repetition count."""
    props = list(properties) if properties else list(table.properties)
    for p in props:
        table.elements(p)  # raises naming the valid properties
    wanted = set(check_elements(catalogue, elements)) if elements else None
    for r in repetitions or ():
        if not 1 <= r <= catalogue.max_repetitions:
            raise CompositionError(f"repetitions must be 1..{catalogue.max_repetitions}, "
                                   f"got {r}")
    jobs = []
    for prop in props:
        for name in table.elements(prop):
            m = catalogue.motion(name)
            # Defaults have utility 0 by definition; they are rated only when asked for.
            if (wanted is None and m.default) or (wanted is not None and name not in wanted):
                continue
            for reps in range(1, m.max_repetitions + 1):
                if repetitions and reps not in repetitions:
                    continue
                segs = chain(catalogue, rating_steps(catalogue, name, reps), timings)
                jobs.append(ClipJob(f"rating-{prop}-{slug(name)}-r{reps}", "rating", segs,
                                    property=prop, element=name, repetitions=reps))
    if not jobs:
        raise CompositionError("the selection names no rated clip: check --properties, "
                               "--elements and --repetitions against the utility table")
    return jobs


def plan_segments(catalogue: Catalogue, plan: Plan) -> tuple[SegmentSpec, ...]:
    """Return a plan's elements, transitions included, as segments in order.

    A plan made with transitions "none" lists no regrasp; where an element starts from
    another hold than the last one left, the regrasp into it is executed all the same.
    """
    ids = {t.id for t in catalogue.transitions}
    hold = INITIAL_HOLD
    out = []
    for i, e in enumerate(plan.elements):
        if e.hold_in != hold:
            if plan.transitions != "none":
                raise CompositionError(f"plan element {i} ({e.element}) starts from hold "
                                       f"{e.hold_in!r}, but the step before left {hold!r}")
            try:
                t = catalogue.transition(hold, e.hold_in)
            except CatalogueError as exc:
                raise CompositionError(f"plan element {i}: {exc}") from None
            out.append(SegmentSpec(t.id, 1, hold, e.hold_in, transition=True))
        if e.stage == TRANSITION:
            if e.motion not in ids:
                raise CompositionError(f"plan element {i}: unknown transition {e.motion!r}")
            out.append(SegmentSpec(e.motion, 1, e.hold_in, e.hold_out, transition=True))
            hold = e.hold_out
            continue
        try:
            m = catalogue.motion(e.motion)
        except CatalogueError as exc:
            raise CompositionError(f"plan element {i}: {exc}") from None
        if e.hold_in not in m.hold_in:
            raise CompositionError(f"plan element {i} ({m.name}) starts from hold "
                                   f"{e.hold_in!r}; it accepts {list(m.hold_in)}")
        if not 1 <= e.repetitions <= m.max_repetitions:
            raise CompositionError(f"plan element {i} ({m.name}): repetitions must be "
                                   f"1..{m.max_repetitions}, got {e.repetitions}")
        hold = m.leaves(e.hold_in)
        out.append(SegmentSpec(m.id, e.repetitions, e.hold_in, hold))
    if not out:
        raise CompositionError("the plan has no elements")
    return _terminate(out)


def ratio_label(ratio: float) -> str:
    """Return a ratio as the shortest exact text (1, 1.5)."""
    return f"{ratio:g}"


def recognition_job(catalogue: Catalogue, plan: Plan) -> ClipJob:
    """Return the recognition clip of one planned sequence."""
    segs = plan_segments(catalogue, plan)
    return ClipJob(f"recognition-{plan.property}-ratio{ratio_label(plan.time_ratio)}",
                   "recognition", segs, property=plan.property, time_ratio=plan.time_ratio,
                   plan=plan.to_dict())


def familiarisation_job(catalogue: Catalogue, timings: Timings | None) -> ClipJob:
    """Return the familiarisation clip: the default sequence."""
    segs = chain(catalogue, [(n, 1) for n in catalogue.default_sequence], timings)
    return ClipJob("familiarisation-default", "familiarisation", segs)
