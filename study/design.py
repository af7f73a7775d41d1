"""Balanced Latin squares (Williams), keyed orders and catch trials: what trial designs are made of.

Each trial type (study.trial_types) declares its own design with these pieces. The
squares balance positions of items 0..n-1; which property, time ratio or clip an item
stands for is a permutation keyed by the study's secret stimulus key, so a participant
who runs this code cannot tell what a trial shows, and every study stays exactly as
balanced as the square (a relabelling keeps every position count).
"""

from __future__ import annotations

import hashlib
import hmac
import random
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

from planner.common.method import PROPERTIES

__all__ = [
    "PROPERTIES",
    "CatchAnswer",
    "Clip",
    "Trial",
    "design_rows",
    "keyed_order",
    "ordered_properties",
    "reversal_paired_williams",
    "trial_list",
    "williams",
    "williams_rows",
    "with_catch_trials",
]

Clip = dict[str, Any]
_T = TypeVar("_T")


def williams(n: int) -> list[list[int]]:
    """Return a Williams square over 0..n-1 (n rows; for odd n, 2n with the reversed rows)."""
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


def reversal_paired_williams(n: int) -> list[list[int]]:
    """Return the n cyclic Williams rows over 0..n-1, each followed by its reverse (2n rows)."""
    # A row and its reverse put every item at positions p and n-1-p, so any even number
    # of consecutive rows gives every item the mean position (n-1)/2 exactly; walking a
    # plain Williams square by arrival order is only balanced after whole squares. The
    # 2n rows hold every ordered pair of neighbours exactly twice (for odd n they are the
    # Williams square with its reversed rows, reordered), so carryover stays balanced too.
    shifts = williams(n)[:n]
    return [order for row in shifts for order in (row, row[::-1])]


def _keyed(key: str, text: str) -> str:
    """Return HMAC-SHA256 of a text under a study's stimulus key, in hex."""
    return hmac.new(key.encode("utf-8"), text.encode("utf-8"), hashlib.sha256).hexdigest()


def keyed_order(key: str, purpose: str, items: Sequence[_T], name: Callable[[_T], str] = str,
                ) -> list[_T]:
    """Return the items in an order that only the holder of `key` can compute.

    Items are sorted by a keyed hash of their names, so the order is a pure function of
    (key, purpose, item names): it resumes identically on any worker, and each purpose
    (properties, ratios, clips) gets its own independent permutation.
    """
    return sorted(items, key=lambda item: (_keyed(key, f"{purpose}\0{name(item)}"), name(item)))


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
    #: The answer a catch trial instructs ("2" for a rating, a property for recognition).
    catch_expected: str | None = None
    #: The instruction the page shows on a catch trial, in plain words.
    catch_instruction: str | None = None


def ordered_properties(clips: Sequence[Clip]) -> list[str]:
    """Return the properties the clips show, in the published order."""
    present = {clip["property"] for clip in clips}
    return [p for p in PROPERTIES if p in present]


def trial(index: int, clip: Clip, kind: str, catch: tuple[str, str] | None = None) -> Trial:
    """Build the trial showing one clip, optionally as a catch trial (answer, instruction)."""
    expected, instruction = catch if catch is not None else (None, None)
    return Trial(
        index=index,
        clip_id=clip["id"],
        kind=kind,
        property=clip["property"],
        element=clip.get("element"),
        repetitions=clip.get("repetitions"),
        time_ratio=clip.get("time_ratio"),
        catch_expected=expected,
        catch_instruction=instruction,
    )


#: Picks a catch trial's instructed answer and its instruction for the clip it shows.
CatchAnswer = Callable[[random.Random, Clip], tuple[str, str]]


def with_catch_trials(
    ordered: list[Clip], row: int, count: int, block_field: str, answer: CatchAnswer,
    kind: str, key: str = "",
) -> list[Trial]:
    """Insert `count` catch trials into an ordered clip list and number the trials."""
    if isinstance(count, bool) or not isinstance(count, int):
        raise ValueError(f"catch_trials must be a whole number, got {count!r}")
    slots = len(ordered) - 1  # gaps between two ordinary trials: never first, never last
    if not 0 <= count <= slots:
        raise ValueError(
            f"catch_trials must be 0..{slots} for {len(ordered)} ordinary trials "
            f"(one per gap between two of them at most), got {count}"
        )
    if count == 0:
        return [trial(i, clip, kind) for i, clip in enumerate(ordered)]
    # A string seed hashes the same way in every process, so a row's list is a pure
    # function of (key, clips, row, count) and resumes identically on any worker; keyed,
    # so where the catch trials fall tells nothing the public code could predict.
    rng = random.Random(_keyed(key, f"catch trials, row {row}"))
    # One catch trial in each of `count` equal stretches of the gaps, at a place in the
    # stretch that varies by row: spread over the session, never first or last.
    gaps = [
        1 + j * slots // count + rng.randrange((j + 1) * slots // count - j * slots // count)
        for j in range(count)
    ]
    out: list[Trial] = []
    for i, clip in enumerate(ordered):
        if i in gaps:
            out.append(_catch_trial(len(out), ordered, i, block_field, rng, answer, kind))
        out.append(trial(len(out), clip, kind))
    return out


def _catch_trial(
    index: int, ordered: list[Clip], gap: int, block_field: str, rng: random.Random,
    answer: CatchAnswer, kind: str,
) -> Trial:
    """Build a catch trial for the gap before ordered[gap], showing a clip of that block."""
    before = ordered[gap - 1]
    # A clip of the block the gap closes keeps blocks contiguous; neighbours are avoided
    # so the catch trial never repeats the clip just shown or about to be shown.
    same_block = [c for c in ordered if c.get(block_field) == before.get(block_field)]
    neighbours = {before["id"], ordered[gap]["id"]}
    candidates = [c for c in same_block if c["id"] not in neighbours] or same_block
    clip = rng.choice(candidates)
    return trial(index, clip, kind, answer(rng, clip))


def design_rows(kind: str, clips: Sequence[Clip]) -> int:
    """Return the number of design rows a study of this kind over these clips has."""
    from study.trial_types import trial_type

    return trial_type(kind).rows(clips)


def trial_list(kind: str, clips: Sequence[Clip], row: int, catch_trials: int = 0,
               key: str = "") -> list[Trial]:
    """Return the ordered trials of one design row of a study keyed by `key`."""
    from study.trial_types import trial_type

    return trial_type(kind).trials(clips, row, catch_trials, key)
