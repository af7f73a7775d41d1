"""Estimate each clip's utility: mean rating, participant bootstrap CI and a mixed model."""

from __future__ import annotations

import math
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


# --- utilities per group of participants (partial pooling) ---------------------------------

#: Groups with fewer participants than this are refused, not estimated.
MIN_GROUP_PARTICIPANTS = 5
#: Bands of `age_band`, derived from `age` when the export has no such column.
AGE_BANDS: tuple[tuple[int, int | None], ...] = ((18, 29), (30, 44), (45, 64), (65, None))
GROUP_COLUMNS: list[str] = [*UTILITY_COLUMNS, "raw_mean", "pooled_mean", "weight",
                            "p_differs", "participants"]
DIFFERENCE_COLUMNS: list[str] = [*CLIP_KEY, "group_a", "group_b", "difference",
                                 "level_difference", "specific", "p_differs", "ci_low",
                                 "ci_high",
                                 "raw_difference", "credible"]
#: How the group estimates are made, for the summary, the report and provenance.
POOLING_NOTE = (
    "partial pooling by empirical Bayes with a spike-and-slab prior: a group's utility for "
    "a clip is pooled + level + P(differs) w d, where pooled is the clip's mean over every "
    "grouped participant, level the group's overall departure from the pooled means "
    "(median over clips, so the few clips that differ do not move it; not shrunk), d the "
    "group's clip-specific departure (group mean - pooled - level) with noise variance v0 "
    "(from the clip's within-group variance of ratings and the answer counts), and "
    "w = tau^2 / (tau^2 + v0). The prior says a clip either does not differ between groups "
    "(departures are noise) or does (departures have extra variance tau^2); the share of "
    "clips that differ and tau^2 are estimated from all clips by EM, and P(differs) is each "
    "clip's posterior probability. 95% intervals are normal with the mixture's posterior "
    "variance plus the pooled mean's. A clip differs credibly between two groups when "
    "P(differs) >= 0.95 and the 95% interval of its clip-specific difference, given that it "
    "differs, excludes 0")


class GroupingError(ValueError):
    """The grouping column is missing, or too few participants are in enough groups."""


def age_band(age: object) -> str | None:
    """Return the band label of an age in years (None when unknown)."""
    number = pd.to_numeric(pd.Series([age]), errors="coerce").iloc[0]
    if pd.isna(number):
        return None
    for low, high in AGE_BANDS:
        if number >= low and (high is None or number <= high):
            return f"{low}-{high}" if high is not None else f"{low}+"
    return f"under {AGE_BANDS[0][0]}"


def participant_groups(
    ratings: pd.DataFrame, participants: pd.DataFrame | None, by: str
) -> pd.Series:
    """Return each rated participant's value of column `by` (an answer or participant column)."""
    def values_of(frame: pd.DataFrame, column: str) -> pd.Series:
        table = frame[["participant", column]].dropna()
        table = table[table[column].astype(str).str.strip().ne("")]
        varying = table.groupby("participant")[column].nunique()
        if (varying > 1).any():
            raise GroupingError(f"column {by!r} varies within participant(s) "
                                f"{', '.join(map(str, varying.index[varying > 1][:5]))}")
        return table.drop_duplicates("participant").set_index("participant")[column].astype(str)

    if by in ratings.columns:
        found = values_of(ratings, by)
    elif participants is not None and by in participants.columns:
        found = values_of(participants.astype({"participant": str}), by)
    elif by == "age_band" and participants is not None and "age" in participants.columns:
        bands = participants.assign(participant=participants["participant"].astype(str),
                                    age_band=participants["age"].map(age_band))
        found = values_of(bands, "age_band")
    else:
        columns = sorted({*ratings.columns, *(participants.columns
                                              if participants is not None else [])})
        from planner.common.files import did_you_mean

        raise GroupingError(f"no participant column {by!r} in the export."
                            + did_you_mean(by, columns) + " (age_band is derived from age)")
    rated = pd.Index(ratings["participant"].astype(str).unique())
    return found.reindex(rated)


@dataclass(frozen=True)
class GroupUtilities:
    """Utilities per group, partially pooled toward the pooled estimate."""

    by: str
    tables: dict[str, pd.DataFrame]
    pooled: pd.DataFrame
    differences: pd.DataFrame
    tau2: float
    participants: dict[str, int]
    refused: dict[str, int]
    ungrouped: int
    min_participants: int
    #: Each group's overall rating level relative to the pooled means, and its SE.
    levels: dict[str, float] = field(default_factory=dict)
    #: Estimated share of clips whose utility differs between the groups (1 - spike weight).
    share_differing: float = 0.0
    level_se: dict[str, float] = field(default_factory=dict)

    def lines(self) -> list[str]:
        """Return the plain summary: groups, pooling strength and credible differences."""
        out = [f"groups by {self.by}: " + ", ".join(
            f"{g} ({n} participants)" for g, n in self.participants.items())]
        for group, n in self.refused.items():
            out.append(f"  refused: {self.by}={group} has {n} participant"
                       f"{'s' if n != 1 else ''}, fewer than the minimum "
                       f"{self.min_participants}; not estimated")
        if self.ungrouped:
            out.append(f"  {self.ungrouped} participants without a {self.by} value left out")
        out.append("  overall level (mean departure from the pooled utilities, SE): " + ", ".join(
            f"{g} {v:+.2f} ({self.level_se.get(g, math.nan):.2f})"
            for g, v in self.levels.items()))
        out.append(f"  between-group sd of clip-specific departures tau = "
                   f"{math.sqrt(self.tau2):.2f} rating points (empirical Bayes; 0 pools "
                   "every group onto pooled + its level)")
        credible = self.differences[self.differences["credible"]]
        if credible.empty:
            out.append(f"  no clip differs credibly between {self.by} groups")
        else:
            out.append(f"  {len(credible)} clip difference(s) credible at 95% (beyond the "
                       "groups' overall levels):")
            for r in credible.itertuples(index=False):
                out.append(f"    {r.property} / {r.element} x{r.repetitions}: {r.group_a} - "
                           f"{r.group_b} = {r.difference:+.2f}, of which clip-specific "
                           f"{r.specific:+.2f} ({r.ci_low:+.2f} to {r.ci_high:+.2f})")
        return out

    def summary(self) -> dict:
        """Return the summary as JSON-ready data."""
        return {"by": self.by, "method": POOLING_NOTE, "tau": math.sqrt(self.tau2),
                "min_participants": self.min_participants,
                "groups": self.participants, "refused": self.refused,
                "levels": self.levels, "level_se": {k: (None if math.isnan(v) else v)
                                                    for k, v in self.level_se.items()},
                "ungrouped_participants": self.ungrouped,
                "credible_differences": int(self.differences["credible"].sum()),
                "clips": int(len(self.pooled))}


def _group_levels(
    cell: pd.DataFrame, data: pd.DataFrame, pooled: pd.DataFrame
) -> tuple[dict[str, float], dict[str, float]]:
    """Return each group's overall level (median clip departure) and its standard error.

    The median over clips of (group mean - pooled mean) is not pulled by the few clips
    that truly differ. The standard error comes from the participants' mean departures
    (so it counts people, not answers).
    """
    departure = cell["raw_mean"] - cell["pooled_mean"]
    level = {str(g): float(v) for g, v in departure.groupby(cell["group"]).median().items()}
    centred = data.merge(pooled[[*CLIP_KEY, "pooled_mean"]], on=CLIP_KEY)
    centred["departure"] = centred["rating"] - centred["pooled_mean"]
    person = centred.groupby(["group", "participant"])["departure"].mean().reset_index()
    spread = person.groupby("group")["departure"].agg(["std", "count"])
    se = {str(g): float(r["std"] / math.sqrt(r["count"])) if r["count"] > 1 else math.nan
          for g, r in spread.iterrows()}
    return level, se


def _spike_and_slab(cell: pd.DataFrame, iterations: int = 500) -> tuple[float, float, pd.Series]:
    """Fit the two-component prior of clip-specific departures by EM; return pi, tau^2, P(slab).

    A clip either does not differ between groups (every group's departure is noise of
    variance v0) or does (variance v0 + tau^2), with prior probability 1 - pi (a
    spike-and-slab prior). A normal prior alone would take tau^2 from the few clips that
    differ and shrink those too much and the rest too little.
    """
    from scipy.optimize import minimize_scalar

    keys = [tuple(k) for k in cell[CLIP_KEY].itertuples(index=False)]
    clip_ids = pd.Index(list(dict.fromkeys(keys))).get_indexer(keys)
    d = cell["specific_raw"].to_numpy(float)
    v0 = cell["v0"].to_numpy(float)
    n_clips = int(clip_ids.max()) + 1

    def log_lik(tau2: float) -> np.ndarray:
        per = -0.5 * (np.log(2 * np.pi * (v0 + tau2)) + d**2 / (v0 + tau2))
        return np.bincount(clip_ids, weights=per, minlength=n_clips)

    null = log_lik(0.0)
    pi, tau2 = 0.5, max(float(np.mean(d**2 - v0)), 0.05)
    slab_prob = np.full(n_clips, 0.5)
    for _ in range(iterations):
        alt = log_lik(tau2)
        top = np.maximum(null, alt)
        odds = (1 - pi) * np.exp(alt - top)
        slab_prob = odds / (pi * np.exp(null - top) + odds)
        new_pi = float(np.clip(1 - slab_prob.mean(), 1e-6, 1 - 1e-6))
        weights = slab_prob

        def negative(t: float, w: np.ndarray = weights) -> float:
            return -float(w @ log_lik(t))
        new_tau2 = float(minimize_scalar(negative, bounds=(1e-6, 36.0), method="bounded").x)
        done = abs(new_pi - pi) < 1e-8 and abs(new_tau2 - tau2) < 1e-8
        pi, tau2 = new_pi, new_tau2
        if done:
            break
    return pi, tau2, pd.Series(slab_prob[clip_ids], index=cell.index)


def _dl_terms(means: np.ndarray, variances: np.ndarray) -> tuple[float, float, float]:
    """Return one clip's DerSimonian-Laird Q, its expectation without tau^2, and its scale."""
    w = 1.0 / variances
    centre = float(np.sum(w * means) / np.sum(w))
    q = float(np.sum(w * (means - centre) ** 2))
    return q, float(len(means) - 1), float(np.sum(w) - np.sum(w**2) / np.sum(w))


def _kept_groups(groups: pd.Series, by: str,
                 min_participants: int) -> tuple[dict[str, int], dict[str, int]]:
    """Return participants per group kept and per group refused as too small."""
    sizes = groups.dropna().groupby(groups.dropna()).size().sort_index()
    kept = {str(g): int(n) for g, n in sizes.items() if n >= min_participants}
    refused = {str(g): int(n) for g, n in sizes.items() if n < min_participants}
    if len(kept) < 2:
        detail = ", ".join(f"{g}: {n}" for g, n in sizes.items()) or "no values"
        raise GroupingError(f"--by {by}: needs at least two groups of {min_participants} or "
                            f"more participants; participants per group: {detail}")
    return kept, refused


def _group_cells(
    data: pd.DataFrame, pooled: pd.DataFrame,
) -> tuple[pd.DataFrame, dict[str, float], dict[str, float]]:
    """Return one row per (clip, group) with its departure from pooled + level, and levels."""
    cell = data.groupby([*CLIP_KEY, "group"], sort=True)["rating"].agg(
        n="count", raw_mean="mean").reset_index()
    cell["people"] = data.groupby([*CLIP_KEY, "group"], sort=True)["participant"].nunique(
    ).to_numpy()
    residual = data["rating"] - data.groupby([*CLIP_KEY, "group"])["rating"].transform("mean")
    within = (residual**2).groupby([data[k] for k in CLIP_KEY]).sum()
    dof = data.groupby(CLIP_KEY)["rating"].count() - data.groupby(CLIP_KEY)["group"].nunique()
    # A clip rated once per group has no within-group spread: use the overall one.
    overall = float((residual**2).sum() / max(1, int(dof.sum())))
    variance = (within / dof.where(dof > 0)).fillna(overall).clip(lower=1e-6)
    cell = cell.merge(pooled, on=CLIP_KEY).merge(
        variance.rename("s2").reset_index(), on=CLIP_KEY)
    cell["se2"] = cell["s2"] / cell["n"]
    level_of, level_se = _group_levels(cell, data, pooled)
    cell["level"] = cell["group"].map(level_of)
    # The group's overall level (lenient or strict raters) is precise, so it is not shrunk;
    # what is pooled is each clip's departure from pooled + level.
    cell["specific_raw"] = cell["raw_mean"] - cell["pooled_mean"] - cell["level"]
    # The pooled mean contains the group's own answers: the departure's variance under
    # "no difference" is var(mean_g - sum_h f_h mean_h), f_h = the group's answer share.
    cell["share"] = cell["n"] / cell.groupby(CLIP_KEY)["n"].transform("sum")
    spread = (cell["share"] ** 2 * cell["se2"]).groupby(
        [cell[k] for k in CLIP_KEY]).transform("sum")
    cell["v0"] = (cell["se2"] * (1 - 2 * cell["share"]) + spread).clip(lower=1e-9)
    return cell, level_of, level_se


def _shrink(cell: pd.DataFrame) -> tuple[float, float]:
    """Add each cell's shrunk estimate and posterior variance; return pi and tau^2."""
    pi, tau2, posterior = _spike_and_slab(cell)
    cell["p_differs"] = posterior
    cell["weight"] = tau2 / (tau2 + cell["v0"])
    slab = cell["weight"] * cell["specific_raw"]
    cell["estimate"] = cell["pooled_mean"] + cell["level"] + cell["p_differs"] * slab
    mixture_var = (cell["p_differs"] * (cell["weight"] * cell["v0"] + slab**2)
                   - (cell["p_differs"] * slab) ** 2)
    cell["post_var"] = mixture_var + cell["s2"] / cell["pooled_n"]
    return pi, tau2


def _group_tables(cell: pd.DataFrame, kept: dict[str, int],
                  z: float) -> dict[str, pd.DataFrame]:
    """Return each kept group's utility table with its credible intervals."""
    tables: dict[str, pd.DataFrame] = {}
    for group in kept:
        part = cell[cell["group"] == group]
        sd = np.sqrt(part["post_var"].to_numpy(float))
        tables[group] = pd.DataFrame({
            **{k: part[k].to_numpy() for k in CLIP_KEY},
            "n": part["n"].to_numpy(int), "mean": part["estimate"].to_numpy(float),
            "ci_low": part["estimate"].to_numpy(float) - z * sd,
            "ci_high": part["estimate"].to_numpy(float) + z * sd,
            "mixed_estimate": np.nan, "raw_mean": part["raw_mean"].to_numpy(float),
            "pooled_mean": part["pooled_mean"].to_numpy(float),
            "weight": part["weight"].to_numpy(float),
            "p_differs": part["p_differs"].to_numpy(float),
            "participants": part["people"].to_numpy(int),
        }, columns=GROUP_COLUMNS)
    return tables


def _group_differences(cell: pd.DataFrame, names: list[str], level_of: dict[str, float],
                       z: float, level: float) -> pd.DataFrame:
    """Return each clip's difference between every pair of groups, level and specific."""
    rows = []
    columns = ["estimate", "weight", "specific_raw", "v0", "p_differs", "raw_mean"]
    for key, clip in cell.groupby(CLIP_KEY, sort=True):
        values: dict[str, dict[str, float]] = {
            str(g): {c: float(v) for c, v in zip(columns, r, strict=True)}
            for g, *r in clip[["group", *columns]].itertuples(index=False)}
        for i, a in enumerate(names):
            for b in names[i + 1:]:
                if a not in values or b not in values:
                    continue
                va, vb = values[a], values[b]
                diff = va["estimate"] - vb["estimate"]
                level_diff = level_of[a] - level_of[b]
                # Under "this clip differs": normal, mean and sd of the slab posterior.
                slab_mean = va["weight"] * va["specific_raw"] - vb["weight"] * vb["specific_raw"]
                sd = math.sqrt(va["weight"] * va["v0"] + vb["weight"] * vb["v0"])
                low, high = slab_mean - z * sd, slab_mean + z * sd
                rows.append({**dict(zip(CLIP_KEY, key, strict=True)), "group_a": a,
                             "group_b": b, "difference": diff, "level_difference": level_diff,
                             "specific": diff - level_diff, "p_differs": va["p_differs"],
                             "ci_low": low, "ci_high": high,
                             "raw_difference": va["raw_mean"] - vb["raw_mean"],
                             "credible": bool(va["p_differs"] >= level and sd > 0
                                              and (low > 0 or high < 0))})
    return pd.DataFrame(rows, columns=DIFFERENCE_COLUMNS)


def estimate_group_utilities(
    ratings: pd.DataFrame, groups: pd.Series, by: str,
    min_participants: int = MIN_GROUP_PARTICIPANTS, level: float = 0.95,
) -> GroupUtilities:
    """Return partially pooled utilities per group (empirical Bayes; see POOLING_NOTE)."""
    from scipy import stats

    ratings = drop_catch(ratings)
    ratings = ratings.assign(participant=ratings["participant"].astype(str))
    labels = ratings["participant"].map(groups)
    kept, refused = _kept_groups(groups, by, min_participants)
    data = ratings[labels.isin(list(kept))].assign(group=labels[labels.isin(list(kept))])
    pooled = clip_means(data).rename(columns={"mean": "pooled_mean", "n": "pooled_n"})
    cell, level_of, level_se = _group_cells(data, pooled)
    pi, tau2 = _shrink(cell)
    z = float(stats.norm.ppf(0.5 + level / 2))
    tables = _group_tables(cell, kept, z)
    differences = _group_differences(cell, list(kept), level_of, z, level)
    pooled_table = pooled.rename(columns={"pooled_mean": "mean", "pooled_n": "n"})
    return GroupUtilities(
        by=by, tables=tables, pooled=pooled_table, differences=differences, tau2=tau2,
        share_differing=1.0 - pi,
        participants=kept, refused=refused, ungrouped=int(groups.isna().sum()),
        min_participants=min_participants, levels=level_of, level_se=level_se)


def group_folder(value: str) -> str:
    """Return a safe folder name for a group value (letters, digits, '-', '_', '.', '+')."""
    cleaned = "".join(c if c.isalnum() or c in "-_.+" else "_" for c in value.strip())
    return cleaned.strip(".") or "_"
