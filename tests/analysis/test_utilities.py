"""Utility estimates: the published mean, participant bootstrap CIs and a checked MixedLM."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pandas as pd
import pytest

from analysis.simulate import Clip, RatingModel, simulate_ratings
from analysis.utilities import bootstrap_ci, clip_means, estimate_utilities, fit_mixed

Utilities = dict[Clip, float]


def _errors(table: pd.DataFrame, truth: Utilities, column: str) -> np.ndarray:
    keys = zip(table["property"], table["element"], table["repetitions"], strict=True)
    return table[column].to_numpy() - np.array([truth[k] for k in keys])


def test_mean_is_the_published_definition() -> None:
    ratings = pd.DataFrame(
        {"participant": ["a", "b", "c", "a", "b"],
         "property": ["light"] * 3 + ["heavy"] * 2,
         "element": ["rotate"] * 3 + ["fail"] * 2,
         "repetitions": [2, 2, 2, 1, 1],
         "rating": [3, 2, -2, 1, 0]}
    )
    means = clip_means(ratings).set_index(["property", "element", "repetitions"])
    assert means.loc[("light", "rotate", 2), "mean"] == 1.0
    assert means.loc[("light", "rotate", 2), "n"] == 3
    assert means.loc[("heavy", "fail", 1), "mean"] == 0.5


@pytest.mark.parametrize("missing", [0.0, 0.3])
def test_parameter_recovery(true_utilities: Utilities, missing: float) -> None:
    ratings = simulate_ratings(true_utilities, participants=20, seed=3, missing=missing)
    table, fit = estimate_utilities(ratings, n_boot=1000, seed=3)
    assert fit is not None and fit.optimiser is not None
    rmse = float(np.sqrt(np.mean(_errors(table, true_utilities, "mean") ** 2)))
    mixed_rmse = float(np.sqrt(np.mean(_errors(table, true_utilities, "mixed_estimate") ** 2)))
    # Sampling SD of a clip mean here is about 0.22 (offset 0.5, noise 0.8, 20 raters).
    assert rmse < 0.35
    assert mixed_rmse < 0.35
    inside = (table["ci_low"] <= table["mean"]) & (table["mean"] <= table["ci_high"])
    assert inside.all()
    truth = np.array([true_utilities[k] for k in zip(
        table["property"], table["element"], table["repetitions"], strict=True)])
    covered = ((table["ci_low"] <= truth) & (truth <= table["ci_high"])).mean()
    assert covered >= 0.7


@pytest.mark.parametrize("missing", [0.0, 0.3])
def test_bootstrap_coverage_near_95_percent(
    make_utilities: Callable[[int], Utilities], missing: float
) -> None:
    hits: list[bool] = []
    for seed in range(40):
        truth = make_utilities(seed)
        ratings = simulate_ratings(truth, participants=20, seed=seed, missing=missing)
        ci = bootstrap_ci(ratings, n_boot=800, seed=seed)
        keys = zip(ci["property"], ci["element"], ci["repetitions"], strict=True)
        for key, low, high in zip(keys, ci["ci_low"], ci["ci_high"], strict=True):
            hits.append(low <= truth[key] <= high)
    coverage = float(np.mean(hits))
    assert 0.85 <= coverage <= 0.99, coverage


def test_bootstrap_resamples_participants_not_answers() -> None:
    # One participant rates everything +3, the other -3: a participant bootstrap
    # can draw the same person twice, so the CI spans the full range.
    ratings = pd.DataFrame(
        {"participant": ["a"] * 3 + ["b"] * 3, "property": ["light"] * 6,
         "element": ["rotate"] * 6, "repetitions": [1] * 6,
         "rating": [3, 3, 3, -3, -3, -3]}
    )
    ratings = ratings.assign(repetitions=[1, 2, 3, 1, 2, 3])
    ci = bootstrap_ci(ratings, n_boot=500, seed=1)
    assert ci["ci_low"].tolist() == [-3.0, -3.0, -3.0]
    assert ci["ci_high"].tolist() == [3.0, 3.0, 3.0]


def _no_participant_variance(seed: int) -> pd.DataFrame:
    """Return ratings whose participants do not differ, so lbfgs degenerates."""
    truth = {("light", "rotate", r): 1.0 for r in range(1, 5)}
    truth |= {("heavy", "fail", 1): 1.0, ("heavy", "fail", 2): 1.0}
    model = RatingModel(offset_sd=0.0, noise_sd=0.8)
    return simulate_ratings(truth, participants=20, seed=seed, model=model)


def test_mixedlm_rejects_a_silent_lbfgs_failure_and_says_so() -> None:
    ratings = _no_participant_variance(seed=5)
    only_lbfgs = fit_mixed(ratings, optimisers=("lbfgs",))
    first = only_lbfgs.attempts[0]
    assert not first.accepted
    assert first.reason in {"log-likelihood not finite", "boundary"}
    fit = fit_mixed(ratings)
    assert fit.optimiser is not None and fit.optimiser != "lbfgs"
    assert fit.fallback
    assert fit.attempts[0].method == "lbfgs" and not fit.attempts[0].accepted
    assert "fallback" in fit.message() or "boundary" in fit.message()
    report = fit.to_dict()
    assert report["optimiser"] == fit.optimiser
    assert [a["method"] for a in report["attempts"]][0] == "lbfgs"
    # Whatever optimiser won, its estimates are finite and close to the clip means.
    means = clip_means(ratings)
    for prop, element, reps, _n, mean in means.itertuples(index=False, name=None):
        assert abs(fit.estimates[(prop, element, int(reps))] - mean) < 0.2


def test_mixedlm_accepts_lbfgs_when_participants_differ(true_utilities: Utilities) -> None:
    ratings = simulate_ratings(true_utilities, participants=20, seed=11,
                               model=RatingModel(offset_sd=1.0, noise_sd=0.7))
    fit = fit_mixed(ratings)
    assert fit.optimiser == "lbfgs" and not fit.fallback and not fit.boundary
    assert fit.attempts[0].group_variance is not None and fit.attempts[0].group_variance > 0.3


def _half_rated(truth: Utilities, seed: int) -> pd.DataFrame:
    """Return ratings where each participant rates a random 40% of the clips."""
    model = RatingModel(offset_sd=1.0, noise_sd=0.5)
    ratings = simulate_ratings(truth, participants=20, seed=seed, model=model)
    rng = np.random.default_rng(seed)
    keep = rng.random(len(ratings)) < 0.4
    return ratings[keep].reset_index(drop=True)


def test_mixed_estimate_removes_participant_offsets_in_unbalanced_data(
    make_utilities: Callable[[int], Utilities]
) -> None:
    # Who rated a clip varies, so a clip mean carries its raters' offsets; the mixed
    # model estimates each participant's offset from all their answers and removes it.
    # The sample's mean offset shifts every clip alike and no estimator can see it, so
    # compare the errors of the differences between clips (errors centred per sample).
    mean_errors: list[np.ndarray] = []
    mixed_errors: list[np.ndarray] = []
    for seed in range(12):
        truth = make_utilities(seed)
        table, fit = estimate_utilities(_half_rated(truth, seed), n_boot=200, seed=seed)
        assert fit is not None and fit.optimiser is not None and not fit.boundary
        for found, column in ((mean_errors, "mean"), (mixed_errors, "mixed_estimate")):
            error = _errors(table, truth, column)
            found.append(error - error.mean())
    mean_rmse = float(np.sqrt(np.mean(np.concatenate(mean_errors) ** 2)))
    mixed_rmse = float(np.sqrt(np.mean(np.concatenate(mixed_errors) ** 2)))
    assert mixed_rmse < 0.8 * mean_rmse, (mixed_rmse, mean_rmse)


@pytest.mark.parametrize("missing", [0.0, 0.3])
def test_recovery_rmse_over_seeds(
    make_utilities: Callable[[int], Utilities], missing: float
) -> None:
    errors: dict[str, list[np.ndarray]] = {"mean": [], "mixed_estimate": []}
    for seed in range(10):
        truth = make_utilities(seed)
        ratings = simulate_ratings(truth, participants=20, seed=seed, missing=missing)
        table, _ = estimate_utilities(ratings, n_boot=200, seed=seed)
        for column, found in errors.items():
            found.append(_errors(table, truth, column))
    for column, found in errors.items():
        pooled = np.concatenate(found)
        rmse = float(np.sqrt(np.mean(pooled**2)))
        # The standard error of a clip mean is about 0.21 here (0.24 with 30% missing):
        # an unbiased estimator's RMSE sits near it, and its mean error near zero.
        assert 0.12 < rmse < 0.32, (column, rmse)
        assert abs(float(pooled.mean())) < 0.08, (column, pooled.mean())
