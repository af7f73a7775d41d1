"""Recognition results: confusion matrices, rates with two kinds of interval, Hu and trends.

Two intervals are given for every rate. Wilson treats every answer as independent, as a
published confusion matrix invites; the cluster bootstrap resamples whole participants,
so it widens when some people recognise more than others (answers of one person are
not independent). Wagner's (1993) unbiased hit rate Hu corrects the raw hit rate for
response bias: a property chosen for most clips gets a high hit rate by that alone.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace

import numpy as np
import pandas as pd
import statsmodels.api as sm
from scipy import stats
from statsmodels.stats.proportion import proportion_confint

from analysis.quality import drop_catch
from planner.common.method import PROPERTIES

#: Guessing one of the method's eight properties at random.
CHANCE = 1.0 / len(PROPERTIES)
#: Log-odds slopes (or CI ends) beyond this mean the fit diverged; exp() would overflow.
_MAX_LOG_ODDS = 50.0
#: Resamples of the participant (cluster) bootstrap unless told otherwise.
N_BOOT = 2000
#: ci_low/ci_high are Wilson (answers independent); cluster_* resample participants.
RATE_COLUMNS: list[str] = ["n", "correct", "rate", "ci_low", "ci_high", "p_vs_chance",
                           "participants", "cluster_low", "cluster_high"]
HU_COLUMNS: list[str] = ["time_ratio", "property", "participants", "hit_rate", "hu", "pc",
                         "hu_chance", "p_value", "p_vs_pc"]
#: How the two intervals differ, for printed output and the report.
INTERVALS_NOTE = ("Wilson 95% CI (ci_low, ci_high) treats every answer as independent; "
                  "cluster bootstrap 95% CI (cluster_low, cluster_high) resamples whole "
                  "participants ({n_boot} resamples, seed {seed}, percentile interval; it "
                  "shrinks to a point when every answer of a cell is right, or every one "
                  "wrong, where Wilson still gives a range).")
HU_NOTE = ("Hu = Wagner's (1993) unbiased hit rate, hits^2 / (times shown x times chosen), "
           "per participant, averaged over participants; pc = shown x chosen / N^2 of that "
           "participant's matrix (Wagner's chance level); hu_chance = the exact mean of Hu "
           "when the participant's choices are shuffled over their clips (pc plus a "
           "small-count term: with one clip per property, Hu's chance mean is 1/N, not pc). "
           "p_value: permutation test within participants, one-sided, mean Hu above its "
           "shuffled distribution (each participant's choices reordered over their clips, "
           "{n_perm} shuffles, seed {seed}); p_vs_pc: Wagner's paired t-test of "
           "arcsin(sqrt(Hu)) against arcsin(sqrt(pc)), one-sided, which is optimistic when "
           "each property is shown once.")
GEE_COVARIANCE = "bias-reduced sandwich (Mancl and DeRouen 2001)"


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
    # A group answer ("temperature", when the study offered groups) gets its own row.
    extra = sorted(set(responses["chosen_property"]) - set(properties))
    table = table.reindex(index=[*properties, *extra], columns=list(properties), fill_value=0)
    table.index.name = "chosen_property"
    table.columns.name = "shown_property"
    return table.astype(int)


def cluster_bootstrap(
    responses: pd.DataFrame, cells: pd.Series, n_boot: int = N_BOOT, seed: int = 0,
    level: float = 0.95,
) -> dict[object, tuple[float, float]]:
    """Return percentile CIs of each cell's rate, resampling whole participants."""
    if responses.empty:
        return {}
    participants = np.sort(responses["participant"].astype(str).unique())
    labels = list(dict.fromkeys(cells.tolist()))
    p_idx = np.searchsorted(participants, responses["participant"].astype(str).to_numpy())
    c_idx = pd.Index(labels).get_indexer(cells.tolist())
    hits = np.zeros((len(participants), len(labels)))
    answers = np.zeros_like(hits)
    np.add.at(hits, (p_idx, c_idx), responses["correct"].to_numpy(dtype=float))
    np.add.at(answers, (p_idx, c_idx), 1.0)
    rng = np.random.default_rng(seed)
    n_p = len(participants)
    # Drawing a participant k times counts all their answers k times: the pooled rate.
    weights = rng.multinomial(n_p, np.full(n_p, 1.0 / n_p), size=n_boot).astype(float)
    with np.errstate(invalid="ignore", divide="ignore"):
        rates = (weights @ hits) / (weights @ answers)
    alpha = (1.0 - level) / 2.0
    out: dict[object, tuple[float, float]] = {}
    for j, label in enumerate(labels):
        column = rates[:, j][np.isfinite(rates[:, j])]
        out[label] = ((float(np.quantile(column, alpha)), float(np.quantile(column, 1 - alpha)))
                      if len(column) else (math.nan, math.nan))
    return out


def _rate_row(group: pd.DataFrame, cluster: tuple[float, float]) -> dict[str, float | int]:
    """Return counts, rate, Wilson CI, chance p-value and cluster CI for one cell."""
    correct, n = int(group["correct"].sum()), len(group)
    low, high = wilson_interval(correct, n)
    return {
        "n": n,
        "correct": correct,
        "rate": correct / n if n else math.nan,
        "ci_low": low,
        "ci_high": high,
        "p_vs_chance": p_above_chance(correct, n),
        "participants": int(group["participant"].nunique()),
        "cluster_low": cluster[0],
        "cluster_high": cluster[1],
    }


def recognition_rates(
    responses: pd.DataFrame, n_boot: int = N_BOOT, seed: int = 0
) -> pd.DataFrame:
    """Return per-ratio counts and rate with Wilson and cluster-bootstrap CIs, p vs 1/8."""
    intervals = cluster_bootstrap(responses, responses["time_ratio"], n_boot, seed)
    rows = [{"time_ratio": ratio, **_rate_row(group, intervals[ratio])}
            for ratio, group in responses.groupby("time_ratio", sort=True)]
    return pd.DataFrame(rows, columns=["time_ratio", *RATE_COLUMNS])


def property_rates(
    responses: pd.DataFrame, properties: Sequence[str], n_boot: int = N_BOOT, seed: int = 0
) -> pd.DataFrame:
    """Return rates per (ratio, shown property) and pooled over ratios ("all")."""
    by_cell = responses["time_ratio"].astype(str) + "|" + responses["shown_property"]
    per_cell = cluster_bootstrap(responses, by_cell, n_boot, seed)
    pooled = cluster_bootstrap(responses, responses["shown_property"], n_boot, seed)
    rows = []
    for ratio, by_ratio in responses.groupby("time_ratio", sort=True):
        for prop in properties:
            group = by_ratio[by_ratio["shown_property"] == prop]
            if len(group):
                row = _rate_row(group, per_cell[f"{ratio}|{prop}"])
                rows.append({"time_ratio": str(ratio), "property": prop, **row})
    for prop in properties:
        group = responses[responses["shown_property"] == prop]
        if len(group):
            rows.append({"time_ratio": "all", "property": prop,
                         **_rate_row(group, pooled[prop])})
    return pd.DataFrame(rows, columns=["time_ratio", "property", *RATE_COLUMNS])


def hu_chance(shown: float, chosen: float, total: float) -> float:
    """Return the mean Hu of one cell when the choices are shuffled over the clips."""
    if shown <= 0 or chosen <= 0 or total <= 0:
        return 0.0
    # Hits are then hypergeometric: `chosen` draws from `total` clips, `shown` of them this
    # property. Hu = hits^2 / (shown chosen), so its mean is E[hits^2] / (shown chosen).
    mean = chosen * shown / total
    variance = 0.0 if total <= 1 else (
        chosen * (shown / total) * ((total - shown) / total) * ((total - chosen) / (total - 1)))
    return (variance + mean**2) / (shown * chosen)


def participant_hu(responses: pd.DataFrame, properties: Sequence[str]) -> pd.DataFrame:
    """Return Hu, pc and hu_chance per participant, scope (a ratio or "all") and property."""
    rows = []
    for scope, part in _scopes(responses):
        for pid, answers in part.groupby("participant", sort=True):
            total = len(answers)
            shown_counts = answers["shown_property"].value_counts()
            chosen_counts = answers["chosen_property"].value_counts()
            hit_counts = answers.loc[answers["correct"] == 1, "shown_property"].value_counts()
            for prop in properties:
                shown = int(shown_counts.get(prop, 0))
                if shown == 0:
                    continue
                chosen = int(chosen_counts.get(prop, 0))
                hits = int(hit_counts.get(prop, 0))
                rows.append({
                    "time_ratio": scope, "property": prop, "participant": pid,
                    "shown": shown, "chosen": chosen, "hits": hits, "total": total,
                    "hu": hits**2 / (shown * chosen) if chosen else 0.0,
                    "pc": shown * chosen / total**2,
                    "hu_chance": hu_chance(shown, chosen, total),
                })
    return pd.DataFrame(rows, columns=["time_ratio", "property", "participant", "shown",
                                       "chosen", "hits", "total", "hu", "pc", "hu_chance"])


def wagner_test(hu: np.ndarray, pc: np.ndarray) -> float:
    """Return Wagner's one-sided paired t-test p of arcsin(sqrt(Hu)) above arcsin(sqrt(pc))."""
    diff = np.arcsin(np.sqrt(np.asarray(hu, float))) - np.arcsin(np.sqrt(np.asarray(pc, float)))
    # Rounding keeps float noise (1e-17) from counting as a difference.
    diff = np.round(diff, 12)
    if len(diff) < 2 or not diff.any():
        return 1.0
    if np.all(diff == diff[0]):
        # No spread: every participant equally far from chance.
        return 0.0 if diff[0] > 0 else 1.0
    return float(stats.ttest_1samp(diff, 0.0, alternative="greater").pvalue)


def _scopes(responses: pd.DataFrame) -> list[tuple[str, pd.DataFrame]]:
    """Return the answers per time ratio (labelled as in the tables) and pooled ("all")."""
    scopes = [(str(r), g) for r, g in responses.groupby("time_ratio", sort=True)]
    scopes.append(("all", responses))
    return scopes


def hu_permutation_p(
    responses: pd.DataFrame, properties: Sequence[str], n_perm: int = N_BOOT, seed: int = 0,
) -> dict[tuple[str, str], float]:
    """Return one-sided p that mean Hu exceeds chance, shuffling choices within participants.

    Under the null hypothesis each participant's choices do not depend on the clip shown,
    so any reordering of their choices over their clips is as likely as the one observed.
    The statistic is the mean Hu over participants; p = (1 + shuffles at least as high) /
    (1 + shuffles). Each participant keeps how often they chose every property, so
    response bias is in the null distribution.
    """
    index = {p: k for k, p in enumerate(properties)}
    rng = np.random.default_rng(seed)
    out: dict[tuple[str, str], float] = {}
    for scope, part in _scopes(responses):
        observed = np.zeros(len(properties))
        null = np.zeros((n_perm, len(properties)))
        counted = np.zeros(len(properties))
        for _, answers in part.groupby("participant", sort=True):
            shown = np.array([index.get(p, -1) for p in answers["shown_property"]])
            chosen = np.array([index.get(p, -1) for p in answers["chosen_property"]])
            onehot = (shown[:, None] == np.arange(len(properties))[None, :]).astype(float)
            n_shown = onehot.sum(axis=0)
            n_chosen = (chosen[:, None] == np.arange(len(properties))).sum(axis=0)
            denominator = n_shown * n_chosen
            safe = np.where(denominator > 0, denominator, 1.0)
            hits = (chosen == shown).astype(float) @ onehot
            observed += np.where(denominator > 0, hits**2 / safe, 0.0)
            shuffled = rng.permuted(np.tile(chosen, (n_perm, 1)), axis=1)
            null_hits = (shuffled == shown[None, :]).astype(float) @ onehot
            null += np.where(denominator > 0, null_hits**2 / safe, 0.0)
            counted += n_shown > 0
        for k, prop in enumerate(properties):
            if counted[k]:
                # Compare sums (the mean's denominator is the same on both sides).
                above = int(np.sum(null[:, k] >= observed[k] - 1e-12))
                out[(scope, prop)] = (1 + above) / (1 + n_perm)
    return out


def unbiased_hit_rates(
    responses: pd.DataFrame, properties: Sequence[str], n_perm: int = N_BOOT, seed: int = 0,
) -> pd.DataFrame:
    """Return mean Hu, pc and hu_chance per (ratio, property) with tests across people."""
    per_person = participant_hu(responses, properties)
    p_values = hu_permutation_p(responses, properties, n_perm, seed)
    rows = []
    for (scope, prop), group in per_person.groupby(["time_ratio", "property"], sort=False):
        rows.append({
            "time_ratio": scope, "property": prop, "participants": len(group),
            "hit_rate": float(group["hits"].sum() / group["shown"].sum()),
            "hu": float(group["hu"].mean()), "pc": float(group["pc"].mean()),
            "hu_chance": float(group["hu_chance"].mean()),
            "p_value": p_values[(str(scope), str(prop))],
            "p_vs_pc": wagner_test(group["hu"].to_numpy(), group["pc"].to_numpy()),
        })
    return pd.DataFrame(rows, columns=HU_COLUMNS)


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
    """Logistic GEE of correct ~ time_ratio, exchangeable within participant.

    Standard errors are the bias-reduced sandwich of Mancl and DeRouen (2001): the plain
    robust sandwich is too small with the twenty or so participants of a study.
    """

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
    covariance: str = GEE_COVARIANCE


def gee_trend(responses: pd.DataFrame) -> GeeTrend:
    """Fit a logistic GEE clustered by participant (bias-reduced SEs) to the ratio trend."""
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
            result = model.fit(cov_type="bias_reduced")
        except (np.linalg.LinAlgError, ValueError, ZeroDivisionError) as exc:
            return GeeTrend(None, None, None, None, None, None, None, participants, (),
                            f"GEE failed: {exc}")
        # A diverged fit's standard errors warn too (sqrt of a negative variance): caught.
        coef = float(result.params["time_ratio"])
        se = float(result.bse["time_ratio"])
        low, high = (float(v) for v in result.conf_int().loc["time_ratio"])
    messages = tuple(sorted({str(w.message) for w in caught}))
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
    report: dict = {"cochran_armitage": {
        **_finite(asdict(ca)), "note": "answers treated as independent"}}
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
    unbiased_hit_rates: pd.DataFrame = field(
        default_factory=lambda: pd.DataFrame(columns=HU_COLUMNS))
    n_boot: int = N_BOOT
    seed: int = 0
    #: The catalogue's property groups, and the results with each group's rows and columns
    #: merged (a group answer counts as right for every member shown).
    groups: dict[str, tuple[str, ...]] = field(default_factory=dict)
    group_confusions: dict[float, pd.DataFrame] = field(default_factory=dict)
    group_rates: pd.DataFrame = field(
        default_factory=lambda: pd.DataFrame(columns=["time_ratio", "group", "members",
                                                      *RATE_COLUMNS]))
    #: The catalogue's groups none of whose members the study showed (left out above).
    absent_groups: dict[str, tuple[str, ...]] = field(default_factory=dict)

    def no_group_note(self) -> str | None:
        """Return the sentence saying the study has no group, when the catalogue has some."""
        if self.groups or not self.absent_groups:
            return None
        names = ", ".join(f"{g} = {' or '.join(m)}" for g, m in self.absent_groups.items())
        return (f"no group in this study: none of the members of the catalogue's groups "
                f"({names}) was shown")

    def intervals_note(self) -> str:
        """Return the sentence saying which interval is which."""
        return INTERVALS_NOTE.format(n_boot=self.n_boot, seed=self.seed)

    def hu_note(self) -> str:
        """Return the sentences defining Hu, its chance levels and its two tests."""
        return HU_NOTE.format(n_perm=self.n_boot, seed=self.seed)


def merge_groups(responses: pd.DataFrame,
                 groups: Mapping[str, Sequence[str]]) -> pd.DataFrame:
    """Return the answers with each group's members (shown and chosen) named by the group."""
    label = {m: g for g, members in groups.items() for m in members}
    merged = responses.copy()
    merged["shown_property"] = merged["shown_property"].map(lambda p: label.get(p, p))
    merged["chosen_property"] = merged["chosen_property"].map(lambda p: label.get(p, p))
    merged["correct"] = (merged["shown_property"] == merged["chosen_property"]).astype(int)
    return merged


def group_level(
    responses: pd.DataFrame, properties: Sequence[str], groups: Mapping[str, Sequence[str]],
    n_boot: int = N_BOOT, seed: int = 0,
) -> tuple[dict[float, pd.DataFrame], pd.DataFrame]:
    """Return confusion matrices and rates with each group's rows and columns merged."""
    merged = merge_groups(responses, groups)
    label = {m: g for g, members in groups.items() for m in members}
    units = list(dict.fromkeys(label.get(p, p) for p in properties))
    ratios = sorted(float(r) for r in merged["time_ratio"].unique())
    confusions = {r: confusion_matrix(merged, r, units) for r in ratios}
    rates = property_rates(merged, units, n_boot, seed).rename(columns={"property": "group"})
    members = {u: ";".join(groups.get(u, (u,))) for u in units}
    rates.insert(2, "members", rates["group"].map(members))
    return confusions, rates


def analyse_recognition(
    responses: pd.DataFrame, properties: Sequence[str], n_boot: int = N_BOOT, seed: int = 0,
    groups: Mapping[str, Sequence[str]] | None = None,
) -> RecognitionResults:
    """Compute confusion matrices, rates, per-property rates, Hu and trend tests.

    With `groups` (the catalogue's property groups), also the group-level matrices and
    rates; a chosen group name is wrong at the property level.
    """
    # Instructed-response (catch) trials say nothing about recognition.
    responses = drop_catch(responses)
    ratios = sorted(float(r) for r in responses["time_ratio"].unique())
    rates = recognition_rates(responses, n_boot, seed)
    results = RecognitionResults(
        confusions={r: confusion_matrix(responses, r, properties) for r in ratios},
        rates=rates,
        property_rates=property_rates(responses, properties, n_boot, seed),
        trend=trend_report(responses, rates),
        unbiased_hit_rates=unbiased_hit_rates(responses, properties, n_boot, seed),
        n_boot=n_boot,
        seed=seed,
    )
    if not groups:
        return results
    shown = set(responses["shown_property"].astype(str))
    present = {g: tuple(m) for g, m in groups.items() if shown & set(m)}
    absent = {g: tuple(m) for g, m in groups.items() if g not in present}
    if not present:
        # Merging no group would only repeat the property-level tables.
        return replace(results, absent_groups=absent)
    group_confusions, group_rates = group_level(responses, properties, present, n_boot, seed)
    return replace(results, groups=present, group_confusions=group_confusions,
                   group_rates=group_rates, absent_groups=absent)


def ratio_label(ratio: float) -> str:
    """Return a file-name label for a time ratio (1.0 -> "1", 1.5 -> "1.5")."""
    return f"{ratio:g}"
