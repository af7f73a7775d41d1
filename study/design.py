"""Balanced Latin squares (Williams) and the per-row trial lists of every study kind.

Each study kind declares its design as data: a function giving the number of design
rows for a clip set and a function giving one row's ordered trials. `design_rows` and
`trial_list` look the kind up in `DESIGNS`, so adding a kind adds an entry, not a branch.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import random
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from planner.common.method import PROPERTIES, RATING_SCALE

__all__ = [
    "ELEMENT_RECOGNITION",
    "NONE_CHOICE",
    "balance_unit",
    "DESIGNS",
    "KINDS",
    "PROPERTIES",
    "KindDesign",
    "Trial",
    "design_rows",
    "element_recognition_balance_unit",
    "element_recognition_choices",
    "element_recognition_rows",
    "element_recognition_trials",
    "kind_design",
    "mirrored_williams",
    "rating_balance_unit",
    "rating_rows",
    "rating_trials",
    "recognition_balance_unit",
    "recognition_choices",
    "recognition_rows",
    "recognition_trials",
    "trial_list",
    "williams",
    "williams_rows",
]

Clip = dict[str, Any]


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


def mirrored_williams(n: int) -> list[list[int]]:
    """Return the n cyclic Williams rows over 0..n-1, each followed by its reverse (2n rows)."""
    # A row and its reverse put every item at positions p and n-1-p, so any even number
    # of consecutive rows gives every item the mean position (n-1)/2 exactly; walking a
    # plain Williams square by arrival order is only balanced after whole squares. The
    # 2n rows hold every ordered pair of neighbours exactly twice (for odd n they are the
    # Williams square with its mirrors, reordered), so carryover stays balanced too.
    shifts = williams(n)[:n]
    return [order for row in shifts for order in (row, row[::-1])]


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


def _ordered_properties(clips: Sequence[Clip]) -> list[str]:
    """Return the properties the clips show, in the published order."""
    present = {clip["property"] for clip in clips}
    return [p for p in PROPERTIES if p in present]


def _trial(index: int, clip: Clip, catch: tuple[str, str] | None = None) -> Trial:
    """Build the trial showing one clip, optionally as a catch trial (answer, instruction)."""
    expected, instruction = catch if catch is not None else (None, None)
    return Trial(
        index=index,
        clip_id=clip["id"],
        kind=clip["kind"],
        property=clip["property"],
        element=clip.get("element"),
        repetitions=clip.get("repetitions"),
        time_ratio=clip.get("time_ratio"),
        catch_expected=expected,
        catch_instruction=instruction,
    )


def _scrambled(clip: Clip) -> str:
    """Return a fixed, name-derived sort key that scatters a block's clips."""
    return hashlib.sha256(str(clip["id"]).encode("utf-8")).hexdigest()


def _rating_blocks(clips: Sequence[Clip]) -> tuple[list[str], dict[str, list[Clip]]]:
    """Group rating clips into one block per property, each in a fixed base order."""
    props = _ordered_properties(clips)
    # The squares permute a base order. Sorted by element and repetitions, the zig-zag
    # would keep an element's repetitions two places apart and in monotone order
    # (1->4 or 4->1) in most rows; a fixed scramble of the names breaks that pattern
    # while the order stays a pure function of the clip set.
    blocks = {
        p: sorted((c for c in clips if c["property"] == p), key=lambda c: (_scrambled(c), c["id"]))
        for p in props
    }
    return props, blocks


def rating_rows(clips: Sequence[Clip]) -> int:
    """Return the number of design rows of a rating study over these clips."""
    props, blocks = _rating_blocks(clips)
    prop_rows = williams_rows(len(props))
    longest = max(2 * len(block) for block in blocks.values())
    # Row r takes property row r mod prop_rows and block-square row r mod 2n, so the
    # first arrivals walk every block's square from its start. A whole period would be
    # the least common multiple of all sizes (millions of rows for the full rating set),
    # so the design has the smallest multiple of the property square that covers the
    # longest block square: block order is balanced after every whole number of
    # property squares, and positions within blocks after every even number of rows.
    return prop_rows * math.ceil(longest / prop_rows)


def rating_balance_unit(clips: Sequence[Clip]) -> int:
    """Return the arrival count whose multiples put every block and clip at mean position 0.5."""
    # Block order is balanced after every whole property square, which is even, and
    # positions within blocks after every even number of arrivals.
    return williams_rows(len(_ordered_properties(clips)))


def rating_trials(clips: Sequence[Clip], row: int, catch_trials: int = 0) -> list[Trial]:
    """Return the ordered trials of one rating design row: one block per property."""
    props, blocks = _rating_blocks(clips)
    row %= rating_rows(clips)
    prop_square = williams(len(props))
    ordered: list[Clip] = []
    for p_index in prop_square[row % len(prop_square)]:
        block = blocks[props[p_index]]
        square = mirrored_williams(len(block))
        ordered += [block[i] for i in square[row % len(square)]]
    return _with_catch_trials(ordered, row, catch_trials, "property", _rating_catch)


def _recognition_grid(clips: Sequence[Clip]) -> tuple[list[float], list[str]]:
    """Return the sorted time ratios and properties of a recognition clip set."""
    ratios = sorted({float(c["time_ratio"]) for c in clips})
    return ratios, _ordered_properties(clips)


def recognition_rows(clips: Sequence[Clip]) -> int:
    """Return the number of design rows of a recognition study over these clips."""
    ratios, props = _recognition_grid(clips)
    return math.lcm(williams_rows(len(ratios)), williams_rows(len(props)))


def recognition_balance_unit(clips: Sequence[Clip]) -> int:
    """Return the arrival count whose multiples put every block and clip at mean position 0.5."""
    return recognition_rows(clips)


def recognition_trials(clips: Sequence[Clip], row: int, catch_trials: int = 0) -> list[Trial]:
    """Return the ordered trials of one recognition design row: one block per time ratio."""
    ratios, props = _recognition_grid(clips)
    row %= recognition_rows(clips)
    by_cell = {(float(c["time_ratio"]), c["property"]): c for c in clips}
    missing = [f"{p} at ratio {r:g}" for r in ratios for p in props if (r, p) not in by_cell]
    if missing:
        raise ValueError(
            "a recognition design needs one clip per property and time ratio; missing: "
            + ", ".join(missing)
        )
    ratio_square = williams(len(ratios))
    prop_square = williams(len(props))
    ordered: list[Clip] = []
    for position, r_index in enumerate(ratio_square[row % len(ratio_square)]):
        # Shift the property row with the block's position so one participant
        # meets a different property order in every ratio block.
        prop_row = prop_square[(row + position) % len(prop_square)]
        ordered += [by_cell[(ratios[r_index], props[p])] for p in prop_row]
    return _with_catch_trials(ordered, row, catch_trials, "time_ratio", _recognition_catch)


def _rating_catch(rng: random.Random, clip: Clip) -> tuple[str, str]:
    """Pick the instructed rating of a catch trial and its instruction."""
    # Neutral 0 is left out: it is what an unsure or inattentive answer looks like.
    value = rng.choice([v for v in RATING_SCALE if v != 0])
    return str(value), (
        f"Attention check: whatever the video shows, answer {value:+d} for this clip."
    )


def _recognition_catch(rng: random.Random, clip: Clip) -> tuple[str, str]:
    """Pick the instructed property of a catch trial and its instruction."""
    # Never the property the clip shows, so answering from the video fails the check.
    choice = rng.choice([p for p in recognition_choices() if p != clip["property"]])
    return choice, f'Attention check: whatever the video shows, choose "{choice}" for this clip.'


CatchAnswer = Callable[[random.Random, Clip], tuple[str, str]]

#: The kind name of element-recognition studies and of their trials (CONTRACTS C11).
ELEMENT_RECOGNITION = "element-recognition"
#: The answer meaning that the clip conveyed none of the eight properties.
NONE_CHOICE = "none"


def element_recognition_choices() -> list[str]:
    """Return the answers offered in an element-recognition study: the eight, then none."""
    return [*PROPERTIES, NONE_CHOICE]


def _element_base(clips: Sequence[Clip]) -> list[Clip]:
    """Return the rating clips in the fixed scrambled base order the square permutes."""
    # One block over every clip, never blocks by property as in a rating study: there the
    # question names the property, here it is the answer, and a run of clips sharing it
    # would give it away. The scramble keeps one element's repetitions from sitting a
    # fixed distance apart in monotone order, as it does for the rating blocks.
    return sorted(clips, key=lambda c: (_scrambled(c), c["id"]))


def element_recognition_rows(clips: Sequence[Clip]) -> int:
    """Return the number of design rows of an element-recognition study over these clips."""
    return 2 * len(clips)


def element_recognition_balance_unit(clips: Sequence[Clip]) -> int:
    """Return the arrival count whose multiples put every clip at mean position 0.5."""
    # Each row is followed by its reverse (mirrored_williams): two arrivals balance.
    return 2


def _element_catch(rng: random.Random, clip: Clip) -> tuple[str, str]:
    """Pick the instructed answer of an element-recognition catch trial and its instruction."""
    # As in recognition: never the clip's own property, so answering from the video fails.
    choice = rng.choice([c for c in element_recognition_choices() if c != clip["property"]])
    shown = "none of these" if choice == NONE_CHOICE else choice
    return choice, f'Attention check: whatever the video shows, choose "{shown}" for this clip.'


def element_recognition_trials(clips: Sequence[Clip], row: int, catch_trials: int = 0
                               ) -> list[Trial]:
    """Return the ordered trials of one element-recognition design row."""
    base = _element_base(clips)
    square = mirrored_williams(len(base))
    ordered = [base[i] for i in square[row % len(square)]]
    trials = _with_catch_trials(ordered, row, catch_trials, "kind", _element_catch)
    # The clips are rating clips; the trials are this kind's, which is what the answer
    # stores and the export and the bots look the trial type up by.
    return [dataclasses.replace(t, kind=ELEMENT_RECOGNITION) for t in trials]


def _with_catch_trials(
    ordered: list[Clip], row: int, count: int, block_field: str, answer: CatchAnswer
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
        return [_trial(i, clip) for i, clip in enumerate(ordered)]
    # A string seed hashes the same way in every process, so a row's list is a pure
    # function of (clips, row, count) and resumes identically on any worker.
    rng = random.Random(f"propcomm catch trials, row {row}")
    # One catch trial in each of `count` equal stretches of the gaps, at a place in the
    # stretch that varies by row: spread over the session, never first or last.
    gaps = [
        1 + j * slots // count + rng.randrange((j + 1) * slots // count - j * slots // count)
        for j in range(count)
    ]
    out: list[Trial] = []
    for i, clip in enumerate(ordered):
        if i in gaps:
            out.append(_catch_trial(len(out), ordered, i, block_field, rng, answer))
        out.append(_trial(len(out), clip))
    return out


def _catch_trial(
    index: int, ordered: list[Clip], gap: int, block_field: str, rng: random.Random,
    answer: CatchAnswer,
) -> Trial:
    """Build a catch trial for the gap before ordered[gap], showing a clip of that block."""
    before = ordered[gap - 1]
    # A clip of the block the gap closes keeps blocks contiguous; neighbours are avoided
    # so the catch trial never repeats the clip just shown or about to be shown.
    same_block = [c for c in ordered if c[block_field] == before[block_field]]
    neighbours = {before["id"], ordered[gap]["id"]}
    candidates = [c for c in same_block if c["id"] not in neighbours] or same_block
    clip = rng.choice(candidates)
    return _trial(index, clip, answer(rng, clip))


@dataclass(frozen=True)
class KindDesign:
    """How one study kind orders its trials: rows for a clip set, and one row's trials."""

    rows: Callable[[Sequence[Clip]], int]
    trials: Callable[..., list[Trial]]
    #: The clip field whose value is constant within a block of trials.
    block: str
    #: The arrival count whose multiples give every block a mean position of 0.5 in the
    #: session and every clip 0.5 in its block (it divides the number of rows).
    balance_unit: Callable[[Sequence[Clip]], int]


#: The design of every study kind, looked up by kind name.
DESIGNS: dict[str, KindDesign] = {
    "rating": KindDesign(
        rows=rating_rows, trials=rating_trials, block="property",
        balance_unit=rating_balance_unit,
    ),
    "recognition": KindDesign(
        rows=recognition_rows, trials=recognition_trials, block="time_ratio",
        balance_unit=recognition_balance_unit,
    ),
    ELEMENT_RECOGNITION: KindDesign(
        rows=element_recognition_rows, trials=element_recognition_trials, block="kind",
        balance_unit=element_recognition_balance_unit,
    ),
}

KINDS: tuple[str, ...] = tuple(DESIGNS)


def kind_design(kind: str) -> KindDesign:
    """Return the design of a study kind, naming the valid kinds on a miss."""
    design = DESIGNS.get(kind)
    if design is None:
        raise ValueError(f"unknown study kind {kind!r}; valid kinds: {', '.join(KINDS)}")
    return design


def design_rows(kind: str, clips: Sequence[Clip]) -> int:
    """Return the number of design rows a study of this kind over these clips has."""
    return kind_design(kind).rows(clips)


def balance_unit(kind: str, clips: Sequence[Clip]) -> int:
    """Return the arrival count whose multiples put every block and clip at mean position 0.5."""
    return kind_design(kind).balance_unit(clips)


def trial_list(kind: str, clips: Sequence[Clip], row: int, catch_trials: int = 0) -> list[Trial]:
    """Return the ordered trials of one design row, with `catch_trials` catch trials."""
    return kind_design(kind).trials(clips, row, catch_trials)


def recognition_choices(clips: Sequence[Clip] | None = None) -> list[str]:
    """Return the properties offered as answers in a recognition study (always all eight)."""
    # As published, any of the eight properties may be attributed to any demonstration,
    # even when a study shows only some of them: the unshown ones stay as distractors.
    # `clips` is ignored; it stays only so callers that still pass it keep working.
    del clips
    return list(PROPERTIES)
