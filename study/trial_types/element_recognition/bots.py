"""How simulated participants name the property one key element conveys, or none."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from study.trial_types.element_recognition.design import NONE_CHOICE

# Catch trials and must-fail requests are answered as in recognition: a choice among
# those offered.
from study.trial_types.recognition.bots import (
    changed_answer,
    instructed,
    invalid_answer,
    plan_evidence,
)

__all__ = ["ElementRecognitionModel", "changed_answer", "instructed", "invalid_answer",
           "simulate"]

if TYPE_CHECKING:
    from study.trial_types import Simulated


@dataclass(frozen=True)
class ElementRecognitionModel:
    """The bots' true perception of one rating clip in an element-recognition trial.

    Each of the eight properties gets the logit sharpness x the clip's utility in that
    property's table (its element at its repetitions; 0, neutral, where the table has no
    entry), "none of these" the fixed logit `none_logit`; the choice is drawn from their
    softmax. An element rated well for two properties (fan: hot and smelly) is confused
    between them in proportion, and a clip no table rates well is often called none.
    """

    sharpness: float = 1.5
    none_logit: float = 0.5

    def probabilities(
        self, element: str, repetitions: int,
        utility: Mapping[str, Mapping[str, Sequence[float | None]]], choices: Sequence[str],
    ) -> dict[str, float]:
        """Return the choice probability of each offered answer for one clip."""
        properties = [c for c in choices if c != NONE_CHOICE]
        evidence = plan_evidence([(element, repetitions)], utility, properties)
        logits = np.array([self.none_logit if c == NONE_CHOICE else self.sharpness * evidence[c]
                           for c in choices], dtype=float)
        weights = np.exp(logits - logits.max())
        return dict(zip(choices, weights / weights.sum(), strict=True))

    def choose(
        self, element: str, repetitions: int,
        utility: Mapping[str, Mapping[str, Sequence[float | None]]], choices: Sequence[str],
        rng: np.random.Generator,
    ) -> str:
        """Draw one answer for one clip."""
        probs = self.probabilities(element, repetitions, utility, choices)
        return str(rng.choice(list(probs), p=list(probs.values())))


def simulate(kind: str, person: Simulated, trial: Mapping[str, Any], clip_id: str,
             clip: Mapping[str, Any], rng: np.random.Generator) -> dict[str, Any]:
    """Name the property the clip's key element conveys to this participant, or none."""
    model = person.models.get(kind) or ElementRecognitionModel()
    choices = [str(c) for c in trial["choices"]]
    chosen = model.choose(str(clip["element"]), int(clip["repetitions"]),
                          person.utilities.rows, choices, rng)
    return {"chosen": chosen}
