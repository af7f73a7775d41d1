"""The adaptive rating model: posterior, plan stability, clip allocation and bad input."""

from __future__ import annotations

import numpy as np
import pytest

from planner.adaptive import (
    MIN_CLIPS,
    Answer,
    RaterModel,
    check_adaptive,
    default_space,
    fit_posterior,
    next_clips,
    plan_stability,
    resolve_k,
)
from planner.catalogue import load_catalogue
from planner.generator import plan_sequence
from planner.utilities import TABLE2_PATH, load_utilities


@pytest.fixture(scope="module")
def space():
    return default_space()


@pytest.fixture(scope="module")
def clips():
    table = load_utilities(TABLE2_PATH)
    defaults = set(load_catalogue().default_sequence)
    out = []
    for prop in table.properties:
        for element, values in table.elements(prop).items():
            for reps, u in enumerate(values, start=1):
                if u is not None and element not in defaults:
                    out.append({"id": f"{prop}|{element}|{reps}", "kind": "rating",
                                "property": prop, "element": element, "repetitions": reps,
                                "utility": u})
    return out


def simulate(clips, people: int, seed: int, per_clip=None):
    """Return answers of `people` raters: Table II + offset (sd 0.5) + noise (sd 0.8)."""
    rng = np.random.default_rng(seed)
    answers = []
    for p in range(people):
        offset = rng.normal(0, 0.5)
        for clip in per_clip or clips:
            value = np.clip(np.rint(clip["utility"] + offset + rng.normal(0, 0.8)), -3, 3)
            answers.append(Answer(f"p{p}", clip["id"], float(value)))
    return answers


def test_the_space_plans_the_table_as_the_planner_does(space) -> None:
    plans = space.plans([], np.zeros((1, 0)))
    for prop in space.properties:
        for j, ratio in enumerate(space.ratios):
            expected = plan_sequence(prop, ratio, utilities=load_utilities(TABLE2_PATH))
            assert space.steps(prop, int(plans[prop][0, j])) == expected.sequence()


def test_posterior_recovers_utilities_and_separates_rater_offsets(clips) -> None:
    # A lenient and a strict rater who rated different halves: means alone would mix their
    # offsets into the clips, the model with rater offsets takes them out.
    inner = [c for c in clips if abs(c["utility"]) <= 1.9]
    half = len(inner) // 2
    answers = [Answer("lenient", c["id"], c["utility"] + 1.0) for c in inner[:half]]
    answers += [Answer("strict", c["id"], c["utility"] - 1.0) for c in inner[half:]]
    answers += [Answer(who, c["id"], c["utility"] + d)
                for c in inner[:20] for who, d in (("lenient", 1.0), ("strict", -1.0))]
    post = fit_posterior(inner, answers, RaterModel(noise_sd=0.3, offset_sd=1.0))
    truth = np.array([c["utility"] for c in inner])
    # With two raters the overall level is partly the prior's; differences are the data's.
    centred = (post.mean - post.mean.mean()) - (truth - truth.mean())
    assert np.max(np.abs(centred)) < 0.1
    means = {c["id"]: np.mean([a.rating for a in answers if a.clip == c["id"]]) for c in inner}
    assert max(abs(means[c["id"]] - c["utility"]) for c in inner) == pytest.approx(1.0)


def test_moment_estimates_match_the_simulated_deviations(clips) -> None:
    post = fit_posterior(clips, simulate(clips, 20, seed=1))
    assert post.estimated
    assert post.model.noise_sd == pytest.approx(0.85, abs=0.12)
    assert post.model.offset_sd == pytest.approx(0.5, abs=0.25)
    few = fit_posterior(clips, simulate(clips, 2, seed=1))
    assert not few.estimated and few.model == RaterModel()


def test_plans_become_more_stable_with_more_participants(clips, space) -> None:
    none = plan_stability(clips, [], space=space, draws=300)
    many = plan_stability(clips, simulate(clips, 20, seed=2), space=space, draws=300)
    assert none.any_change > 0.99
    assert many.change.mean() < none.change.mean()
    assert many.change.shape == (8, 5)
    # A plan whose rival is far behind (smelly at ratio 1: 5.40 against 2.95) is settled.
    assert many.change[7, 0] < 0.05
    assert not many.stable and "not stable yet" in many.summary()


def test_a_tolerance_ignores_changes_smaller_than_it(clips, space) -> None:
    answers = simulate(clips, 20, seed=3)
    exact = plan_stability(clips, answers, space=space, draws=300)
    loose = plan_stability(clips, answers, space=space, draws=300, tolerance=0.5)
    assert np.all(loose.change <= exact.change)
    assert loose.any_change < exact.any_change


def test_allocation_returns_k_distinct_clips_and_skips_settled_ones(clips, space) -> None:
    answers = simulate(clips, 10, seed=4)
    chosen = next_clips(clips, answers, 30, space=space)
    assert len(chosen) == len(set(chosen)) == 30
    ids = {c["id"] for c in clips}
    assert set(chosen) <= ids
    # Smelly's cover while grasp (5.40 plan at ratio 1 and far ahead) is not worth rating.
    assert "smelly|cover while grasp|1" not in chosen[:10]


def test_concurrent_arrivals_get_different_clips(clips, space) -> None:
    # At launch many join at once: each arrival's leased clips count as (soon) rated.
    first = next_clips(clips, [], 20, space=space)
    in_flight = [Answer("arriving", c, None) for c in first]
    second = next_clips(clips, in_flight, 20, space=space)
    assert len(set(first) & set(second)) <= 12
    # Later, in-flight ratings still move the next arrival's choice.
    answers = simulate(clips, 6, seed=5)
    first = next_clips(clips, answers, 20, space=space)
    second = next_clips(clips, answers + [Answer("arriving", c, None) for c in first], 20,
                        space=space)
    assert set(second) != set(first)


@pytest.mark.parametrize(("k", "message"), [
    (200, "more than the study's 117 clips"),
    (1, "below the 2 that counterbalancing"),
    (True, "whole number"),
    (2.5, "whole number"),
])
def test_bad_k_is_refused_naming_it(clips, k, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        next_clips(clips, [], k)


def test_default_k_is_a_third_of_the_clips() -> None:
    assert resolve_k(117, None) == 39
    assert resolve_k(3, None) == MIN_CLIPS


def test_bad_requests_are_refused_naming_what_is_wrong(clips, space) -> None:
    with pytest.raises(ValueError, match="rating studies only, not a recognition study"):
        check_adaptive("recognition", clips, 10)
    with pytest.raises(ValueError, match="needs rating clips"):
        next_clips([{**clips[0], "kind": "recognition"}, *clips[1:]], [], 5)
    with pytest.raises(ValueError, match="appears twice"):
        next_clips([clips[0], clips[0]], [], 2)
    with pytest.raises(ValueError, match="not in the study's clip list"):
        next_clips(clips, [Answer("p", "nope", 1)], 5)
    with pytest.raises(ValueError, match=r"rating 7 of clip .* outside -3\.\.3"):
        next_clips(clips, [Answer("p", clips[0]["id"], 7)], 5)
    with pytest.raises(ValueError, match="not an option the planner offers"):
        check_adaptive("rating", [{**clips[0], "element": "juggle"}, clips[1]], 2)
    with pytest.raises(ValueError, match="at least 2 clips"):
        check_adaptive("rating", clips[:1], None)
    with pytest.raises(ValueError, match="noise_sd must be a positive number"):
        RaterModel(noise_sd=0)
    assert check_adaptive("rating", clips, None, space=space) == 39
