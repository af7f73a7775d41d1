"""The rating design: one block per property, each a reversal-paired Williams square."""

from __future__ import annotations

import math
import random
from collections.abc import Collection, Sequence
from typing import Any

from planner.common.method import RATING_SCALE
from study.design import (
    Clip,
    Trial,
    keyed_order,
    ordered_properties,
    reversal_paired_williams,
    williams,
    williams_rows,
    with_catch_trials,
)

KIND = "rating"


def blocks(clips: Sequence[Clip], key: str = "") -> tuple[list[str], dict[str, list[Clip]]]:
    """Group rating clips into one block per property, each in the study's keyed base order."""
    props = keyed_order(key, "properties", ordered_properties(clips))
    # The squares permute a base order. Sorted by element and repetitions, the zig-zag
    # would keep an element's repetitions two places apart and in monotone order
    # (1->4 or 4->1) in most rows; the keyed order breaks that pattern.
    grouped = {
        p: keyed_order(key, "clips", [c for c in clips if c["property"] == p],
                       name=lambda c: str(c["id"]))
        for p in props
    }
    return props, grouped


def rows(clips: Sequence[Clip]) -> int:
    """Return the number of design rows of a rating study over these clips."""
    props, grouped = blocks(clips)
    prop_rows = williams_rows(len(props))
    longest = max(2 * len(block) for block in grouped.values())
    # Row r takes property row r mod prop_rows and block-square row r mod 2n, so the
    # first arrivals walk every block's square from its start. A whole period would be
    # the least common multiple of all sizes (millions of rows for the full rating set),
    # so the design has the smallest multiple of the property square that covers the
    # longest block square: block order is balanced after every whole number of
    # property squares, and positions within blocks after every even number of rows.
    return prop_rows * math.ceil(longest / prop_rows)


def balance_unit(clips: Sequence[Clip]) -> int:
    """Return the arrival count whose multiples put every block and clip at mean position 0.5."""
    # Block order is balanced after every whole property square, which is even, and
    # positions within blocks after every even number of arrivals.
    return williams_rows(len(ordered_properties(clips)))


def trials(clips: Sequence[Clip], row: int, catch_trials: int = 0, key: str = "",
           chosen: Collection[str] | None = None) -> list[Trial]:
    """Return the ordered trials of one rating design row: one block per property.

    With `chosen` (an adaptive participant's clip ids) the row's order is kept and
    restricted to those clips: blocks in the row's property order, each block's clips in
    the row's reversal-paired Williams order of the whole block.
    """
    props, grouped = blocks(clips, key)
    row %= rows(clips)
    if chosen is not None:
        chosen = frozenset(chosen)
        unknown = chosen - {str(c["id"]) for c in clips}
        if unknown:
            raise ValueError(f"chosen clips not in the study: {', '.join(sorted(unknown))}")
    prop_square = williams(len(props))
    ordered: list[Clip] = []
    for p_index in prop_square[row % len(prop_square)]:
        block = grouped[props[p_index]]
        square = reversal_paired_williams(len(block))
        ordered += [block[i] for i in square[row % len(square)]
                    if chosen is None or str(block[i]["id"]) in chosen]
    return with_catch_trials(ordered, row, catch_trials, "property", catch, KIND, key)


def catch(rng: random.Random, clip: Clip) -> tuple[str, str]:
    """Pick the instructed rating of a catch trial and its instruction."""
    # Neutral 0 is left out: it is what an unsure or inattentive answer looks like.
    value = rng.choice([v for v in RATING_SCALE if v != 0])
    return str(value), (
        f"Attention check: whatever the video shows, answer {value:+d} for this clip."
    )


def render_set(ratios: Sequence[float] | None, utilities: str | None) -> list[Any]:
    """Return the rating-set clip jobs: one per property x key element x repetitions."""
    from planner.catalogue import load_catalogue
    from planner.timings import load_timings
    from planner.utilities import load_utilities
    from sim.clips import rating_jobs

    if ratios:
        raise ValueError("--ratios applies to recognition clips only")
    catalogue = load_catalogue()
    return rating_jobs(catalogue, load_utilities(utilities, catalogue), load_timings())
