"""How simulated participants rate a clip: true utility + their offset + noise."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from planner.common.method import RATING_MAX, RATING_MIN

if TYPE_CHECKING:
    from study.trial_types import Simulated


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


def simulate(kind: str, person: Simulated, trial: Mapping[str, Any], clip_id: str,
             clip: Mapping[str, Any], rng: np.random.Generator) -> dict[str, Any]:
    """Rate a clip: its true utility (neutral 0 when the table has none) through the model."""
    from planner.utilities import UtilityError

    model = person.models.get(kind) or RatingModel()
    prop = str(trial.get("property") or clip["property"])
    try:
        utility = person.utilities.utility(prop, str(clip["element"]), int(clip["repetitions"]))
    except UtilityError:
        person.unknown.append(clip_id)
        utility = 0.0
    return {"rating": model.rate(utility, person.offset, rng)}


def instructed(trial: Mapping[str, Any]) -> dict[str, Any] | None:
    """Return the rating a catch trial instructs (its catch_expected), else None."""
    expected = trial.get("catch_expected")
    if expected in (None, ""):
        return None
    try:
        value = int(str(expected))
    except ValueError:
        raise ValueError(f"the instructed rating {expected!r} is not a whole number") from None
    if not RATING_MIN <= value <= RATING_MAX:
        raise ValueError(f"the instructed rating {value} is outside {RATING_MIN}..{RATING_MAX}")
    return {"rating": value}


def changed_answer(body: Mapping[str, Any], trial: Mapping[str, Any]) -> dict[str, Any]:
    """Return the body with a rating one step away."""
    rating = int(body["rating"])
    return {**body, "rating": rating - 1 if rating > RATING_MIN else rating + 1}


def invalid_answer(trial: Mapping[str, Any]) -> tuple[dict[str, Any], str]:
    """Return a rating off the scale, which the answer schema refuses."""
    return {"rating": RATING_MAX + 1}, "rating"
