"""Simulated rating studies: the full design with 20 participants against the adaptive one.

Simulated participants rate clips whose true utilities are Table II's, with the rating
model the bots use (a per-rater offset and noise, rounded and clipped to -3..3); one
MixedLM fit of a full-design study checks that those sizes are what the mixed model
estimates. For every seed, the full design (every participant rates every clip) and the
adaptive design (each arrival gets K clips from planner.adaptive.next_clips) are scored
after every participant: the share of the 40 plans (8 properties x 5 ratios) under the
posterior-mean utilities that equal the plans under the true table. Prints ratings used
and plan agreement for both, the ratings the adaptive design needs to reach the full
design's final agreement, and writes the curves to docs/adaptive.png.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from analysis.simulate import RatingModel
from planner.adaptive import (
    Answer,
    PlanSpace,
    default_space,
    fit_posterior,
    next_clips,
    plan_stability,
)
from planner.catalogue import load_catalogue
from planner.common.method import PROPERTIES
from planner.utilities import TABLE2_PATH, load_utilities

FULL_PARTICIPANTS = 20
GOAL_SHARE = 0.60
FIGURE = Path(__file__).resolve().parent.parent / "docs" / "adaptive.png"


def table2_clips() -> list[dict[str, Any]]:
    """Return one rating clip per rated Table II entry, with its true utility."""
    table = load_utilities(TABLE2_PATH)
    defaults = set(load_catalogue().default_sequence)
    clips = []
    for prop in PROPERTIES:
        for element, values in table.elements(prop).items():
            for reps, utility in enumerate(values, start=1):
                if utility is None or element in defaults:
                    continue
                clips.append({"id": f"{prop}|{element}|{reps}", "kind": "rating",
                              "property": prop, "element": element, "repetitions": reps,
                              "utility": float(utility)})
    return clips


def agreement(space: PlanSpace, clips: list[dict[str, Any]], answers: list[Answer],
              truth: dict[str, Any]) -> float:
    """Return the share of plans under the posterior mean equal to the true table's plans."""
    post = fit_posterior(clips, answers)
    found = space.plans(post.keys, post.mean)
    same = [np.mean(found[p] == truth[p]) for p in space.properties]
    return float(np.mean(same))


def full_design(space: PlanSpace, clips: list[dict[str, Any]], truth: dict[str, Any],
                seed: int, model: RatingModel) -> list[tuple[int, float]]:
    """Return (ratings, agreement) after each of 20 participants rating every clip."""
    rng = np.random.default_rng(seed)
    answers: list[Answer] = []
    curve = []
    for person in range(FULL_PARTICIPANTS):
        offset = model.participant_offset(rng)
        for clip in clips:
            answers.append(Answer(f"f{person}", clip["id"],
                                  model.rate(clip["utility"], offset, rng)))
        curve.append((len(answers), agreement(space, clips, answers, truth)))
    return curve


def adaptive_design(space: PlanSpace, clips: list[dict[str, Any]], truth: dict[str, Any],
                    seed: int, model: RatingModel, k: int, budget: int,
                    ) -> tuple[list[tuple[int, float]], int | None, float]:
    """Return (ratings, agreement) per arrival, the ratings when the plans were called stable
    and the seconds spent choosing clips."""
    rng = np.random.default_rng(seed)
    utility = {c["id"]: c["utility"] for c in clips}
    answers: list[Answer] = []
    curve, stable_at, choosing = [], None, 0.0
    person = 0
    while len(answers) + k <= budget:
        start = time.process_time()
        chosen = next_clips(clips, answers, k, space=space, seed=seed * 1000 + person)
        choosing += time.process_time() - start
        offset = model.participant_offset(rng)
        for clip_id in chosen:
            answers.append(Answer(f"a{person}", clip_id, model.rate(utility[clip_id], offset,
                                                                     rng)))
        person += 1
        curve.append((len(answers), agreement(space, clips, answers, truth)))
        if stable_at is None and person % 5 == 0 and \
                plan_stability(clips, answers, space=space, draws=500).stable:
            stable_at = len(answers)
    return curve, stable_at, choosing / max(person, 1)


def mixed_check(clips: list[dict[str, Any]], model: RatingModel) -> str:
    """Return the MixedLM's offset and noise estimates on one simulated full-design study."""
    import pandas as pd
    import statsmodels.formula.api as smf

    from analysis.utilities import fit_mixed

    rng = np.random.default_rng(12345)
    rows = []
    for person in range(FULL_PARTICIPANTS):
        offset = model.participant_offset(rng)
        for clip in clips:
            rows.append({"participant": f"m{person}", "property": clip["property"],
                         "element": clip["element"], "repetitions": clip["repetitions"],
                         "rating": model.rate(clip["utility"], offset, rng)})
    frame = pd.DataFrame(rows)
    # The analysis's fit picks the optimiser; refit with it to read both variances.
    fit = fit_mixed(frame)
    frame = frame.assign(clip=frame["property"] + "|" + frame["element"] + "|"
                         + frame["repetitions"].astype(str))
    result = smf.mixedlm("rating ~ 0 + C(clip)", frame, groups=frame["participant"]).fit(
        method=[fit.optimiser or "powell"], reml=True)
    offset_sd = float(np.sqrt(np.asarray(result.cov_re).ravel()[0]))
    post = fit_posterior(clips, [Answer(r["participant"], f"{r['property']}|{r['element']}|"
                                        f"{r['repetitions']}", r["rating"]) for r in rows])
    return (f"simulated with offset sd {model.offset_sd}, noise sd {model.noise_sd} (before "
            f"rounding); MixedLM ({fit.optimiser}) on one full study estimates offset sd "
            f"{offset_sd:.2f}, noise sd {float(np.sqrt(result.scale)):.2f}; the adaptive "
            f"model's moment estimates: offset sd {post.model.offset_sd:.2f}, noise sd "
            f"{post.model.noise_sd:.2f}")


def ceiling(space: PlanSpace, clips: list[dict[str, Any]], truth: dict[str, Any],
            model: RatingModel) -> float:
    """Return the plan agreement of the expected ratings, which rounding and clipping bias."""
    from scipy import stats

    spread = float(np.hypot(model.offset_sd, model.noise_sd))
    levels = np.arange(-3, 4)
    expected = []
    for clip in clips:
        # P(rating = k): the latent value rounds to k, the ends take the tails.
        upper = stats.norm.cdf((levels + 0.5 - clip["utility"]) / spread)
        upper[-1] = 1.0
        probs = np.diff(np.r_[0.0, upper])
        expected.append(float(probs @ levels))
    found = space.plans([(c["property"], c["element"], c["repetitions"]) for c in clips],
                        np.array(expected))
    return float(np.mean([np.mean(found[p] == truth[p]) for p in space.properties]))


def mean_curve(curves: list[list[tuple[int, float]]]) -> tuple[np.ndarray[Any, Any],
                                                              np.ndarray[Any, Any]]:
    """Return the ratings and the mean agreement over seeds at each step all seeds reached."""
    steps = min(len(c) for c in curves)
    ratings = np.array([curves[0][i][0] for i in range(steps)])
    return ratings, np.array([np.mean([c[i][1] for c in curves]) for i in range(steps)])


def plot(full: tuple[Any, Any], adaptive: tuple[Any, Any], seeds: int, k: int) -> None:
    """Write agreement against ratings for both designs to docs/adaptive.png."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    ax.plot(full[0], full[1], "o-", label="full design (every clip, 1..20 participants)")
    ax.plot(adaptive[0], adaptive[1], ".-", label=f"adaptive (K = {k} clips per participant)")
    ax.axhline(full[1][-1], color="grey", lw=0.8, ls=":")
    ax.axvline(GOAL_SHARE * full[0][-1], color="grey", lw=0.8, ls="--",
               label=f"{GOAL_SHARE:.0%} of the full design's ratings")
    ax.set_xlabel("ratings collected")
    ax.set_ylabel("share of the 40 plans equal to the true table's")
    ax.set_title(f"Simulated rating studies, Table II truth, mean of {seeds} seeds")
    ax.legend(loc="lower right", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(FIGURE)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    """Run both designs over the seeds, print the comparison and write the figure."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--k", type=int, default=39, help="clips per adaptive participant")
    parser.add_argument("--budget", type=float, default=0.8,
                        help="adaptive ratings, as a share of the full design's")
    parser.add_argument("--no-plot", action="store_true")
    args = parser.parse_args(argv)
    space = default_space()
    clips = table2_clips()
    model = RatingModel()
    truth = space.plans([(c["property"], c["element"], c["repetitions"]) for c in clips],
                        np.array([c["utility"] for c in clips]))
    full_ratings = FULL_PARTICIPANTS * len(clips)
    print(f"{len(clips)} clips, {len(space.properties) * len(space.ratios)} plans; "
          f"{mixed_check(clips, model)}")
    print(f"ceiling: plans under the expected rounded and clipped ratings (what any design "
          f"converges to) agree with the truth's on {ceiling(space, clips, truth, model):.1%}")
    fulls, adaptives, stops, choose_s = [], [], [], []
    started = time.process_time()
    for seed in range(args.seeds):
        fulls.append(full_design(space, clips, truth, seed, model))
        curve, stop, per_arrival = adaptive_design(space, clips, truth, seed, model, args.k,
                                                   int(args.budget * full_ratings))
        adaptives.append(curve)
        stops.append(stop)
        choose_s.append(per_arrival)
        print(f"seed {seed:2d}: full {fulls[-1][-1][1]:.1%} at {fulls[-1][-1][0]} ratings; "
              f"adaptive {curve[-1][1]:.1%} at {curve[-1][0]}"
              f"{'' if stop is None else f', called stable at {stop}'}", flush=True)
    full = mean_curve(fulls)
    adaptive = mean_curve(adaptives)
    report(full, adaptive, full_ratings, stops, args)
    print(f"CPU {time.process_time() - started:.0f} s; choosing one arrival's clips takes "
          f"{np.mean(choose_s) * 1e3:.0f} ms on average")
    if not args.no_plot:
        plot(full, adaptive, args.seeds, args.k)
        print(f"wrote {FIGURE}")
    return 0


def report(full: tuple[Any, Any], adaptive: tuple[Any, Any], full_ratings: int,
           stops: list[int | None], args: argparse.Namespace) -> None:
    """Print both curves and whether the adaptive design met the 60 % goal."""
    print(f"\nMean plan agreement over {args.seeds} seeds "
          "(share of the 40 plans equal to the true table's):")
    print(f"{'ratings':>8} {'full':>7}   {'ratings':>8} {'adaptive':>9}")
    rows = max(len(full[0]), len(adaptive[0]))
    for i in range(rows):
        left = f"{full[0][i]:>8d} {full[1][i]:>7.1%}" if i < len(full[0]) else " " * 16
        right = f"{adaptive[0][i]:>8d} {adaptive[1][i]:>9.1%}" if i < len(adaptive[0]) else ""
        print(f"{left}   {right}")
    target = full[1][-1]
    # The first point from which the mean curve stays at or above the target.
    below = np.flatnonzero(adaptive[1] < target)
    start = 0 if not len(below) else int(below[-1]) + 1
    if start < len(adaptive[0]):
        used = int(adaptive[0][start])
        verdict = "goal met" if used <= GOAL_SHARE * full_ratings else "goal missed"
        print(f"\nadaptive reaches the full design's {target:.1%} with {used} ratings = "
              f"{used / full_ratings:.0%} of {full_ratings} (goal <= {GOAL_SHARE:.0%}): {verdict}")
    else:
        at_goal = np.interp(GOAL_SHARE * full_ratings, adaptive[0], adaptive[1])
        print(f"\nadaptive never reaches the full design's {target:.1%} within "
              f"{adaptive[0][-1]} ratings; at {GOAL_SHARE:.0%} of the ratings it has "
              f"{at_goal:.1%} ({(target - at_goal) * 100:.1f} points short); best "
              f"{adaptive[1].max():.1%}")
    called = [s for s in stops if s is not None]
    print(f"stopping rule (any plan changes < 5 %, checked every 5 arrivals): called stable in "
          f"{len(called)} of {len(stops)} seeds"
          + (f", median at {int(np.median(called))} ratings" if called else ""))


if __name__ == "__main__":
    sys.exit(main())
