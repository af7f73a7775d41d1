"""How simulated participants recognise a demonstration: softmax over its plan's evidence."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from study.trial_types import Simulated


@dataclass(frozen=True)
class RecognitionModel:
    """Choose a property by softmax over evidence: the plan's summed per-property utilities."""

    sharpness: float = 1.5
    plausible_threshold: float = 0.2

    def probabilities(self, evidence: Mapping[str, float]) -> dict[str, float]:
        """Return the choice probability of each property."""
        names = list(evidence)
        scores = self.sharpness * np.array([evidence[n] for n in names], dtype=float)
        weights = np.exp(scores - scores.max())
        return dict(zip(names, weights / weights.sum(), strict=True))

    def choose(
        self, evidence: Mapping[str, float], rng: np.random.Generator
    ) -> tuple[str, list[str]]:
        """Return the chosen property and the properties also judged plausible."""
        probs = self.probabilities(evidence)
        names = list(probs)
        chosen = str(rng.choice(names, p=[probs[n] for n in names]))
        plausible = [n for n in names if probs[n] >= self.plausible_threshold or n == chosen]
        return chosen, plausible


def plan_evidence(
    elements: Sequence[tuple[str, int]],
    utility: Mapping[str, Mapping[str, Sequence[float | None]]],
    properties: Sequence[str],
) -> dict[str, float]:
    """Return, per property, the summed utility its table gives the plan's elements."""
    evidence = {}
    for prop in properties:
        row = utility.get(prop, {})
        total = 0.0
        for element, reps in elements:
            values = row.get(element)
            if values is not None and 1 <= reps <= len(values) and values[reps - 1] is not None:
                total += float(values[reps - 1])  # type: ignore[arg-type]
        evidence[prop] = total
    return evidence


def _get(item: Any, key: str) -> Any:
    """Read a field of a record, dict or dataclass."""
    return item[key] if isinstance(item, Mapping) else getattr(item, key)


def plan_elements(plan: Any) -> list[tuple[str, int]]:
    """Return (element, repetitions) of a plan's key elements, transitions left out."""
    if plan is None:
        return []
    elements = plan["elements"] if isinstance(plan, Mapping) else plan.elements
    return [(str(_get(item, "element")), int(_get(item, "repetitions")))
            for item in elements if _get(item, "stage") != "transition"]


def simulate(kind: str, person: Simulated, trial: Mapping[str, Any], clip_id: str,
             clip: Mapping[str, Any], rng: np.random.Generator) -> dict[str, Any]:
    """Choose by the evidence the clip's plan gives each offered choice."""
    model = person.models.get(kind) or RecognitionModel()
    choices = [str(c) for c in trial["choices"]]
    evidence = plan_evidence(plan_elements(clip.get("plan")), person.utilities.rows, choices)
    chosen, plausible = model.choose(evidence, rng)
    body: dict[str, Any] = {"chosen": chosen}
    if trial.get("plausible"):
        body["plausible"] = sorted(plausible)
    return body


def instructed(trial: Mapping[str, Any]) -> dict[str, Any] | None:
    """Return the choice a catch trial instructs (only it, where plausible ones are asked)."""
    expected = trial.get("catch_expected")
    if expected in (None, ""):
        return None
    choices = [str(c) for c in trial.get("choices") or []]
    if str(expected) not in choices:
        raise ValueError(f"the instructed choice {expected!r} is not offered ({choices})")
    body: dict[str, Any] = {"chosen": str(expected)}
    if trial.get("plausible"):
        body["plausible"] = [str(expected)]
    return body


def changed_answer(body: Mapping[str, Any], trial: Mapping[str, Any]) -> dict[str, Any]:
    """Return the body with another of the offered choices."""
    other = next(str(c) for c in trial.get("choices") or [] if str(c) != body.get("chosen"))
    changed = {**body, "chosen": other}
    if "plausible" in changed:
        changed["plausible"] = [other]
    return changed


#: An answer no study offers.
UNOFFERED = "warm"


def invalid_answer(trial: Mapping[str, Any]) -> tuple[dict[str, Any], str]:
    """Return a choice outside every offered one, which the answer schema refuses."""
    return {"chosen": UNOFFERED}, "chosen"
