"""Recognition statistics against textbook values and the published layout."""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner
from statsmodels.stats.contingency_tables import Table

from analysis.inputs import METHOD_PROPERTIES, validate_recognition
from analysis.recognition import (
    analyse_recognition,
    cluster_bootstrap,
    cochran_armitage,
    confusion_matrix,
    gee_trend,
    hu_chance,
    hu_permutation_p,
    p_above_chance,
    participant_hu,
    recognition_rates,
    unbiased_hit_rates,
    wilson_interval,
)
from planner.common.cli import main

RATIOS = (1.0, 1.5, 2.0, 2.5, 3.0)


@pytest.mark.parametrize(
    ("correct", "n", "low", "high"),
    [
        (8, 10, 0.4902, 0.9433),
        # Newcombe (1998), Statistics in Medicine 17:857, Table I, method 3 (Wilson score).
        (81, 263, 0.2553, 0.3662),
        (15, 148, 0.0624, 0.1605),
        (0, 20, 0.0000, 0.1611),
        (1, 29, 0.0061, 0.1718),
    ],
)
def test_wilson_matches_textbook(correct: int, n: int, low: float, high: float) -> None:
    got_low, got_high = wilson_interval(correct, n)
    assert got_low == pytest.approx(low, abs=5e-5)
    assert got_high == pytest.approx(high, abs=5e-5)


@pytest.mark.parametrize(("correct", "n"), [(5, 20), (1, 20), (12, 20), (0, 8), (40, 160)])
def test_binomial_tail_equals_the_summed_pmf(correct: int, n: int) -> None:
    p = 1 / 8
    by_hand = sum(math.comb(n, k) * p**k * (1 - p) ** (n - k) for k in range(correct, n + 1))
    assert p_above_chance(correct, n) == pytest.approx(by_hand, rel=1e-10)


def test_cochran_armitage_by_hand_and_against_linear_by_linear() -> None:
    correct, n, scores = [2, 5, 9], [10, 10, 10], [1.0, 2.0, 3.0]
    result = cochran_armitage(correct, n, scores)
    # By hand from the textbook formula, pooled proportion 16/30.
    p_bar = 16 / 30
    numerator = 1 * (2 - 10 * p_bar) + 2 * (5 - 10 * p_bar) + 3 * (9 - 10 * p_bar)
    variance = p_bar * (1 - p_bar) * (10 * (1 + 4 + 9) - (10 * 6) ** 2 / 30)
    assert result.statistic == pytest.approx(numerator / math.sqrt(variance))
    # statsmodels' linear-by-linear statistic differs only by the factor sqrt((N-1)/N).
    table = np.array([correct, [m - c for m, c in zip(n, correct, strict=True)]])
    lbl = Table(table).test_ordinal_association(row_scores=np.array([1.0, 0.0]),
                                                col_scores=np.array(scores))
    assert abs(result.statistic) == pytest.approx(abs(lbl.zscore) * math.sqrt(30 / 29))
    assert result.p_increasing < 0.01


def _simulated_responses(seed: int, participants: int = 20) -> pd.DataFrame:
    """Return answers whose recognition rate rises with the time ratio."""
    rng = np.random.default_rng(seed)
    rows = []
    for p in range(participants):
        for ratio in RATIOS:
            rate = 0.1 + 0.25 * (ratio - 1)
            for shown in METHOD_PROPERTIES:
                if rng.random() < rate:
                    chosen = shown
                else:
                    chosen = str(rng.choice([q for q in METHOD_PROPERTIES if q != shown]))
                rows.append({"participant": f"p{p}", "time_ratio": ratio,
                             "shown_property": shown, "chosen_property": chosen})
    return validate_recognition(pd.DataFrame(rows))


def test_confusion_layout_columns_shown_rows_chosen_with_unequal_cells() -> None:
    df = _simulated_responses(1)
    # Drop some answers so the columns have unequal counts.
    df = df.drop(df.index[(df["shown_property"] == "hot") & (df["participant"] == "p3")])
    matrix = confusion_matrix(df, 1.0, METHOD_PROPERTIES)
    assert list(matrix.columns) == list(METHOD_PROPERTIES)
    assert list(matrix.index) == list(METHOD_PROPERTIES)
    at_one = df[df["time_ratio"] == 1.0]
    for shown in METHOD_PROPERTIES:
        assert matrix[shown].sum() == (at_one["shown_property"] == shown).sum()
        hits = ((at_one["shown_property"] == shown) & (at_one["chosen_property"] == shown)).sum()
        assert matrix.loc[shown, shown] == hits
    assert matrix["hot"].sum() == 19 and matrix["cold"].sum() == 20


def test_rates_trend_and_gee_detect_a_rising_rate() -> None:
    df = _simulated_responses(2)
    rates = recognition_rates(df)
    assert rates["time_ratio"].tolist() == list(RATIOS)
    assert rates["n"].tolist() == [160] * 5
    assert rates["rate"].iloc[-1] > rates["rate"].iloc[0]
    assert (rates["ci_low"] <= rates["rate"]).all() and (rates["rate"] <= rates["ci_high"]).all()
    assert rates["p_vs_chance"].iloc[-1] < 1e-6
    gee = gee_trend(df)
    assert gee.error is None
    assert gee.coefficient is not None and gee.coefficient > 0
    assert gee.p_value is not None and gee.p_value < 0.001
    assert gee.participants == 20


def test_gee_is_skipped_without_several_participants() -> None:
    df = _simulated_responses(3, participants=1)
    assert gee_trend(df).error is not None
    results = analyse_recognition(df, METHOD_PROPERTIES)
    assert results.trend["gee"]["error"] is not None
    assert results.trend["cochran_armitage"]["statistic"] is not None


def test_cli_recognition_on_files(tmp_path: Path) -> None:
    df = _simulated_responses(4)
    df["plausible"] = df["chosen_property"] + ";" + df["shown_property"]
    source = tmp_path / "recognition.csv"
    df.drop(columns=["correct"]).to_csv(source, index=False)
    out = tmp_path / "results"
    result = CliRunner().invoke(main, ["analyze", "recognition", "--responses", str(source),
                                       "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "ratio 3:" in result.output and "Cochran-Armitage" in result.output
    # The output says which interval is which.
    assert "Wilson 95% CI (ci_low, ci_high) treats every answer as independent" in result.output
    assert "resamples whole participants (2000 resamples, seed 0" in result.output
    assert "cluster bootstrap 95% CI" in result.output and "unbiased hit rate Hu" in result.output
    assert "bias-reduced sandwich (Mancl and DeRouen 2001)" in result.output
    names = sorted(p.name for p in out.iterdir())
    # The catalogue declares property groups, so group-level tables come beside them.
    assert names == sorted([f"confusion_{r:g}.csv" for r in RATIOS]
                           + [f"group_confusion_{r:g}.csv" for r in RATIOS]
                           + ["recognition_rates.csv", "property_rates.csv", "trend.json",
                              "unbiased_hit_rates.csv", "exclusions.json", "group_rates.csv"])
    rates = pd.read_csv(out / "recognition_rates.csv")
    assert list(rates.columns) == ["time_ratio", "n", "correct", "rate", "ci_low", "ci_high",
                                   "p_vs_chance", "participants", "cluster_low",
                                   "cluster_high"]
    hu = pd.read_csv(out / "unbiased_hit_rates.csv")
    assert set(hu["time_ratio"].astype(str)) == {*(f"{r}" for r in RATIOS), "all"}
    assert (hu["participants"] == 20).all()
    matrix = pd.read_csv(out / "confusion_2.5.csv", index_col=0)
    assert matrix.to_numpy().sum() == 160
    assert matrix.loc["light", "light"] == ((df["time_ratio"] == 2.5)
                                            & (df["shown_property"] == "light")
                                            & (df["chosen_property"] == "light")).sum()
    per_property = pd.read_csv(out / "property_rates.csv")
    assert set(per_property["time_ratio"]) == {*(f"{r}" for r in RATIOS), "all"}
    trend = json.loads((out / "trend.json").read_text())
    assert trend["cochran_armitage"]["statistic"] > 0
    assert trend["gee"]["coefficient"] > 0


def test_gee_reports_complete_separation_instead_of_failing() -> None:
    # Everyone wrong at ratio 1 and right at ratio 2: the logistic slope diverges.
    rows = [{"participant": f"p{p}", "time_ratio": ratio, "shown_property": shown,
             "chosen_property": shown if ratio == 2.0 else "cold"}
            for p in range(6) for ratio in (1.0, 2.0) for shown in ("heavy", "slippery")]
    df = validate_recognition(pd.DataFrame(rows))
    gee = gee_trend(df)
    assert gee.error is not None and "separate completely" in gee.error
    assert gee.odds_ratio_per_unit is None
    results = analyse_recognition(df, METHOD_PROPERTIES)
    json.dumps(results.trend, allow_nan=False)
    assert results.trend["cochran_armitage"]["p_increasing"] < 0.001


def _clustered(seed: int, person_sd: float, participants: int = 20) -> pd.DataFrame:
    """Return answers where each participant has their own recognition rate."""
    rng = np.random.default_rng(seed)
    rows = []
    for p in range(participants):
        # A participant-level random effect on the logit scale (0: everyone alike).
        ability = rng.normal(0.0, person_sd)
        for ratio in RATIOS:
            rate = 1 / (1 + math.exp(-(-1.0 + 0.6 * (ratio - 1) + ability)))
            for shown in METHOD_PROPERTIES:
                chosen = shown if rng.random() < rate else str(
                    rng.choice([q for q in METHOD_PROPERTIES if q != shown]))
                rows.append({"participant": f"p{p}", "time_ratio": ratio,
                             "shown_property": shown, "chosen_property": chosen})
    return validate_recognition(pd.DataFrame(rows))


def _width_ratio(rates: pd.DataFrame) -> float:
    """Return the mean of cluster-bootstrap CI width over Wilson CI width."""
    cluster = rates["cluster_high"] - rates["cluster_low"]
    wilson = rates["ci_high"] - rates["ci_low"]
    return float((cluster / wilson).mean())


def test_cluster_interval_widens_with_a_participant_random_effect() -> None:
    ratios_clustered, ratios_alike = [], []
    for seed in range(4):
        ratios_clustered.append(_width_ratio(recognition_rates(_clustered(seed, 1.5),
                                                               n_boot=1000, seed=seed)))
        ratios_alike.append(_width_ratio(recognition_rates(_clustered(seed, 0.0),
                                                           n_boot=1000, seed=seed)))
    # People who differ make their eight answers per ratio move together.
    assert float(np.mean(ratios_clustered)) > 1.4, ratios_clustered
    # Without a person effect, resampling people gives about the Wilson width.
    assert 0.75 < float(np.mean(ratios_alike)) < 1.15, ratios_alike


def test_published_counts_and_rates_stay_exactly_as_before() -> None:
    df = _clustered(7, 1.0)
    rates = recognition_rates(df, n_boot=200)
    for ratio, group in df.groupby("time_ratio"):
        row = rates.set_index("time_ratio").loc[ratio]
        assert row["n"] == len(group) and row["correct"] == group["correct"].sum()
        assert row["rate"] == group["correct"].sum() / len(group)
        low, high = wilson_interval(int(group["correct"].sum()), len(group))
        assert (row["ci_low"], row["ci_high"]) == (low, high)
        assert row["cluster_low"] <= row["rate"] <= row["cluster_high"]
        assert row["participants"] == 20


def test_cluster_bootstrap_is_seeded() -> None:
    df = _clustered(8, 1.0)
    first = cluster_bootstrap(df, df["time_ratio"], n_boot=300, seed=4)
    assert first == cluster_bootstrap(df, df["time_ratio"], n_boot=300, seed=4)
    assert first != cluster_bootstrap(df, df["time_ratio"], n_boot=300, seed=5)


def test_hu_chance_is_the_mean_hu_over_every_shuffle_of_the_choices() -> None:
    shown = ["hot", "hot", "cold", "light", "light", "light"]
    chosen = ["light", "hot", "light", "light", "cold", "light"]
    found: dict[str, list[float]] = {p: [] for p in set(shown)}
    for order in set(itertools.permutations(chosen)):
        # One participant, one ratio, six clips (hot and light shown more than once).
        frame = pd.DataFrame({"participant": "p", "time_ratio": 1.0, "shown_property": shown,
                              "chosen_property": list(order)})
        frame["correct"] = (frame["shown_property"] == frame["chosen_property"]).astype(int)
        per_person = participant_hu(frame, ["hot", "cold", "light"])
        for row in per_person[per_person["time_ratio"] == "1.0"].itertuples(index=False):
            found[row.property].append(row.hu)
    for prop, values in found.items():
        n_shown, n_chosen = shown.count(prop), chosen.count(prop)
        assert float(np.mean(values)) == pytest.approx(hu_chance(n_shown, n_chosen, 6))
        # Wagner's pc is the large-count limit; with counts this small it sits below.
        assert hu_chance(n_shown, n_chosen, 6) > n_shown * n_chosen / 36


def _biased(seed: int, participants: int, light: float) -> pd.DataFrame:
    """Return answers that call a clip light with probability `light`, whatever it shows.

    Otherwise heavy is recognised and every other answer is a guess.
    """
    rng = np.random.default_rng(seed)
    rows = []
    for p in range(participants):
        for ratio in RATIOS:
            for shown in METHOD_PROPERTIES:
                if rng.random() < light:
                    chosen = "light"
                elif shown == "heavy":
                    chosen = "heavy"
                else:
                    chosen = str(rng.choice(METHOD_PROPERTIES))
                rows.append({"participant": f"p{p}", "time_ratio": ratio,
                             "shown_property": shown, "chosen_property": chosen})
    return validate_recognition(pd.DataFrame(rows))


def test_a_property_given_to_every_clip_has_a_high_hit_rate_but_hu_at_chance() -> None:
    df = _biased(0, participants=20, light=1.0)
    results = analyse_recognition(df, METHOD_PROPERTIES, n_boot=200)
    light = results.property_rates.set_index(["time_ratio", "property"]).loc[("1.0", "light")]
    assert light["rate"] == 1.0 and light["p_vs_chance"] < 1e-12
    hu = results.unbiased_hit_rates.set_index(["time_ratio", "property"])
    for ratio in RATIOS:
        row = hu.loc[(str(ratio), "light")]
        assert row["hu"] == pytest.approx(row["hu_chance"]) == pytest.approx(1 / 8)
        assert row["pc"] == pytest.approx(1 / 8)
        assert row["p_value"] == 1.0 and row["p_vs_pc"] == 1.0


@pytest.mark.slow
def test_hu_of_a_response_bias_stays_at_chance_while_pc_would_call_it_above() -> None:
    df = _biased(1, participants=200, light=0.7)
    light = df[df["shown_property"] == "light"]
    assert light["correct"].mean() > 0.7
    per_person = participant_hu(df, METHOD_PROPERTIES)
    light_hu = per_person[(per_person["property"] == "light")
                          & (per_person["time_ratio"] != "all")]
    # Around its exact chance level on average; above Wagner's pc by the small-count term.
    assert abs(float((light_hu["hu"] - light_hu["hu_chance"]).mean())) < 0.015
    assert float((light_hu["hu"] - light_hu["pc"]).mean()) > 0.03
    table = unbiased_hit_rates(df, METHOD_PROPERTIES, n_perm=500).set_index(
        ["time_ratio", "property"])
    # Heavy is really recognised: no shuffle of the choices reaches its Hu.
    assert table.loc[("all", "heavy"), "p_value"] == pytest.approx(1 / 501)


def test_hu_permutation_test_keeps_its_level_under_response_bias() -> None:
    # Light is chosen whatever is shown, so "light above chance" is false in every data set.
    rejected = []
    for seed in range(40):
        df = _biased(seed, participants=20, light=0.7)
        p = hu_permutation_p(df[df["time_ratio"] == 1.0], METHOD_PROPERTIES, n_perm=200,
                             seed=seed)
        rejected.append(p[("1.0", "light")] < 0.05)
    # A 5% test; 40 data sets put more than 4 rejections beyond chance variation.
    assert sum(rejected) <= 4, sum(rejected)


def test_hu_permutation_test_is_seeded() -> None:
    df = _clustered(2, 1.0)
    first = hu_permutation_p(df, METHOD_PROPERTIES, n_perm=200, seed=1)
    assert first == hu_permutation_p(df, METHOD_PROPERTIES, n_perm=200, seed=1)
    assert all(1 / 201 <= p <= 1.0 for p in first.values())


def test_catch_trials_never_enter_the_recognition_estimates() -> None:
    df = _simulated_responses(5)
    catch = pd.DataFrame({"participant": [f"p{p}" for p in range(20)], "time_ratio": 1.0,
                          "shown_property": "hot", "chosen_property": "hot",
                          "catch_expected": "hot"})
    with_catch = validate_recognition(pd.concat([df.drop(columns="correct"), catch],
                                                ignore_index=True))
    plain = analyse_recognition(df, METHOD_PROPERTIES, n_boot=200)
    both = analyse_recognition(with_catch, METHOD_PROPERTIES, n_boot=200)
    pd.testing.assert_frame_equal(plain.rates, both.rates)
    pd.testing.assert_frame_equal(plain.unbiased_hit_rates, both.unbiased_hit_rates)
    assert plain.confusions[1.0].equals(both.confusions[1.0])


def test_gee_uses_the_bias_reduced_sandwich() -> None:
    import statsmodels.api as sm

    df = _clustered(3, 1.0).sort_values(["participant", "time_ratio"]).reset_index(drop=True)
    gee = gee_trend(df)
    assert gee.covariance.startswith("bias-reduced sandwich (Mancl and DeRouen")
    model = sm.GEE(df["correct"].astype(float), sm.add_constant(df[["time_ratio"]]),
                   groups=df["participant"], family=sm.families.Binomial(),
                   cov_struct=sm.cov_struct.Exchangeable())
    robust = model.fit().bse["time_ratio"]
    reduced = model.fit(cov_type="bias_reduced").bse["time_ratio"]
    assert gee.std_error == pytest.approx(reduced)
    assert reduced > robust


def test_group_level_rates_merge_rows_and_columns(tmp_path) -> None:
    """Hot shown and cold (or the group name) chosen is right at the temperature level."""
    from click.testing import CliRunner

    from planner.common.cli import main

    rows = []
    answers = {"hot": ["hot", "cold", "temperature", "smelly"],
               "cold": ["cold", "hot", "hot", "sticky"],
               "heavy": ["heavy", "heavy", "light", "heavy"]}
    for shown, chosen in answers.items():
        for p, answer in enumerate(chosen):
            rows.append({"participant": f"p{p}", "time_ratio": 1.0, "shown_property": shown,
                         "chosen_property": answer})
    path = tmp_path / "recognition.csv"
    pd.DataFrame(rows).to_csv(path, index=False)
    out = tmp_path / "out"
    result = CliRunner().invoke(main, ["analyze", "recognition", "--responses", str(path),
                                       "--out", str(out), "--n-boot", "200",
                                       "--no-exclusions"])
    assert result.exit_code == 0, result.output
    groups = pd.read_csv(out / "group_rates.csv")
    temperature = groups[(groups["group"] == "temperature") & (groups["time_ratio"] == "1.0")]
    # 3 of 4 hot answers and 3 of 4 cold answers are a temperature answer.
    assert temperature["correct"].item() == 6 and temperature["n"].item() == 8
    assert temperature["members"].item() == "hot;cold"
    heavy = groups[(groups["group"] == "heavy") & (groups["time_ratio"] == "1.0")]
    assert heavy["correct"].item() == 3
    properties = pd.read_csv(out / "property_rates.csv")
    hot = properties[(properties["property"] == "hot") & (properties["time_ratio"] == "1.0")]
    assert hot["correct"].item() == 1
    matrix = pd.read_csv(out / "confusion_1.csv", index_col=0)
    assert matrix.loc["temperature", "hot"] == 1
    merged = pd.read_csv(out / "group_confusion_1.csv", index_col=0)
    assert merged.loc["temperature", "temperature"] == 6
    assert "temperature" in result.output and "6/8" in result.output
