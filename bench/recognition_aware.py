"""Show that recognition-aware planning helps when people confuse properties (issue 12, part 3).

Simulated viewers perceive through a stated "true" model that includes the published
confusions. One simulated element-recognition study is drawn from it; the recognition model
is fitted on that study alone (the planner never sees the true model). Both objectives then
plan every property at time ratios 1, 1.5 and 2, and fresh simulated participants (other
seeds) watch every plan and choose one property. The script prints each objective's
recognition rate with participant-bootstrap intervals, the paired difference, and the same
comparison in a world without the added confusions, where the objectives should agree.
"""

from __future__ import annotations

import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

import numpy as np

from analysis.elements import validate_elements
from analysis.recognition_model import fit_recognition_model
from planner.catalogue import load_catalogue
from planner.common.method import PROPERTIES
from planner.plan import Plan, plan_all
from planner.recognition import RecognitionModel, rating_sequence
from planner.utilities import TABLE2_PATH, UtilityTable, load_utilities

RATIOS = (1.0, 1.5, 2.0)

#: The fit's penalty (BENCH_PENALTY=l2 for the analysis default). The bench uses l1: the
#: stated world departs from "evidence = utility" on a few elements only, and an L1 penalty
#: leaves most evidence on its utility-based centre while letting those few move.
PENALTY = os.environ.get("BENCH_PENALTY", "l1")
LAMBDAS = {"l2": (0.03, 0.1, 0.3, 1.0, 3.0, 10.0, 30.0), "l1": (0.3, 1.0, 3.0, 10.0, 30.0)}
#: Sizes of the one simulated element study the model is fitted on.
FIT_SIZES = (40, 200)
EVAL_PARTICIPANTS = 100
N_BOOT = 2000
#: True perception: evidence = SCALE x utility of every table row listing the element.
SCALE = 1.0
#: Share of hot evidence also read as cold and of cold evidence read as hot.
HOT_COLD_MIX = 0.4
#: Rub reads as sticky: sticky gets its cold evidence plus this, cold keeps this share.
RUB_STICKY = 0.5
RUB_COLD_KEPT = 0.3
NONE_LOGIT = 1.0
#: Viewers differ: a per-person bias sd and a log-normal sd of their evidence scale.
BIAS_SD = 0.3
SCALE_SD = 0.2
Key = tuple[str, int]
#: The properties the added confusions touch, and the rest.
SUBSETS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("all eight", PROPERTIES),
    ("hot, cold, sticky", ("hot", "cold", "sticky")),
    ("the other five", ("heavy", "light", "slippery", "fragile", "smelly")),
)

WORLD_TEXT = f"""true perception of the simulated viewers (never shown to the planner):
  evidence[e, r][p] = {SCALE:g} x Table II utility of (e, r) for p, for every property whose
    row lists e (so shared elements already point at several properties), then
  - cold and sticky share "touch and withdraw with pause": sticky gets the same evidence
    as cold;
  - rub reads as sticky: sticky = rub's cold evidence + {RUB_STICKY:g}, cold keeps
    {RUB_COLD_KEPT:.0%} of it;
  - hot and cold are hard to tell apart: after the two above, each keeps
    {1 - HOT_COLD_MIX:.0%} of its own evidence and takes {HOT_COLD_MIX:.0%} of the other's,
    for every element;
  P(p | S) = softmax over the eight of bias_i[p] + s_i x sum of evidence over S
  ("none" in an element trial: logit {NONE_LOGIT:g}); per viewer i, bias_i ~ N(0, {BIAS_SD:g})
  per property and s_i = exp(N(0, {SCALE_SD:g})).
  Without confusions: the same with none of the three changes."""


def _clips(table: UtilityTable) -> list[Key]:
    """Return every (element, repetitions) of the table's rating clips, once each."""
    defaults = set(load_catalogue().default_sequence)
    return sorted({(e, k + 1) for row in table.rows.values() for e, values in row.items()
                   if e not in defaults for k, v in enumerate(values) if v is not None})


def true_world(table: UtilityTable, confusions: bool) -> RecognitionModel:
    """Return the viewers' true perception model (stated in WORLD_TEXT)."""
    evidence: dict[Key, dict[str, float]] = {}
    for prop, row in table.rows.items():
        for element, values in row.items():
            for k, value in enumerate(values):
                if value is not None:
                    evidence.setdefault((element, k + 1), {})[prop] = SCALE * float(value)
    if confusions:
        for (element, _), vector in evidence.items():
            if element == "touch and withdraw with pause":
                vector["sticky"] = vector.get("cold", 0.0)
            if element == "rub":
                cold = vector.get("cold", 0.0)
                vector["sticky"] = cold + RUB_STICKY
                vector["cold"] = RUB_COLD_KEPT * cold
            hot, cold = vector.get("hot", 0.0), vector.get("cold", 0.0)
            vector["hot"] = (1 - HOT_COLD_MIX) * hot + HOT_COLD_MIX * cold
            vector["cold"] = (1 - HOT_COLD_MIX) * cold + HOT_COLD_MIX * hot
    return RecognitionModel(
        properties=PROPERTIES, bias=MappingProxyType({p: 0.0 for p in PROPERTIES}),
        none_logit=NONE_LOGIT,
        evidence=MappingProxyType({k: MappingProxyType(v) for k, v in evidence.items()}))


@dataclass(frozen=True)
class Viewer:
    """One simulated participant's own bias and evidence scale."""

    bias: np.ndarray
    scale: float


def viewers(n: int, rng: np.random.Generator) -> list[Viewer]:
    """Draw n viewers."""
    return [Viewer(rng.normal(0.0, BIAS_SD, len(PROPERTIES)),
                   float(np.exp(rng.normal(0.0, SCALE_SD)))) for _ in range(n)]


def viewer_probabilities(world: RecognitionModel, viewer: Viewer, sequence: Sequence[Key],
                         none: bool = False) -> np.ndarray:
    """Return one viewer's choice probabilities (the eight, then none if offered)."""
    evidence = world.logits(sequence)
    logits = np.array([viewer.bias[k] + viewer.scale * evidence[p]
                       for k, p in enumerate(PROPERTIES)])
    if none:
        logits = np.append(logits, world.none_logit)
    weights = np.exp(logits - logits.max())
    return weights / weights.sum()


def choose(world: RecognitionModel, viewer: Viewer, sequence: Sequence[Key], none: bool,
           rng: np.random.Generator) -> str:
    """Return one viewer's choice for a sequence."""
    probs = viewer_probabilities(world, viewer, sequence, none)
    names = [*PROPERTIES, "none"] if none else list(PROPERTIES)
    return names[int(rng.choice(len(names), p=probs))]


def element_study(world: RecognitionModel, table: UtilityTable, seed: int,  # noqa: ANN201
                  participants: int):
    """Return a simulated element-recognition study's answers (C11 columns)."""
    import pandas as pd

    catalogue = load_catalogue()
    rng = np.random.default_rng(seed)
    rows = []
    for i, viewer in enumerate(viewers(participants, rng)):
        for t, (element, reps) in enumerate(_clips(table)):
            chosen = choose(world, viewer, rating_sequence(catalogue, element, reps), True, rng)
            rows.append({"participant": f"fit{i:03d}", "trial_index": t, "property": "hot",
                         "element": element, "repetitions": reps, "chosen": chosen,
                         "simulated": True})
    frame = pd.DataFrame(rows)
    # The clip's own property does not enter the model; any of the eight passes validation.
    return validate_elements(frame, source="simulated element study", groups={})


def evaluate(world: RecognitionModel, plans: Mapping[str, list[Plan]],
             seed: int) -> dict[str, np.ndarray]:
    """Return, per objective, hits[viewer, ratio, property] (1 when the target was chosen).

    A viewer's answer to a property x ratio is drawn once by one uniform number, used for
    every objective's plan (common random numbers): two objectives that plan the same
    sequence get the same answer, so their difference is the plans', not the draws'.
    """
    rng = np.random.default_rng(seed)
    people = viewers(EVAL_PARTICIPANTS, rng)
    draws = rng.random((len(people), len(RATIOS), len(PROPERTIES)))
    out = {name: np.zeros((len(people), len(RATIOS), len(PROPERTIES))) for name in plans}
    for i, viewer in enumerate(people):
        for name, made in plans.items():
            for plan in made:
                j, k = RATIOS.index(plan.time_ratio), PROPERTIES.index(plan.property)
                probs = viewer_probabilities(world, viewer, plan.sequence())
                # Inverse CDF with the target first, so "chosen == target" is u < P(target).
                out[name][i, j, k] = draws[i, j, k] < probs[k]
    return out


def bootstrap(values: np.ndarray, seed: int) -> tuple[float, float]:
    """Return the 95% percentile interval of the mean over resampled participants."""
    rng = np.random.default_rng(seed)
    draws = rng.integers(0, len(values), size=(N_BOOT, len(values)))
    means = values[draws].mean(axis=1)
    return float(np.quantile(means, 0.025)), float(np.quantile(means, 0.975))


def run(confusions: bool, table: UtilityTable, seed: int,
        participants: int) -> dict[str, Any]:
    """Fit on one element study of a world, plan with both objectives, evaluate afresh."""
    world = true_world(table, confusions)
    answers = element_study(world, table, seed, participants)
    start = time.perf_counter()
    fit = fit_recognition_model(answers, None, utilities=table, seed=seed,
                                source="simulated element study (bench)", penalty=PENALTY,
                                lambdas=LAMBDAS[PENALTY])
    fit_s = time.perf_counter() - start
    start = time.perf_counter()
    plans = {
        "utility": plan_all(PROPERTIES, RATIOS, table),
        "recognition": plan_all(PROPERTIES, RATIOS, table, objective="recognition",
                                model=fit.model),
    }
    plan_s = time.perf_counter() - start
    # The reference: planning with the true model the viewers perceive through.
    plans["oracle"] = plan_all(PROPERTIES, RATIOS, table, objective="recognition", model=world)
    hits = evaluate(world, plans, seed + 1000)
    agree = np.array([u.sequence() == r.sequence() for u, r in
                      zip(plans["utility"], plans["recognition"], strict=True)])
    # plan_all lists property by property, ratios inside: agree[property, ratio].
    return {"world": world, "fit": fit, "plans": plans, "hits": hits,
            "participants": participants,
            "agree": agree.reshape(len(PROPERTIES), len(RATIOS)),
            "fit_s": fit_s, "plan_s": plan_s}


def _cell(values: np.ndarray, seed: int) -> str:
    """Return 'rate (low-high)' as percentages."""
    low, high = bootstrap(values, seed)
    return f"{values.mean():.0%} ({low:.0%}–{high:.0%})"


def _diff(values: np.ndarray, seed: int) -> str:
    """Return a signed difference in points with its interval."""
    low, high = bootstrap(values, seed)
    return f"{100 * values.mean():+.0f} pts ({100 * low:+.0f} to {100 * high:+.0f})"


def main() -> None:
    """Print the stated model, the fits and the README-ready comparison table."""
    table = load_utilities(TABLE2_PATH)
    print(WORLD_TEXT)
    results = {f"with the published confusions, fitted on {n}": run(True, table, 1, n)
               for n in FIT_SIZES}
    results[f"without added confusions, fitted on {FIT_SIZES[0]}"] = run(False, table, 2,
                                                                         FIT_SIZES[0])
    for label, result in results.items():
        fit = result["fit"]
        print(f"\n{label}: recognition model fitted on {result['participants']} simulated "
              f"participants x {len(_clips(table))} rating clips in "
              f"{result['fit_s']:.1f} s; planning 2 x {len(PROPERTIES) * len(RATIOS)} "
              f"queries {result['plan_s']:.2f} s")
        for line in fit.cv.lines():
            print("  " + line)
    print(f"\nRecognition rate of the plans: {EVAL_PARTICIPANTS} fresh simulated participants "
          f"watch every plan (95% participant-bootstrap CI, {N_BOOT} resamples; difference "
          "paired within participants; oracle = planned with the true model):\n")
    print("| world | properties | time ratio | utility objective | recognition objective | "
          "difference | oracle | same sequence |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for label, result in results.items():
        hits = result["hits"]
        agree = result["agree"]
        for subset, members in SUBSETS:
            index = [PROPERTIES.index(p) for p in members]
            for j, ratio in enumerate(RATIOS):
                rate = {name: h[:, j, index].mean(axis=1)
                        for name, h in hits.items()}
                same = int(agree[index, j].sum())
                print(f"| {label} | {subset} | {ratio:g} | {_cell(rate['utility'], j)} | "
                      f"{_cell(rate['recognition'], j)} | "
                      f"{_diff(rate['recognition'] - rate['utility'], j)} | "
                      f"{rate['oracle'].mean():.0%} | {same} of {len(members)} |")
    for label, result in results.items():
        print(f"\n{label}: plans that differ")
        for u, r in zip(result["plans"]["utility"], result["plans"]["recognition"],
                        strict=True):
            if u.sequence() != r.sequence():
                def text(plan: Plan) -> str:
                    return " + ".join(f"{e} x{n}" if n > 1 else e for e, n in plan.sequence())
                print(f"  {u.property} @ {u.time_ratio:g}: utility [{text(u)}] -> "
                      f"recognition [{text(r)}] (predicted {r.predicted_recognition:.0%})")


if __name__ == "__main__":
    main()
