"""Plan stability of a rating study: how likely more participants would change any plan."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from analysis.inputs import InputError
from analysis.outputs import build_utility_table, staged_dir, write_json
from analysis.utilities import CLIP_KEY, clip_means
from planner.adaptive import (
    STABLE_BELOW,
    Answer,
    PlanSpace,
    PlanStability,
    fit_posterior,
    plan_space,
    stability_of,
)
from planner.common.method import DEFAULT_RATIOS
from planner.utilities import TABLE2_PATH, UtilityTable, load_utilities

METHODS = ("posterior", "bootstrap")


@dataclass(frozen=True)
class StabilityRequest:
    """How to judge stability: method, draws, threshold, tolerance, ratios and transitions."""

    method: str = "posterior"
    draws: int = 1000
    seed: int = 0
    threshold: float = STABLE_BELOW
    tolerance: float = 0.0
    ratios: tuple[float, ...] = DEFAULT_RATIOS
    transitions: str = "measured"

    def check(self) -> None:
        """Raise InputError naming the first value out of range."""
        if self.method not in METHODS:
            raise InputError(f"unknown stability method {self.method!r}; choose one of "
                             f"{list(METHODS)}")
        if self.draws < 100:
            raise InputError(f"--draws must be at least 100, got {self.draws}")
        if not 0 < self.threshold < 1:
            raise InputError(f"--threshold must lie between 0 and 1, got {self.threshold}")
        if self.tolerance < 0:
            raise InputError(f"--tolerance must be >= 0, got {self.tolerance}")


def clip_list(ratings: pd.DataFrame) -> list[dict[str, Any]]:
    """Return one rating clip per (property, element, repetitions) the answers rate."""
    keys = ratings[CLIP_KEY].drop_duplicates().sort_values(CLIP_KEY)
    return [{"id": clip_id(p, e, int(r)), "kind": "rating", "property": str(p),
             "element": str(e), "repetitions": int(r)}
            for p, e, r in keys.itertuples(index=False)]


def clip_id(prop: str, element: str, reps: int) -> str:
    """Return the clip id these analyses give a (property, element, repetitions)."""
    return f"{prop}|{element}|{reps}"


def answer_list(ratings: pd.DataFrame) -> list[Answer]:
    """Return the ratings as answers for planner.adaptive."""
    return [Answer(str(p), clip_id(str(pr), str(e), int(r)), float(v))
            for p, pr, e, r, v in ratings[["participant", *CLIP_KEY, "rating"]]
            .itertuples(index=False)]


def study_space(ratings: pd.DataFrame, request: StabilityRequest,
                base: UtilityTable | None = None) -> PlanSpace:
    """Return the plan space of the table the analysis would install (Table II fills gaps)."""
    base = base or load_utilities(TABLE2_PATH)
    table = build_utility_table(clip_means(ratings), "plan stability",
                                int(ratings["participant"].nunique()), base=base)
    try:
        return plan_space(utilities=table, transitions=request.transitions,
                          ratios=request.ratios)
    except ValueError as exc:
        raise InputError(str(exc)) from exc


def bootstrap_samples(ratings: pd.DataFrame, keys: Sequence[tuple[str, str, int]], n: int,
                      seed: int) -> tuple[np.ndarray[Any, Any], np.ndarray[Any, Any]]:
    """Return the clip means and `n` participant-bootstrap resamples of them."""
    people, p_idx = np.unique(ratings["participant"].astype(str), return_inverse=True)
    index = {k: i for i, k in enumerate(keys)}
    c_idx = np.array([index[(str(p), str(e), int(r))] for p, e, r in
                      ratings[CLIP_KEY].itertuples(index=False)])
    sums = np.zeros((len(people), len(keys)))
    counts = np.zeros_like(sums)
    np.add.at(sums, (p_idx, c_idx), ratings["rating"].to_numpy(dtype=float))
    np.add.at(counts, (p_idx, c_idx), 1.0)
    rng = np.random.default_rng(seed)
    weights = rng.multinomial(len(people), np.full(len(people), 1 / len(people)), size=n)
    estimate = sums.sum(axis=0) / counts.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        samples = (weights @ sums) / (weights @ counts)
    # A resample that leaves a clip unrated keeps the clip's full-data mean.
    samples = np.where(np.isnan(samples), estimate, samples)
    return estimate, samples


def assess(ratings: pd.DataFrame, request: StabilityRequest) -> PlanStability:
    """Return the plan stability of kept ratings by the posterior or a participant bootstrap."""
    request.check()
    if ratings.empty:
        raise InputError("no ratings to judge plan stability from")
    space = study_space(ratings, request)
    clips = clip_list(ratings)
    keys = [(c["property"], c["element"], c["repetitions"]) for c in clips]
    if request.method == "posterior":
        post = fit_posterior(clips, answer_list(ratings))
        estimate, samples = post.mean, post.draws(request.draws, request.seed)
        method = "posterior of the mixed model with rater offsets"
    else:
        estimate, samples = bootstrap_samples(ratings, keys, request.draws, request.seed)
        method = "participant bootstrap of the mean ratings"
    return stability_of(space, keys, estimate, samples, request.threshold, method,
                        request.tolerance)


def stability_lines(result: PlanStability, top: int = 10) -> list[str]:
    """Return the printed report: the least stable plans and the study-wide verdict."""
    rows = sorted(result.rows(), key=lambda r: -r["change_probability"])
    lines = [f"least stable plans (of {len(rows)}; P = chance the plan changes with more "
             f"participants):"]
    for row in rows[:top]:
        lines.append(f"  {row['property']:<9} ratio {row['time_ratio']:<4g} "
                     f"P {row['change_probability']:6.1%}  {row['plan']}")
    if result.tolerance:
        lines.append(f"a change counts only if the new plan is better by more than "
                     f"{result.tolerance:g} utility")
    lines.append(result.summary())
    return lines


def write_stability(result: PlanStability, out: Path) -> None:
    """Write plan_stability.csv (one row per plan) and plan_stability.json (the verdict)."""
    with staged_dir(out) as stage:
        pd.DataFrame(result.rows()).to_csv(stage / "plan_stability.csv", index=False)
        write_json(stage / "plan_stability.json", {
            "any_change_probability": result.any_change, "stable": result.stable,
            "threshold": result.threshold, "tolerance": result.tolerance,
            "method": result.method, "draws": result.draws,
            "plans": result.rows()})
