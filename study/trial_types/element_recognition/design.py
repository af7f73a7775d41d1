"""The element-recognition design: every rating clip once, in a reversal-paired Williams square."""

from __future__ import annotations

import random
from collections.abc import Sequence
from typing import Any

from planner.common.method import PROPERTIES
from study.design import Clip, Trial, keyed_order, reversal_paired_williams, with_catch_trials

#: The kind name of element-recognition studies and of their trials.
KIND = "element-recognition"
#: The answer meaning that the clip conveyed none of the eight properties.
NONE_CHOICE = "none"
#: How the page words the "none" answer.
NONE_LABEL = "none of these"


def choices() -> list[str]:
    """Return the answers offered in an element-recognition study: the eight, then none."""
    return [*PROPERTIES, NONE_CHOICE]


def rows(clips: Sequence[Clip]) -> int:
    """Return the number of design rows of an element-recognition study over these clips."""
    return 2 * len(clips)


def balance_unit(clips: Sequence[Clip]) -> int:
    """Return the arrival count whose multiples put every clip at mean position 0.5."""
    # Each row is followed by its reverse (reversal_paired_williams): two arrivals balance.
    return 2


def trials(clips: Sequence[Clip], row: int, catch_trials: int = 0, key: str = "") -> list[Trial]:
    """Return the ordered trials of one element-recognition design row."""
    # One block over every clip, never blocks by property as in a rating study: there the
    # question names the property, here it is the answer, and a run of clips sharing it
    # would give it away. Which clip each square position stands for is keyed, so the
    # order says nothing to whoever runs this code without the study's key.
    base = keyed_order(key, "clips", list(clips), name=lambda c: str(c["id"]))
    square = reversal_paired_williams(len(base))
    ordered = [base[i] for i in square[row % len(square)]]
    # The clips are rating clips; the trials are this kind's, which is what the answer
    # stores and the export and the bots look the trial type up by.
    return with_catch_trials(ordered, row, catch_trials, "kind", catch, KIND, key)


def catch(rng: random.Random, clip: Clip) -> tuple[str, str]:
    """Pick the instructed answer of an element-recognition catch trial and its instruction."""
    # As in recognition: never the clip's own property, so answering from the video fails.
    choice = rng.choice([c for c in choices() if c != clip["property"]])
    shown = NONE_LABEL if choice == NONE_CHOICE else choice
    return choice, f'Attention check: whatever the video shows, choose "{shown}" for this clip.'


def render_set(ratios: Sequence[float] | None, utilities: str | None) -> list[Any]:
    """Return the rating set's clip jobs: these studies show the rating clips."""
    from study.trial_types.rating.design import render_set as rating_render_set

    return rating_render_set(ratios, utilities)
