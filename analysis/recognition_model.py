"""Fit the recognition model (docs/formats.md): evidence per key element, a bias per property.

P(p | S) = softmax over the properties of bias[p] + sum over (e, r) in S of evidence[e, r][p]
(element-recognition trials add "none" with logit `none_logit`). The fit is penalised
maximum likelihood: the multinomial logit's log-likelihood minus lambda/2 times the sum of
squared departures of the evidence from its prior centre (a Gaussian prior of variance
1/lambda on every evidence value, centred on T x the element's utility for the property,
T fitted, or on zero;
bias and none_logit get a tiny fixed penalty only so that a choice nobody made stays
finite). Lambda is chosen from a grid by cross-validation that holds out whole
participants, so the held-out log-loss measures prediction for new people.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
import pandas as pd
from scipy.optimize import minimize

from analysis.elements import NONE
from analysis.inputs import InputError, Vocabulary, load_vocabulary
from analysis.quality import drop_catch, simulated_participants
from planner.catalogue import Catalogue, load_catalogue
from planner.common.files import did_you_mean
from planner.common.method import PROPERTIES
from planner.recognition import RecognitionModel, rating_sequence, save_recognition_model
from planner.utilities import UtilityTable

Key = tuple[str, int]
#: Penalties tried, as the precision of the Gaussian prior on each evidence value.
LAMBDA_GRID: tuple[float, ...] = (0.03, 0.1, 0.3, 1.0, 3.0, 10.0, 30.0)
#: Fixed penalty on bias and none_logit (identification only, about a N(0, 30^2) prior).
_BIAS_PENALTY = 1e-3
#: Width of the smoothed absolute value of the "l1" penalty (evidence units).
_L1_SMOOTHING = 0.05
PENALTIES = ("l2", "l1")
FOLDS = 5
_SEQUENCE_ITEM = re.compile(r"^(?P<name>.+?)(?:\s+x(?P<reps>\d+))?$")


@dataclass(frozen=True)
class Answers:
    """Choices in matrix form: which (element, repetitions) each trial showed, what was chosen."""

    items: tuple[Key, ...]
    counts: np.ndarray        # trials x items: times each (element, reps) appears
    chosen: np.ndarray        # trials: index into properties, len(properties) = "none"
    allow_none: np.ndarray    # trials: True in element-recognition trials
    participants: np.ndarray  # trials: participant id
    sequences: tuple[tuple[Key, ...], ...]

    def subset(self, mask: np.ndarray) -> Answers:
        """Return the trials where `mask` is true."""
        return Answers(self.items, self.counts[mask], self.chosen[mask], self.allow_none[mask],
                       self.participants[mask],
                       tuple(s for s, m in zip(self.sequences, mask, strict=True) if m))


def parse_sequence(text: str, vocabulary: Vocabulary, where: str) -> tuple[Key, ...]:
    """Parse 'a + b x2 + c' into (element, repetitions) pairs, naming unknown elements."""
    out: list[Key] = []
    for part in str(text).split("+"):
        part = part.strip()
        if not part:
            continue
        match = _SEQUENCE_ITEM.match(part)
        name = match.group("name").strip() if match else part
        reps = int(match.group("reps")) if match and match.group("reps") else 1
        if name not in vocabulary.elements:
            raise InputError(f"{where}: unknown key element {name!r} in sequence {text!r}."
                             + did_you_mean(name, vocabulary.elements, list_valid=False))
        limit = vocabulary.max_repetitions if name in vocabulary.repeatable else 1
        if not 1 <= reps <= limit:
            raise InputError(f"{where}: {name!r} allows repetitions 1..{limit}, got {reps}")
        out.append((name, reps))
    if not out:
        raise InputError(f"{where}: empty sequence")
    return tuple(out)


def sequences_from_manifest(responses: pd.DataFrame, manifest: str | Path) -> pd.DataFrame:
    """Return recognition answers with a `sequence` column from their clips' plans."""
    from sim.manifest import load_manifest

    loaded = load_manifest(manifest)
    plans = {c.id: c.plan for c in loaded.clips if c.plan}
    missing = sorted(set(responses["clip_id"].astype(str)) - set(plans))
    if missing:
        raise InputError(f"{manifest}: no plan for clip(s) {', '.join(missing[:5])} "
                         "of the recognition answers")
    def describe(plan: Mapping[str, Any]) -> str:
        steps = [e for e in plan["elements"] if e.get("stage") != "transition"]
        return " + ".join(f"{e['element']} x{e['repetitions']}" for e in steps)
    out = responses.copy()
    out["sequence"] = [describe(plans[str(c)]) for c in out["clip_id"]]
    return out


def build_answers(
    elements: pd.DataFrame | None, sequences: pd.DataFrame | None,
    properties: Sequence[str] = PROPERTIES, catalogue: Catalogue | None = None,
    vocabulary: Vocabulary | None = None,
) -> tuple[Answers, list[str]]:
    """Return the trials of both kinds in matrix form and notes on what was left out."""
    catalogue = catalogue or load_catalogue()
    vocab = vocabulary or load_vocabulary()
    index = {p: k for k, p in enumerate(properties)}
    index[NONE] = len(properties)
    rows: list[tuple[tuple[Key, ...], int, bool, str]] = []
    notes: list[str] = []
    if elements is not None and len(elements):
        frame = drop_catch(elements)
        unknown = sorted(set(frame["chosen"]) - set(index))
        if unknown:
            # A group answer (offer_groups) names no single property: the model cannot use it.
            notes.append(f"element answers naming no single property left out: "
                         f"{int(frame['chosen'].isin(unknown).sum())} ({', '.join(unknown)})")
            frame = frame[~frame["chosen"].isin(unknown)]
        for pid, element, reps, chosen in zip(frame["participant"], frame["element"],
                                              frame["repetitions"], frame["chosen"],
                                              strict=True):
            if element not in vocab.elements:
                raise InputError(f"element answers: unknown key element {element!r}."
                                 + did_you_mean(str(element), vocab.elements, list_valid=False))
            rows.append((rating_sequence(catalogue, str(element), int(reps)), index[chosen],
                         True, str(pid)))
    if sequences is not None and len(sequences):
        if "sequence" not in sequences.columns:
            raise InputError("sequence recognition answers need a `sequence` column "
                             "(or the clip manifest: --clips MANIFEST)")
        frame = drop_catch(sequences)
        unknown = sorted(set(frame["chosen_property"]) - set(properties))
        if unknown:
            notes.append(f"recognition answers naming no single property left out: "
                         f"{int(frame['chosen_property'].isin(unknown).sum())} "
                         f"({', '.join(unknown)})")
            frame = frame[~frame["chosen_property"].isin(unknown)]
        for i, (pid, text, chosen) in enumerate(zip(frame["participant"], frame["sequence"],
                                                    frame["chosen_property"], strict=True)):
            rows.append((parse_sequence(str(text), vocab, f"recognition answer {i + 1}"),
                         index[chosen], False, str(pid)))
    if not rows:
        raise InputError("no answers to fit the recognition model on: give element-recognition "
                         "answers, sequence-recognition answers, or both")
    items = tuple(sorted({k for seq, *_ in rows for k in seq}))
    item_index = {k: j for j, k in enumerate(items)}
    counts = np.zeros((len(rows), len(items)))
    for i, (seq, *_) in enumerate(rows):
        for key in seq:
            counts[i, item_index[key]] += 1.0
    return Answers(
        items=items, counts=counts,
        chosen=np.array([r[1] for r in rows], dtype=int),
        allow_none=np.array([r[2] for r in rows], dtype=bool),
        participants=np.array([r[3] for r in rows], dtype=object),
        sequences=tuple(r[0] for r in rows),
    ), notes


def _log_softmax(logits: np.ndarray) -> np.ndarray:
    """Return log softmax over the last axis (-inf entries stay impossible)."""
    top = np.max(logits, axis=1, keepdims=True)
    shifted = logits - top
    return shifted - np.log(np.sum(np.exp(shifted), axis=1, keepdims=True))


def _logits(theta: np.ndarray, counts: np.ndarray, allow_none: np.ndarray,
            n_props: int) -> np.ndarray:
    """Return trials x (properties + none) logits for parameters theta."""
    bias, none = theta[:n_props], theta[n_props]
    evidence = theta[n_props + 1:].reshape(counts.shape[1], n_props)
    props = bias[None, :] + counts @ evidence
    none_column = np.where(allow_none, none, -np.inf)[:, None]
    return np.hstack([props, none_column])


@dataclass(frozen=True)
class _Table:
    """Trials grouped by what they showed: distinct rows and how often each answer came."""

    counts: np.ndarray       # distinct trials x items
    allow_none: np.ndarray   # distinct trials
    answers: np.ndarray      # distinct trials x (properties + none): answer counts


def _aggregate(data: Answers, n_props: int) -> _Table:
    """Return the trials grouped by (sequence, whether none was offered)."""
    ids: dict[tuple[tuple[Key, ...], bool], int] = {}
    inverse = np.array([ids.setdefault((seq, bool(none)), len(ids))
                        for seq, none in zip(data.sequences, data.allow_none, strict=True)],
                       dtype=int)
    first = np.zeros(len(ids), dtype=int)
    first[inverse[::-1]] = np.arange(len(inverse))[::-1]
    answers = np.zeros((len(ids), n_props + 1))
    np.add.at(answers, (inverse, data.chosen), 1.0)
    return _Table(data.counts[first], data.allow_none[first], answers)


def _objective(theta: np.ndarray, table: _Table, n_props: int, lam: float,
               mean: np.ndarray, l1: bool = False) -> tuple[float, np.ndarray]:
    """Return the penalised negative log-likelihood and its gradient."""
    logp = _log_softmax(_logits(theta, table.counts, table.allow_none, n_props))
    # Impossible answers (none where it was not offered) have count 0 and logp -inf.
    safe = np.where(table.answers > 0, logp, 0.0)
    nll = -float((table.answers * safe).sum())
    residual = table.answers.sum(axis=1, keepdims=True) * np.exp(logp) - table.answers
    evidence = theta[n_props + 1:] - mean
    grad = np.concatenate([
        residual[:, :n_props].sum(axis=0),
        [residual[:, n_props].sum()],
        (table.counts.T @ residual[:, :n_props]).ravel(),
    ])
    head = theta[:n_props + 1]
    if l1:
        # Smoothed absolute value: few evidence values leave their centre, most stay on it.
        root = np.sqrt(evidence**2 + _L1_SMOOTHING**2)
        penalty = lam * float(np.sum(root - _L1_SMOOTHING))
        grad[n_props + 1:] += lam * evidence / root
    else:
        penalty = 0.5 * lam * float(evidence @ evidence)
        grad[n_props + 1:] += lam * evidence
    penalty += 0.5 * _BIAS_PENALTY * float(head @ head)
    grad[:n_props + 1] += _BIAS_PENALTY * head
    return nll + penalty, grad


def _hessian_product(theta: np.ndarray, vector: np.ndarray, table: _Table, n_props: int,
                     lam: float, mean: np.ndarray, l1: bool = False) -> np.ndarray:
    """Return the Hessian of the penalised loss times `vector`, without forming the Hessian."""
    prob = np.exp(_log_softmax(_logits(theta, table.counts, table.allow_none, n_props)))
    change = _logits(vector, table.counts, table.allow_none, n_props)
    change[:, n_props] = np.where(table.allow_none, vector[n_props], 0.0)
    # W_u d = n_u (p * d - p (p . d)): the multinomial information applied to a logit change.
    total = table.answers.sum(axis=1, keepdims=True)
    applied = total * prob * (change - (prob * change).sum(axis=1, keepdims=True))
    out = np.concatenate([
        applied[:, :n_props].sum(axis=0), [applied[:, n_props].sum()],
        (table.counts.T @ applied[:, :n_props]).ravel(),
    ])
    out[:n_props + 1] += _BIAS_PENALTY * vector[:n_props + 1]
    if l1:
        departure = theta[n_props + 1:] - mean
        curvature = _L1_SMOOTHING**2 / (departure**2 + _L1_SMOOTHING**2) ** 1.5
        out[n_props + 1:] += lam * curvature * vector[n_props + 1:]
    else:
        out[n_props + 1:] += lam * vector[n_props + 1:]
    return out


def _fit_theta(data: Answers, n_props: int, lam: float, mean: np.ndarray,
               start: np.ndarray | None = None, l1: bool = False) -> np.ndarray:
    """Return the penalised maximum-likelihood parameters (trust-region Newton-CG; convex)."""
    table = _aggregate(data, n_props)
    theta0 = np.concatenate([np.zeros(n_props + 1), mean]) if start is None else start
    result = minimize(_objective, theta0, args=(table, n_props, lam, mean, l1), jac=True,
                      hessp=_hessian_product, method="trust-ncg",
                      options={"gtol": 1e-6, "maxiter": 500})
    return np.asarray(result.x)


def _scores(logits: np.ndarray, chosen: np.ndarray) -> tuple[float, float]:
    """Return the summed log-loss and the number of trials whose top choice was chosen."""
    logp = _log_softmax(logits)
    n = len(chosen)
    return -float(logp[np.arange(n), chosen].sum()), float(
        (np.argmax(logits, axis=1) == chosen).sum())


def _folds(participants: np.ndarray, folds: int, seed: int) -> list[np.ndarray]:
    """Return one held-out mask per fold, each holding out whole participants."""
    people = np.array(sorted(set(participants.tolist())), dtype=object)
    k = max(2, min(folds, len(people)))
    order = np.random.default_rng(seed).permutation(len(people))
    assignment = {people[j]: n % k for n, j in enumerate(order)}
    labels = np.array([assignment[p] for p in participants])
    return [labels == f for f in range(k)]


def utility_evidence(data: Answers, table: UtilityTable,
                     properties: Sequence[str]) -> np.ndarray:
    """Return trials x properties: each property's summed utility over the trial's sequence."""
    out = np.zeros((len(data.sequences), len(properties)))
    for j, prop in enumerate(properties):
        row = table.rows.get(prop, {})
        for i, seq in enumerate(data.sequences):
            total = 0.0
            for element, reps in seq:
                values = row.get(element)
                if values is not None and reps <= len(values) and values[reps - 1] is not None:
                    total += float(values[reps - 1])  # type: ignore[arg-type]
            out[i, j] = total
    return out


def _utility_logits(params: np.ndarray, utility: np.ndarray,
                    allow_none: np.ndarray) -> np.ndarray:
    """Return the baseline's logits: temperature x summed utility, plus a none logit."""
    none = np.where(allow_none, params[1], -np.inf)[:, None]
    return np.hstack([params[0] * utility, none])


def _fit_utility_baseline(utility: np.ndarray, chosen: np.ndarray,
                          allow_none: np.ndarray) -> np.ndarray:
    """Return the fitted temperature (and none logit) of the utility baseline."""
    def loss(params: np.ndarray) -> float:
        return _scores(_utility_logits(params, utility, allow_none), chosen)[0]
    result = minimize(loss, np.array([1.0, 0.0]), method="Nelder-Mead",
                      options={"xatol": 1e-4, "fatol": 1e-6, "maxiter": 2000})
    return np.asarray(result.x)


@dataclass(frozen=True)
class CvSummary:
    """Participant-level cross-validated log-loss and accuracy, the model and two baselines."""

    folds: int
    participants: int
    trials: int
    penalty: float
    grid: dict[str, float]
    model: dict[str, float]
    uniform: dict[str, float]
    utility: dict[str, float] | None
    utility_temperature: float | None = None
    notes: tuple[str, ...] = field(default_factory=tuple)
    prior: str = "zero"
    kind: str = "l2"

    def to_dict(self) -> dict[str, Any]:
        """Return the summary as JSON-ready data."""
        return {"folds": self.folds, "participants": self.participants, "trials": self.trials,
                "penalty": {"kind": self.kind, "lambda": self.penalty, "toward": self.prior},
                "cv_log_loss_by_lambda": self.grid, "model": self.model,
                "uniform": self.uniform, "utility_softmax": self.utility,
                "utility_temperature": self.utility_temperature, "notes": list(self.notes)}

    def lines(self) -> list[str]:
        """Return the printed comparison."""
        def row(name: str, s: Mapping[str, float] | None) -> str:
            if s is None:
                return f"  {name:<34} (no utility table)"
            return f"  {name:<34} log-loss {s['log_loss']:.3f}  accuracy {s['accuracy']:.1%}"
        out = [f"{self.folds}-fold cross-validation by participant ({self.participants} "
               f"participants, {self.trials} answers); {self.kind.upper()} penalty lambda "
               f"{self.penalty:g} "
               "(chosen by the same cross-validation over "
               + ", ".join(f"{float(k):g}" for k in self.grid) + f"), toward {self.prior}",
               row("recognition model", self.model),
               row("uniform guess", self.uniform),
               row("softmax of summed utilities"
                   + (f" (T={self.utility_temperature:.2f})"
                      if self.utility_temperature is not None else ""), self.utility)]
        out += [f"  note: {n}" for n in self.notes]
        return out


@dataclass(frozen=True)
class FitResult:
    """The fitted model and its cross-validation summary."""

    model: RecognitionModel
    cv: CvSummary
    notes: tuple[str, ...]


def _model_from_theta(theta: np.ndarray, data: Answers, properties: Sequence[str],
                      provenance: Mapping[str, Any]) -> RecognitionModel:
    """Return the RecognitionModel of fitted parameters."""
    n_props = len(properties)
    evidence = theta[n_props + 1:].reshape(len(data.items), n_props)
    return RecognitionModel(
        properties=tuple(properties),
        bias=MappingProxyType({p: round(float(theta[k]), 6) for k, p in enumerate(properties)}),
        none_logit=round(float(theta[n_props]), 6),
        evidence=MappingProxyType({
            key: MappingProxyType({p: round(float(evidence[j, k]), 6)
                                   for k, p in enumerate(properties)})
            for j, key in enumerate(data.items)}),
        provenance=MappingProxyType(dict(provenance)),
    )


#: Centres of the L2 penalty: T x the utility table (T fitted), or zero.
PRIORS = ("utilities", "zero")


def item_utilities(items: Sequence[Key], table: UtilityTable,
                   properties: Sequence[str]) -> np.ndarray:
    """Return items x properties: the table's utility of each (element, repetitions)."""
    out = np.zeros((len(items), len(properties)))
    for k, prop in enumerate(properties):
        row = table.rows.get(prop, {})
        for j, (element, reps) in enumerate(items):
            values = row.get(element)
            if values is not None and reps <= len(values) and values[reps - 1] is not None:
                out[j, k] = float(values[reps - 1])  # type: ignore[arg-type]
    return out


def _check_fit_options(lambdas: Sequence[float], penalty: str, prior: str | None,
                       utilities: UtilityTable | None) -> str:
    """Return the prior the fit uses, raising InputError for a bad grid, penalty or prior."""
    if not lambdas or any(not (v > 0 and math.isfinite(v)) for v in lambdas):
        raise InputError(f"penalty grid must be positive numbers, got {list(lambdas)}")
    if penalty not in PENALTIES:
        raise InputError(f"penalty must be one of {', '.join(PENALTIES)}, got {penalty!r}")
    prior = prior or ("utilities" if utilities is not None else "zero")
    if prior not in PRIORS:
        raise InputError(f"prior must be one of {', '.join(PRIORS)}, got {prior!r}")
    if prior == "utilities" and utilities is None:
        raise InputError("prior 'utilities' needs a utility table")
    return prior


def _utility_baseline_cv(
    data: Answers, utilities: UtilityTable, properties: Sequence[str],
    masks: list[np.ndarray],
) -> tuple[dict[str, float], float, list[np.ndarray | None]]:
    """Return the utility baseline's held-out scores, its temperature and each fold's fit."""
    n = len(data.chosen)
    evidence = utility_evidence(data, utilities, properties)
    fold_params: list[np.ndarray | None] = [None] * len(masks)
    loss = hits = 0.0
    for f, test in enumerate(masks):
        params = _fit_utility_baseline(evidence[~test], data.chosen[~test],
                                       data.allow_none[~test])
        fold_params[f] = params
        fold_loss, fold_hits = _scores(
            _utility_logits(params, evidence[test], data.allow_none[test]),
            data.chosen[test])
        loss, hits = loss + fold_loss, hits + fold_hits
    temperature = float(_fit_utility_baseline(evidence, data.chosen, data.allow_none)[0])
    return {"log_loss": loss / n, "accuracy": hits / n}, temperature, fold_params


def _penalty_cv(
    data: Answers, masks: list[np.ndarray], lambdas: Sequence[float], n_props: int,
    centres: list[np.ndarray], l1: bool,
) -> tuple[dict[float, tuple[float, float]], dict[str, float]]:
    """Return each penalty's held-out (log-loss, accuracy) and its log-loss by label."""
    n = len(data.chosen)
    grid: dict[str, float] = {}
    held: dict[float, tuple[float, float]] = {}
    starts: list[np.ndarray | None] = [None] * len(masks)
    # Strongest penalty first: its fit is a good start for the next, weaker one.
    for lam in sorted(lambdas, reverse=True):
        loss = hits = 0.0
        for f, test in enumerate(masks):
            train = data.subset(~test)
            theta = _fit_theta(train, n_props, lam, centres[f], starts[f], l1)
            starts[f] = theta
            held_out = data.subset(test)
            fold_loss, fold_hits = _scores(
                _logits(theta, held_out.counts, held_out.allow_none, n_props), held_out.chosen)
            loss, hits = loss + fold_loss, hits + fold_hits
        held[lam] = (loss / n, hits / n)
        grid[f"{lam:g}"] = round(loss / n, 6)
    return held, grid


_CV_NOTES = ("uniform accuracy is the expected hit rate of a random guess (1/8, or 1/9 "
             "with none)", "the CV figures of the chosen lambda are slightly optimistic: "
             "the same folds chose it")


def _toward(prior: str, utilities: UtilityTable | None, temperature: float | None) -> str:
    """Return what the penalty pulls the evidence toward, in words."""
    return (f"T x utility table ({utilities.source_label}), T = {temperature:.4g} fitted "
            "as the utility baseline's temperature" if prior == "utilities"
            and utilities is not None and temperature is not None else "zero")


def _fit_provenance(
    source: str, data: Answers, frames: tuple[pd.DataFrame | None, pd.DataFrame | None],
    penalty: str, best: float, toward: str, n_folds: int, lambdas: Sequence[float],
    best_scores: tuple[float, float], uniform: dict[str, float],
    utility_scores: dict[str, float] | None,
) -> dict[str, Any]:
    """Return the model file's provenance: answers, penalty chosen and its CV figures."""
    elements, sequences = frames
    kinds = [name for name, frame in (("element-recognition", elements),
                                      ("recognition", sequences))
             if frame is not None and len(frame)]
    simulated = sum(simulated_participants(f) for f in frames if f is not None and len(f))
    return {
        "source": source, "date": datetime.now(UTC).date().isoformat(),
        "fitted_on": kinds, "participants": int(len(set(data.participants.tolist()))),
        "answers": int(len(data.chosen)), "simulated": simulated > 0,
        "simulated_participants": int(simulated),
        "penalty": {"kind": penalty, "lambda": best, "toward": toward,
                    **({"smoothing": _L1_SMOOTHING} if penalty == "l1" else {}),
                    "chosen_by": f"{n_folds}-fold cross-validation by participant "
                                 f"(held-out log-loss) over {sorted(lambdas)}",
                    "bias_penalty": _BIAS_PENALTY},
        "cv": {"log_loss": round(best_scores[0], 6), "accuracy": round(best_scores[1], 6),
               "uniform_log_loss": round(uniform["log_loss"], 6),
               "utility_log_loss": None if utility_scores is None
               else round(utility_scores["log_loss"], 6)},
    }


def fit_recognition_model(
    elements: pd.DataFrame | None, sequences: pd.DataFrame | None, *,
    utilities: UtilityTable | None = None, lambdas: Sequence[float] = LAMBDA_GRID,
    folds: int = FOLDS, seed: int = 0, source: str = "analysis",
    properties: Sequence[str] = PROPERTIES, catalogue: Catalogue | None = None,
    prior: str | None = None, penalty: str = "l2",
) -> FitResult:
    """Fit the model by penalised maximum likelihood; return it with the CV summary.

    `elements`: validated element-recognition answers (participant, element, repetitions,
    chosen); `sequences`: validated recognition answers with a `sequence` column. Catch
    trials are left out. `utilities` is the table of the utility baseline. `prior` is where
    the L2 penalty pulls the evidence: "utilities" (default with a table) pulls it toward
    T x utility, T the baseline's temperature fitted on the same training answers, so
    that an element few answers speak about keeps what its utility says; "zero" toward 0.
    """
    prior = _check_fit_options(lambdas, penalty, prior, utilities)
    l1 = penalty == "l1"
    data, notes = build_answers(elements, sequences, properties, catalogue)
    n_props = len(properties)
    masks = _folds(data.participants, folds, seed)
    if len(set(data.participants.tolist())) < 2:
        raise InputError("cross-validation by participant needs answers of at least two "
                         "participants")
    n = len(data.chosen)
    per_item = (item_utilities(data.items, utilities, properties).ravel()
                if utilities is not None else np.zeros(len(data.items) * n_props))
    utility_scores = None
    temperature = None
    fold_params: list[np.ndarray | None] = [None] * len(masks)
    if utilities is not None:
        utility_scores, temperature, fold_params = _utility_baseline_cv(
            data, utilities, properties, masks)

    def centre(params: np.ndarray | None) -> np.ndarray:
        if prior == "zero" or params is None:
            return np.zeros_like(per_item)
        return float(params[0]) * per_item

    held, grid = _penalty_cv(data, masks, lambdas, n_props,
                             [centre(p) for p in fold_params], l1)
    best = min(held, key=lambda lam: (held[lam][0], -lam))
    choices = np.where(data.allow_none, n_props + 1, n_props)
    uniform = {"log_loss": float(np.mean(np.log(choices))),
               "accuracy": float(np.mean(1.0 / choices))}
    final_centre = centre(None if temperature is None else np.array([temperature, 0.0]))
    theta = _fit_theta(data, n_props, best, final_centre, l1=l1)
    toward = _toward(prior, utilities, temperature)
    provenance = _fit_provenance(
        source, data, (elements, sequences), penalty, best, toward, len(masks), lambdas,
        held[best], uniform, utility_scores)
    model = _model_from_theta(theta, data, properties, provenance)
    summary = CvSummary(
        folds=len(masks), participants=int(len(set(data.participants.tolist()))), trials=n,
        penalty=best, grid=grid,
        model={"log_loss": held[best][0], "accuracy": held[best][1]},
        uniform=uniform, utility=utility_scores, utility_temperature=temperature,
        notes=_CV_NOTES, prior=toward, kind=penalty)
    return FitResult(model, summary, tuple(notes))


def write_model(result: FitResult, out: Path) -> Path:
    """Write recognition_model.json and cv.json into `out`; return the model's path."""
    from analysis.outputs import staged_dir, write_json

    with staged_dir(out) as stage:
        save_recognition_model(result.model, stage / "recognition_model.json")
        write_json(stage / "cv.json", result.cv.to_dict())
    return out / "recognition_model.json"


# --- simulated answers (tests and the benchmark) ------------------------------------------

def simulate_choices(
    model: RecognitionModel, sequences: Sequence[Sequence[Key]], participants: int, seed: int,
    *, none: bool = False, prefix: str = "sim",
) -> pd.DataFrame:
    """Return one choice per participant and sequence drawn from `model`'s probabilities."""
    rng = np.random.default_rng(seed)
    rows = []
    for p in range(participants):
        for i, seq in enumerate(sequences):
            probs = model.probabilities(seq, none=none)
            names = list(probs)
            weights = np.array([probs[k] for k in names])
            chosen = names[int(rng.choice(len(names), p=weights / weights.sum()))]
            rows.append({"participant": f"{prefix}{p:03d}", "trial": i, "chosen": chosen})
    return pd.DataFrame(rows, columns=["participant", "trial", "chosen"])


def simulate_element_answers(
    model: RecognitionModel, clips: Sequence[tuple[str, str, int]], participants: int,
    seed: int, catalogue: Catalogue | None = None, prefix: str = "sim",
) -> pd.DataFrame:
    """Return element-recognition answers (export columns) of simulated viewers of rating clips."""
    catalogue = catalogue or load_catalogue()
    sequences = [rating_sequence(catalogue, e, r) for _, e, r in clips]
    drawn = simulate_choices(model, sequences, participants, seed, none=True, prefix=prefix)
    clip = [clips[int(i)] for i in drawn["trial"]]
    return pd.DataFrame({
        "participant": drawn["participant"], "trial_index": drawn["trial"],
        "property": [c[0] for c in clip], "element": [c[1] for c in clip],
        "repetitions": [int(c[2]) for c in clip], "chosen": drawn["chosen"],
        "simulated": True,
    })
