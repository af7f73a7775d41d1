"""Hold states, regrasps and step chaining: the one rule the planner and sim share.

Every key element starts from one of the holds it accepts (`hold_in`) and leaves a hold
(`hold_out`, or the one it started in when that is "same"). Where the hold left by one
step is not accepted by the next, one regrasp is inserted: the cheapest into an accepted
hold, ties broken by the target's name. The generator searches with this rule, writes
plans with it, and sim composes rating and familiarisation clips with it.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from planner.catalogue import Catalogue
    from planner.timings import Timings

#: The hold a sequence starts from: the object rests on the table.
INITIAL_HOLD = "none"
#: A hold_out meaning "leaves the hold it started in".
SAME = "same"


class HoldError(ValueError):
    """Steps cannot be chained: no regrasp leads into a hold the next step accepts."""


def leaves(hold_out: str, hold: str) -> str:
    """Return the hold a step with this `hold_out` leaves when started from `hold`."""
    return hold if hold_out == SAME else hold_out


def regrasp(hold: str, accepted: Collection[str],
            costs: Mapping[tuple[str, str], float]) -> tuple[float, str] | None:
    """Return (regrasp cost, starting hold) for a step accepting `accepted`, from `hold`.

    The cost is zero when `hold` is accepted; otherwise the cheapest regrasp into an
    accepted hold wins, then the target's name. None: no regrasp leads into one.
    """
    if hold in accepted:
        return (0.0, hold)
    options = sorted((costs[(hold, target)], target) for target in accepted
                     if (hold, target) in costs)
    return options[0] if options else None


def regrasp_costs(catalogue: Catalogue,
                  timings: Timings | None = None) -> dict[tuple[str, str], float]:
    """Return seconds per catalogue regrasp (all zero without timings: choose by name)."""
    return {(t.from_hold, t.to_hold):
            timings.transition(t.from_hold, t.to_hold) if timings is not None else 0.0
            for t in catalogue.transitions}


@dataclass(frozen=True)
class Step:
    """One executed step: a key element at a repetition count, or a regrasp."""

    name: str
    motion: str
    repetitions: int
    hold_in: str
    hold_out: str
    transition: bool = False


def chain(catalogue: Catalogue, steps: Sequence[tuple[str, int]],
          costs: Mapping[tuple[str, str], float], *, start: str = INITIAL_HOLD,
          regrasps: bool = True) -> tuple[Step, ...]:
    """Return (element, repetitions) steps with their holds and the regrasps they need.

    With `regrasps` False the regrasps are chosen the same way but left out: each step
    still names the hold it starts from, so whoever executes it can regrasp into it.
    """
    hold = start
    out: list[Step] = []
    for name, reps in steps:
        m = catalogue.motion(name)
        link = regrasp(hold, m.hold_in, costs)
        if link is None:
            raise HoldError(f"{m.name!r} starts from {list(m.hold_in)}, and no regrasp "
                            f"leads there from hold {hold!r}")
        target = link[1]
        if target != hold and regrasps:
            t = catalogue.transition(hold, target)
            out.append(Step(t.id, t.id, 1, hold, target, transition=True))
        out.append(Step(m.name, m.id, reps, target, m.leaves(target)))
        hold = out[-1].hold_out
    return tuple(out)
