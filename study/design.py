"""Balanced Latin squares (Williams) and the per-row trial lists of both study kinds."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

#: The eight property categories of the method, in the published order.
PROPERTIES: tuple[str, ...] = (
    "hot",
    "cold",
    "heavy",
    "light",
    "slippery",
    "sticky",
    "fragile",
    "smelly",
)

KINDS: tuple[str, ...] = ("rating", "recognition")


def williams(n: int) -> list[list[int]]:
    """Return a Williams square over items 0..n-1 (n rows, or 2n with mirrors for odd n)."""
    if n < 1:
        raise ValueError(f"a Latin square needs at least one item, got {n}")
    first: list[int] = [0]
    low, high = 1, n - 1
    # Zig-zag 0, 1, n-1, 2, n-2, ...: every difference occurs once, which is what
    # gives first-order carryover balance once the row is shifted cyclically.
    while len(first) < n:
        first.append(low)
        low += 1
        if len(first) < n:
            first.append(high)
            high -= 1
    rows = [[(item + shift) % n for item in first] for shift in range(n)]
    if n % 2 == 1:
        rows += [list(reversed(row)) for row in rows]
    return rows


def williams_rows(n: int) -> int:
    """Return how many rows the Williams square over n items has."""
    return n if n % 2 == 0 else 2 * n


@dataclass(frozen=True)
class Trial:
    """One trial of a participant's list: which clip, and what is asked about it."""

    index: int
    clip_id: str
    kind: str
    property: str
    element: str | None
    repetitions: int | None
    time_ratio: float | None


def _ordered_properties(clips: Sequence[dict[str, Any]]) -> list[str]:
    """Return the properties the clips show, in the published order."""
    present = {clip["property"] for clip in clips}
    return [p for p in PROPERTIES if p in present]


def _trial(index: int, clip: dict[str, Any]) -> Trial:
    """Build the trial showing one clip."""
    return Trial(
        index=index,
        clip_id=clip["id"],
        kind=clip["kind"],
        property=clip["property"],
        element=clip.get("element"),
        repetitions=clip.get("repetitions"),
        time_ratio=clip.get("time_ratio"),
    )


def _rating_blocks(clips: Sequence[dict[str, Any]]) -> tuple[list[str], dict[str, list[dict]]]:
    """Group rating clips into one block per property, each in a fixed base order."""
    props = _ordered_properties(clips)
    blocks = {
        p: sorted(
            (c for c in clips if c["property"] == p),
            key=lambda c: (c.get("element") or "", c.get("repetitions") or 0, c["id"]),
        )
        for p in props
    }
    return props, blocks


def _recognition_grid(clips: Sequence[dict[str, Any]]) -> tuple[list[float], list[str]]:
    """Return the sorted time ratios and properties of a recognition clip set."""
    ratios = sorted({float(c["time_ratio"]) for c in clips})
    return ratios, _ordered_properties(clips)


def design_rows(kind: str, clips: Sequence[dict[str, Any]]) -> int:
    """Return the number of design rows a study of this kind over these clips has."""
    if kind == "rating":
        props, _ = _rating_blocks(clips)
        # Block order carries the balance across rows; within a block the clip order
        # walks the block's own square row by row (a partially balanced design, as
        # published), since the least common multiple of all block squares is huge.
        return williams_rows(len(props))
    if kind == "recognition":
        ratios, props = _recognition_grid(clips)
        return math.lcm(williams_rows(len(ratios)), williams_rows(len(props)))
    raise ValueError(f"unknown study kind {kind!r}; valid kinds: {', '.join(KINDS)}")


def trial_list(kind: str, clips: Sequence[dict[str, Any]], row: int) -> list[Trial]:
    """Return the ordered trials of one design row."""
    if kind == "rating":
        props, blocks = _rating_blocks(clips)
        prop_square = williams(len(props))
        ordered: list[dict[str, Any]] = []
        for p_index in prop_square[row % len(prop_square)]:
            block = blocks[props[p_index]]
            block_square = williams(len(block))
            ordered += [block[i] for i in block_square[row % len(block_square)]]
        return [_trial(i, clip) for i, clip in enumerate(ordered)]
    if kind == "recognition":
        ratios, props = _recognition_grid(clips)
        by_cell = {(float(c["time_ratio"]), c["property"]): c for c in clips}
        ratio_square = williams(len(ratios))
        prop_square = williams(len(props))
        ordered = []
        for position, r_index in enumerate(ratio_square[row % len(ratio_square)]):
            # Shift the property row with the block's position so one participant
            # meets a different property order in every ratio block.
            prop_row = prop_square[(row + position) % len(prop_square)]
            ordered += [by_cell[(ratios[r_index], props[p])] for p in prop_row]
        return [_trial(i, clip) for i, clip in enumerate(ordered)]
    raise ValueError(f"unknown study kind {kind!r}; valid kinds: {', '.join(KINDS)}")


def recognition_choices(clips: Sequence[dict[str, Any]]) -> list[str]:
    """Return the properties offered as answers in a recognition study (always all eight)."""
    # As published, any of the eight properties may be attributed to any demonstration,
    # even when a study shows only some of them: the unshown ones stay as distractors.
    del clips
    return list(PROPERTIES)
