"""The recognition design: one block per time ratio, each showing every property once."""

from __future__ import annotations

import math
import random
from collections.abc import Sequence
from typing import Any

from planner.common.method import PROPERTIES
from study.design import (
    Clip,
    Trial,
    keyed_order,
    ordered_properties,
    williams,
    williams_rows,
    with_catch_trials,
)

KIND = "recognition"


def choices() -> list[str]:
    """Return the properties offered as answers in a recognition study (always all eight)."""
    # As published, any of the eight properties may be attributed to any demonstration,
    # even when a study shows only some of them: the unshown ones stay as distractors.
    return list(PROPERTIES)


def _grid(clips: Sequence[Clip]) -> tuple[list[float], list[str]]:
    """Return the sorted time ratios and properties of a recognition clip set."""
    return sorted({float(c["time_ratio"]) for c in clips}), ordered_properties(clips)


def rows(clips: Sequence[Clip]) -> int:
    """Return the number of design rows of a recognition study over these clips."""
    ratios, props = _grid(clips)
    return math.lcm(williams_rows(len(ratios)), williams_rows(len(props)))


def balance_unit(clips: Sequence[Clip]) -> int:
    """Return the arrival count whose multiples balance blocks and clips: a whole period."""
    return rows(clips)


def trials(clips: Sequence[Clip], row: int, catch_trials: int = 0, key: str = "") -> list[Trial]:
    """Return the ordered trials of one recognition design row: one block per time ratio."""
    ratios, props = _grid(clips)
    row %= rows(clips)
    by_cell = {(float(c["time_ratio"]), c["property"]): c for c in clips}
    missing = [f"{p} at ratio {r:g}" for r in ratios for p in props if (r, p) not in by_cell]
    if missing:
        raise ValueError(
            "a recognition design needs one clip per property and time ratio; missing: "
            + ", ".join(missing)
        )
    # Which ratio and which property each square position stands for is the study's secret.
    ratios = keyed_order(key, "time ratios", ratios, name=lambda r: f"{r:g}")
    props = keyed_order(key, "properties", props)
    ratio_square = williams(len(ratios))
    prop_square = williams(len(props))
    ordered: list[Clip] = []
    for position, r_index in enumerate(ratio_square[row % len(ratio_square)]):
        # Shift the property row with the block's position so one participant
        # meets a different property order in every ratio block.
        prop_row = prop_square[(row + position) % len(prop_square)]
        ordered += [by_cell[(ratios[r_index], props[p])] for p in prop_row]
    return with_catch_trials(ordered, row, catch_trials, "time_ratio", catch, KIND, key)


def catch(rng: random.Random, clip: Clip) -> tuple[str, str]:
    """Pick the instructed property of a catch trial and its instruction."""
    # Never the property the clip shows, so answering from the video fails the check.
    choice = rng.choice([p for p in choices() if p != clip["property"]])
    return choice, f'Attention check: whatever the video shows, choose "{choice}" for this clip.'


def render_set(ratios: Sequence[float] | None, utilities: str | None) -> list[Any]:
    """Return the recognition-set clip jobs: the planned sequence per property x ratio."""
    from planner.catalogue import load_catalogue
    from planner.common.method import DEFAULT_RATIOS
    from planner.generator import plan_sequence
    from planner.timings import load_timings
    from planner.utilities import load_utilities
    from sim.clips import recognition_job

    catalogue = load_catalogue()
    timings = load_timings()
    table = load_utilities(utilities, catalogue)
    return [
        recognition_job(catalogue, plan_sequence(prop, ratio, catalogue=catalogue,
                                                 timings=timings, utilities=table))
        for prop in table.properties
        for ratio in (ratios or DEFAULT_RATIOS)
    ]
