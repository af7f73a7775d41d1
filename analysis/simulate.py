"""The simulated participants' response model, shared by the bots, tests and benchmark."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from planner.common.method import RATING_MAX, RATING_MIN

Clip = tuple[str, str, int]


@dataclass(frozen=True)
class RatingModel:
    """rating = true utility + participant offset + noise, rounded and clipped to the scale."""

    offset_sd: float = 0.5
    noise_sd: float = 0.8

    def participant_offset(self, rng: np.random.Generator) -> float:
        """Draw one participant's lenient/strict offset."""
        return float(rng.normal(0.0, self.offset_sd))

    def rate(self, utility: float, offset: float, rng: np.random.Generator) -> int:
        """Return one integer rating of a clip with the given true utility."""
        value = utility + offset + rng.normal(0.0, self.noise_sd)
        return int(np.clip(np.rint(value), RATING_MIN, RATING_MAX))


@dataclass(frozen=True)
class RecognitionModel:
    """Choose a property by softmax over evidence: the plan's summed per-property utilities."""

    sharpness: float = 1.5
    plausible_threshold: float = 0.2

    def probabilities(self, evidence: Mapping[str, float]) -> dict[str, float]:
        """Return the choice probability of each property."""
        names = list(evidence)
        scores = self.sharpness * np.array([evidence[n] for n in names], dtype=float)
        weights = np.exp(scores - scores.max())
        return dict(zip(names, weights / weights.sum(), strict=True))

    def choose(
        self, evidence: Mapping[str, float], rng: np.random.Generator
    ) -> tuple[str, list[str]]:
        """Return the chosen property and the properties also judged plausible."""
        probs = self.probabilities(evidence)
        names = list(probs)
        chosen = str(rng.choice(names, p=[probs[n] for n in names]))
        plausible = [n for n in names if probs[n] >= self.plausible_threshold or n == chosen]
        return chosen, plausible


def plan_evidence(
    elements: Sequence[tuple[str, int]],
    utility: Mapping[str, Mapping[str, Sequence[float | None]]],
    properties: Sequence[str],
) -> dict[str, float]:
    """Return, per property, the summed utility its table gives the plan's elements."""
    evidence = {}
    for prop in properties:
        row = utility.get(prop, {})
        total = 0.0
        for element, reps in elements:
            values = row.get(element)
            if values is not None and 1 <= reps <= len(values) and values[reps - 1] is not None:
                total += float(values[reps - 1])  # type: ignore[arg-type]
        evidence[prop] = total
    return evidence


def simulate_ratings(
    true_utilities: Mapping[Clip, float],
    participants: int,
    seed: int,
    missing: float = 0.0,
    model: RatingModel | None = None,
) -> pd.DataFrame:
    """Return tidy ratings from simulated participants; `missing` drops answers at random."""
    model = model or RatingModel()
    rng = np.random.default_rng(seed)
    rows = []
    for p in range(participants):
        offset = model.participant_offset(rng)
        for (prop, element, reps), utility in true_utilities.items():
            rating = model.rate(utility, offset, rng)
            if missing and rng.random() < missing:
                continue
            rows.append(
                {"participant": f"sim{p:03d}", "property": prop, "element": element,
                 "repetitions": reps, "rating": rating}
            )
    return pd.DataFrame(rows, columns=["participant", "property", "element", "repetitions",
                                       "rating"])


#: The answer "none of these" in element-recognition trials (study.design.NONE_CHOICE).
NONE = "none"
#: The study kind of element-recognition trials (study.design.ELEMENT_RECOGNITION).
ELEMENT_KIND = "element-recognition"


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
        properties = [c for c in choices if c != NONE]
        evidence = plan_evidence([(element, repetitions)], utility, properties)
        logits = np.array([self.none_logit if c == NONE else self.sharpness * evidence[c]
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


def element_recognition_answer(
    bot: Any, trial: Mapping[str, Any], clip_id: str, clip: Mapping[str, Any],
    rng: np.random.Generator,
) -> dict[str, Any]:
    """Answer an element-recognition trial as `bot` (an analysis.bots.Bot) perceives the clip.

    The same signature as Bot._rate and Bot._recognise with the bot first, for
    `Bot._by_kind["element-recognition"]`; the model is the bot's `element_model` if it
    has one, else ElementRecognitionModel().
    """
    model = getattr(bot, "element_model", None) or ElementRecognitionModel()
    choices = [str(c) for c in trial["choices"]]
    chosen = model.choose(str(clip["element"]), int(clip["repetitions"]), bot.utilities.rows,
                          choices, rng)
    return {"chosen": chosen}


def simulate_element_answers(
    utility: Mapping[str, Mapping[str, Sequence[float | None]]],
    clips: Sequence[Clip], participants: int, seed: int,
    model: ElementRecognitionModel | None = None,
) -> pd.DataFrame:
    """Return tidy element-recognition answers (the export's leading columns) of bots.

    `utility` is the true table as property -> element -> per-repetition values
    (planner.utilities.UtilityTable.rows).
    """
    from planner.common.method import PROPERTIES

    model = model or ElementRecognitionModel()
    choices = [*PROPERTIES, NONE]
    rng = np.random.default_rng(seed)
    out = []
    for p in range(participants):
        for index, (prop, element, reps) in enumerate(clips):
            out.append({"participant": f"sim{p:03d}", "trial_index": index, "property": prop,
                        "element": element, "repetitions": reps,
                        "chosen": model.choose(element, reps, utility, choices, rng)})
    return pd.DataFrame(out, columns=["participant", "trial_index", "property", "element",
                                      "repetitions", "chosen"])
