"""Tidy answers of simulated participants, for the analysis tests and benchmarks.

How a simulated participant answers one trial is its trial type's (study.trial_types,
each folder's `bots`); these functions draw whole data sets from those models without a
study server.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import pandas as pd

from study.trial_types.element_recognition.bots import ElementRecognitionModel
from study.trial_types.element_recognition.design import choices as element_choices
from study.trial_types.rating.bots import RatingModel

__all__ = ["Clip", "ElementRecognitionModel", "RatingModel", "simulate_element_answers",
           "simulate_ratings"]

Clip = tuple[str, str, int]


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


def simulate_element_answers(
    utility: Mapping[str, Mapping[str, Sequence[float | None]]],
    clips: Sequence[Clip], participants: int, seed: int,
    model: ElementRecognitionModel | None = None,
) -> pd.DataFrame:
    """Return tidy element-recognition answers (the export's leading columns) of bots.

    `utility` is the true table as property -> element -> per-repetition values
    (planner.utilities.UtilityTable.rows).
    """
    model = model or ElementRecognitionModel()
    choices = element_choices()
    rng = np.random.default_rng(seed)
    out = []
    for p in range(participants):
        for index, (prop, element, reps) in enumerate(clips):
            out.append({"participant": f"sim{p:03d}", "trial_index": index, "property": prop,
                        "element": element, "repetitions": reps,
                        "chosen": model.choose(element, reps, utility, choices, rng)})
    return pd.DataFrame(out, columns=["participant", "trial_index", "property", "element",
                                      "repetitions", "chosen"])
