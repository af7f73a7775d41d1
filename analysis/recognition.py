"""Recognition results: confusion matrices, rates with Wilson CIs, chance tests and trends."""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np
import pandas as pd
import statsmodels.api as sm
from scipy import stats
from statsmodels.stats.proportion import proportion_confint

#: Guessing one of the method's eight properties at random.
CHANCE = 1.0 / 8.0
#: Log-odds slopes (or CI ends) beyond this mean the fit diverged; exp() would overflow.
_MAX_LOG_ODDS = 50.0
RATE_COLUMNS: list[str] = ["n", "correct", "rate", "ci_low", "ci_high", "p_vs_chance"]


def wilson_interval(correct: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """Return the Wilson score interval for correct/n."""
    if n == 0:
        return (math.nan, math.nan)
    low, high = proportion_confint(correct, n, alpha=1.0 - level, method="wilson")
    return float(low), float(high)


def p_above_chance(correct: int, n: int, chance: float = CHANCE) -> float:
    """Return the exact one-sided binomial p-value that the rate exceeds chance."""
    if n == 0:
        return math.nan
    return float(stats.binomtest(correct, n, chance, alternative="greater").pvalue)


def confusion_matrix(
    responses: pd.DataFrame, time_ratio: float, properties: Sequence[str]
) -> pd.DataFrame:
    """Return counts with columns the property shown and rows the property chosen."""
    subset = responses[responses["time_ratio"] == time_ratio]
    table = pd.crosstab(subset["chosen_property"], subset["shown_property"])
    table = table.reindex(index=list(properties), columns=list(properties), fill_value=0)
    table.index.name = "chosen_property"
    table.columns.name = "shown_property"
    return table.astype(int)


def _rate_row(correct: int, n: int) -> dict[str, float | int]:
    """Return rate, Wilson CI and chance p-value for one cell."""
    low, high = wilson_interval(correct, n)
    return {
        "n": n,
        "correct": correct,
        "rate": correct / n if n else math.nan,
        "ci_low": low,
        "ci_high": high,
        "p_vs_chance": p_above_chance(correct, n),
    }


def recognition_rates(responses: pd.DataFrame) -> pd.DataFrame:
    """Return per-ratio n, correct, rate, Wilson CI and p against 1/8."""
    rows = []
    for ratio, group in responses.groupby("time_ratio", sort=True):
        rows.append({"time_ratio": ratio, **_rate_row(int(group["correct"].sum()), len(group))})
    return pd.DataFrame(rows, columns=["time_ratio", *RATE_COLUMNS])


def property_rates(responses: pd.DataFrame, properties: Sequence[str]) -> pd.DataFrame:
    """Return rates per (ratio, shown property) and pooled over ratios ("all")."""
    rows = []
    for ratio, by_ratio in responses.groupby("time_ratio", sort=True):
        for prop in properties:
            group = by_ratio[by_ratio["shown_property"] == prop]
            if len(group):
                row = _rate_row(int(group["correct"].sum()), len(group))
                rows.append({"time_ratio": str(ratio), "property": prop, **row})
    for prop in properties:
        group = responses[responses["shown_property"] == prop]
        if len(group):
            row = _rate_row(int(group["correct"].sum()), len(group))
            rows.append({"time_ratio": "all", "property": prop, **row})
    return pd.DataFrame(rows, columns=["time_ratio", "property", *RATE_COLUMNS])


@dataclass(frozen=True)
class TrendTest:
    """Cochran–Armitage test for a linear trend of the recognition rate over the ratio."""

    statistic: float
    p_two_sided: float
    p_increasing: float
    scores: tuple[float, ...]
    n: tuple[int, ...]
    correct: tuple[int, ...]


def cochran_armitage(
    correct: Sequence[int], n: Sequence[int], scores: Sequence[float]
) -> TrendTest:
    """Test a linear trend in proportions correct[i]/n[i] over ordered scores."""
    x = np.asarray(correct, dtype=float)
    m = np.asarray(n, dtype=float)
    t = np.asarray(scores, dtype=float)
    total = m.sum()
    p_bar = x.sum() / total
    numerator = float(np.sum(t * (x - m * p_bar)))
    variance = p_bar * (1 - p_bar) * (np.sum(m * t**2) - np.sum(m * t) ** 2 / total)
    z = math.nan if variance <= 0 else numerator / math.sqrt(variance)
    return TrendTest(
        statistic=z,
        p_two_sided=float(2 * stats.norm.sf(abs(z))) if math.isfinite(z) else math.nan,
        p_increasing=float(stats.norm.sf(z)) if math.isfinite(z) else math.nan,
        scores=tuple(float(s) for s in t),
        n=tuple(int(v) for v in m),
        correct=tuple(int(v) for v in x),
    )


@dataclass(frozen=True)
class GeeTrend:
    """Logistic GEE of correct ~ time_ratio, exchangeable within participant."""

    coefficient: float | None
    std_error: float | None
    p_value: float | None
    odds_ratio_per_unit: float | None
    ci_low: float | None
    ci_high: float | None
    working_correlation: float | None
    participants: int
    warnings: tuple[str, ...]
    error: str | None


def gee_trend(responses: pd.DataFrame) -> GeeTrend:
    """Fit a logistic GEE clustered by participant (robust SEs) to the ratio trend."""
    data = responses.sort_values(["participant", "time_ratio"]).reset_index(drop=True)
    participants = int(data["participant"].nunique())
    if participants < 2 or data["time_ratio"].nunique() < 2:
        return GeeTrend(None, None, None, None, None, None, None, participants, (),
                        "needs at least two participants and two time ratios")
    exog = sm.add_constant(data[["time_ratio"]].astype(float))
    model = sm.GEE(
        data["correct"].astype(float),
        exog,
        groups=data["participant"],
        family=sm.families.Binomial(),
        cov_struct=sm.cov_struct.Exchangeable(),
    )
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            result = model.fit()
        except (np.linalg.LinAlgError, ValueError, ZeroDivisionError) as exc:
            return GeeTrend(None, None, None, None, None, None, None, participants, (),
                            f"GEE failed: {exc}")
    messages = tuple(sorted({str(w.message) for w in caught}))
    coef = float(result.params["time_ratio"])
    se = float(result.bse["time_ratio"])
    low, high = (float(v) for v in result.conf_int().loc["time_ratio"])
    if not all(math.isfinite(v) and abs(v) < _MAX_LOG_ODDS for v in (coef, se, low, high)):
        # Every answer right above some ratio and wrong below it: the slope diverges.
        return GeeTrend(None, None, None, None, None, None, None, participants, messages,
                        "GEE estimate diverged: the answers separate completely by ratio "
                        f"(slope {coef:.3g}, SE {se:.3g}); see the Cochran-Armitage test")
    dep = model.cov_struct.dep_params
    return GeeTrend(
        coefficient=coef,
        std_error=se,
        p_value=float(result.pvalues["time_ratio"]),
        odds_ratio_per_unit=math.exp(coef),
        ci_low=math.exp(low),
        ci_high=math.exp(high),
        working_correlation=float(dep) if np.ndim(dep) == 0 else None,
        participants=participants,
        warnings=messages,
        error=None,
    )


def trend_report(responses: pd.DataFrame, rates: pd.DataFrame) -> dict:
    """Return the Cochran–Armitage and GEE trend results as JSON-ready data."""
    ca = cochran_armitage(rates["correct"].tolist(), rates["n"].tolist(),
                          rates["time_ratio"].tolist())
    report: dict = {"cochran_armitage": _finite(asdict(ca))}
    has_ids = responses["participant"].astype(str).str.strip().ne("").all()
    report["gee"] = _finite(asdict(gee_trend(responses))) if has_ids else None
    return report


def _finite(data: dict) -> dict:
    """Replace NaN/inf with None so the JSON stays standard."""
    def clean(value: object) -> object:
        if isinstance(value, float) and not math.isfinite(value):
            return None
        if isinstance(value, list | tuple):
            return [clean(v) for v in value]
        return value

    return {k: clean(v) for k, v in data.items()}


@dataclass(frozen=True)
class RecognitionResults:
    """Every recognition table the CLI writes."""

    confusions: dict[float, pd.DataFrame]
    rates: pd.DataFrame
    property_rates: pd.DataFrame
    trend: dict


def analyse_recognition(
    responses: pd.DataFrame, properties: Sequence[str]
) -> RecognitionResults:
    """Compute confusion matrices, rates, per-property rates and trend tests."""
    ratios = sorted(float(r) for r in responses["time_ratio"].unique())
    rates = recognition_rates(responses)
    return RecognitionResults(
        confusions={r: confusion_matrix(responses, r, properties) for r in ratios},
        rates=rates,
        property_rates=property_rates(responses, properties),
        trend=trend_report(responses, rates),
    )


def ratio_label(ratio: float) -> str:
    """Return a file-name label for a time ratio (1.0 -> "1", 1.5 -> "1.5")."""
    return f"{ratio:g}"
