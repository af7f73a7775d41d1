"""The simulated participants' response model, shared by the bots, tests and benchmark."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from planner.method import RATING_MAX, RATING_MIN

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
