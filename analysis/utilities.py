"""Estimate each clip's utility: mean rating, participant bootstrap CI and a mixed model."""

from __future__ import annotations

import warnings
from dataclasses import asdict, dataclass, field

import numpy as np
import pandas as pd
import statsmodels.formula.api as smf
from statsmodels.tools.sm_exceptions import ConvergenceWarning

from analysis.blas import one_blas_thread
from analysis.quality import drop_catch

CLIP_KEY: list[str] = ["property", "element", "repetitions"]
UTILITY_COLUMNS: list[str] = [*CLIP_KEY, "n", "mean", "ci_low", "ci_high", "mixed_estimate"]
#: Optimisers tried in order; lbfgs alone can report success on a degenerate fit.
OPTIMISERS: tuple[str, ...] = ("lbfgs", "powell", "nm", "bfgs")
#: Group variances below this (relative to the residual variance) count as a boundary fit.
_BOUNDARY = 1e-6
#: ConvergenceWarnings statsmodels raises for a converged fit whose variance is ~0.
_BOUNDARY_WARNINGS: tuple[str, ...] = (
    "boundary of the parameter space",
    "Hessian matrix at the estimated parameter values is not positive definite",
)


@dataclass(frozen=True)
class FitAttempt:
    """One MixedLM optimiser run and why it was accepted or rejected."""

    method: str
    llf: float | None
    group_variance: float | None
    converged: bool
    warnings: tuple[str, ...]
    accepted: bool
    reason: str


@dataclass(frozen=True)
class MixedFit:
    """The accepted MixedLM fit's clip estimates and how it was obtained."""

    estimates: dict[tuple[str, str, int], float]
    optimiser: str | None
    fallback: bool
    boundary: bool
    attempts: tuple[FitAttempt, ...] = field(default_factory=tuple)

    def to_dict(self) -> dict:
        """Return the fit report as JSON-ready data."""
        return {
            "model": "rating ~ 0 + C(clip), groups=participant (REML)",
            "optimiser": self.optimiser,
            "fallback": self.fallback,
            "boundary": self.boundary,
            "ok": self.optimiser is not None,
            "attempts": [asdict(a) for a in self.attempts],
        }

    def message(self) -> str:
        """Return one line saying which optimiser was used and whether it fell back."""
        if self.optimiser is None:
            return "MixedLM: no optimiser gave an acceptable fit; mixed_estimate left empty"
        tried = ", ".join(f"{a.method} ({a.reason})" for a in self.attempts)
        if self.boundary:
            return (
                f"MixedLM: boundary fit from {self.optimiser}: the participant variance is "
                f"zero, so estimates equal per-clip means; tried {tried}"
            )
        text = f"MixedLM: fitted with {self.optimiser}"
        if self.fallback:
            text += f" (fallback; tried {tried})"
        return text


def clip_means(ratings: pd.DataFrame) -> pd.DataFrame:
    """Return n and mean rating per clip (the published utility definition)."""
    grouped = ratings.groupby(CLIP_KEY, sort=True)["rating"]
    return grouped.agg(n="count", mean="mean").reset_index()


def bootstrap_ci(
    ratings: pd.DataFrame, n_boot: int = 2000, level: float = 0.95, seed: int = 0
) -> pd.DataFrame:
    """Return percentile CIs of each clip's mean rating, resampling whole participants."""
    participants = np.sort(ratings["participant"].unique())
    clips = clip_means(ratings)[CLIP_KEY]
    clip_index = pd.MultiIndex.from_frame(clips)
    p_idx = np.searchsorted(participants, ratings["participant"].to_numpy())
    c_idx = clip_index.get_indexer(pd.MultiIndex.from_frame(ratings[CLIP_KEY]))
    n_p, n_c = len(participants), len(clips)
    sums = np.zeros((n_p, n_c))
    counts = np.zeros((n_p, n_c))
    np.add.at(sums, (p_idx, c_idx), ratings["rating"].to_numpy(dtype=float))
    np.add.at(counts, (p_idx, c_idx), 1.0)
    rng = np.random.default_rng(seed)
    # A participant drawn k times contributes k copies of all their answers.
    weights = rng.multinomial(n_p, np.full(n_p, 1.0 / n_p), size=n_boot).astype(float)
    boot_sums = weights @ sums
    boot_counts = weights @ counts
    with np.errstate(invalid="ignore", divide="ignore"):
        boot_means = boot_sums / boot_counts
    alpha = (1.0 - level) / 2.0
    low = np.nanquantile(boot_means, alpha, axis=0)
    high = np.nanquantile(boot_means, 1.0 - alpha, axis=0)
    out = clips.copy()
    out["ci_low"] = low
    out["ci_high"] = high
    return out


def _clip_labels(ratings: pd.DataFrame) -> pd.Series:
    """Return one label per answer naming its clip, for the mixed model's formula."""
    return (
        ratings["property"] + "|" + ratings["element"] + "|" + ratings["repetitions"].astype(str)
    )


def fit_mixed(ratings: pd.DataFrame, optimisers: tuple[str, ...] = OPTIMISERS) -> MixedFit:
    """Fit rating ~ 0 + C(clip) with participant random intercepts, checking each fit."""
    data = pd.DataFrame(
        {
            "rating": ratings["rating"].astype(float).to_numpy(),
            "clip": _clip_labels(ratings).to_numpy(),
            "participant": ratings["participant"].astype(str).to_numpy(),
        }
    )
    attempts: list[FitAttempt] = []
    accepted = None
    boundary_candidate = None
    for method in optimisers:
        with one_blas_thread():
            result, attempt = _try_fit(data, method)
        attempts.append(attempt)
        if attempt.accepted:
            accepted = result
            break
        if attempt.reason == "boundary" and (
            boundary_candidate is None or (attempt.llf or -np.inf) > boundary_candidate[2]
        ):
            boundary_candidate = (result, method, attempt.llf or -np.inf)
    boundary = False
    chosen: str | None = None
    if accepted is not None:
        chosen = attempts[-1].method
    elif boundary_candidate is not None:
        # Every optimiser agrees the participant variance is ~0: a real boundary fit.
        accepted, chosen, _ = boundary_candidate
        boundary = True
        attempts = [
            FitAttempt(**{**asdict(a), "accepted": a.method == chosen}) for a in attempts
        ]
    estimates: dict[tuple[str, str, int], float] = {}
    if accepted is not None:
        for name, value in accepted.fe_params.items():  # type: ignore[attr-defined]
            label = str(name)[len("C(clip)[") : -1]
            prop, element, reps = label.split("|")
            estimates[(prop, element, int(reps))] = float(value)
    return MixedFit(
        estimates=estimates,
        optimiser=chosen,
        fallback=chosen is not None and chosen != optimisers[0],
        boundary=boundary,
        attempts=tuple(attempts),
    )


def _try_fit(data: pd.DataFrame, method: str) -> tuple[object | None, FitAttempt]:
    """Fit once with one optimiser and judge the result."""
    model = smf.mixedlm("rating ~ 0 + C(clip)", data, groups=data["participant"])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            result = model.fit(method=[method], reml=True)
        except (np.linalg.LinAlgError, ValueError, OverflowError) as exc:
            return None, FitAttempt(method, None, None, False, (), False, f"error: {exc}")
    messages = tuple(
        sorted({f"{w.category.__name__}: {w.message}" for w in caught
                if issubclass(w.category, ConvergenceWarning)})
    )
    llf = float(result.llf)
    group_var = float(np.asarray(result.cov_re).ravel()[0])
    converged = bool(getattr(result, "converged", True))
    at_boundary = not np.isfinite(group_var) or group_var <= _BOUNDARY * float(result.scale)
    failures = [m for m in messages if not any(b in m for b in _BOUNDARY_WARNINGS)]
    if not np.isfinite(llf):
        reason = "log-likelihood not finite"
    elif failures or not converged:
        reason = "convergence warning" if failures else "optimiser did not converge"
    elif at_boundary or messages:
        # Only boundary warnings: the optimiser converged to a zero participant variance.
        reason = "boundary"
    else:
        reason = "ok"
    attempt = FitAttempt(
        method=method,
        llf=llf if np.isfinite(llf) else None,
        group_variance=group_var if np.isfinite(group_var) else None,
        converged=converged,
        warnings=messages,
        accepted=reason == "ok",
        reason=reason,
    )
    return result, attempt


def estimate_utilities(
    ratings: pd.DataFrame, n_boot: int = 2000, seed: int = 0, mixed: bool = True
) -> tuple[pd.DataFrame, MixedFit | None]:
    """Return the utilities table (one row per clip) and the mixed model's fit report."""
    # An instructed answer ("answer +2 for this clip") says nothing about the clip.
    ratings = drop_catch(ratings)
    table = clip_means(ratings).merge(
        bootstrap_ci(ratings, n_boot=n_boot, seed=seed), on=CLIP_KEY
    )
    fit = fit_mixed(ratings) if mixed else None
    keys = zip(table["property"], table["element"], table["repetitions"], strict=True)
    if fit is not None:
        table["mixed_estimate"] = [fit.estimates.get((p, e, int(r)), np.nan) for p, e, r in keys]
    else:
        table["mixed_estimate"] = np.nan
    return table[UTILITY_COLUMNS], fit
