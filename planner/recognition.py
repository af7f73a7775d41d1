"""Load, save and apply recognition models: what a key-element sequence makes people choose.

A model gives every (key element, repetitions) an evidence vector over the properties and
each property a response bias. The probability that a viewer of sequence S chooses
property p is the softmax over the properties of bias[p] + the sum over (e, r) in S of
evidence[(e, r)][p]. An (element, repetitions) the model does not list adds nothing, and
so do transitions (a plan's `sequence()` leaves them out). In an element-recognition trial
the viewer may also answer "none", whose logit is the model's `none_logit`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

from planner.catalogue import Catalogue, load_catalogue
from planner.common.files import FileFormatError, check_header, did_you_mean, read_json, write_json
from planner.common.method import PROPERTIES

KIND = "propcomm.recognition-model"
SCHEMA_VERSION = 1
#: The extra answer of an element-recognition trial.
NONE = "none"

__all__ = ["KIND", "NONE", "SCHEMA_VERSION", "RecognitionModel", "RecognitionModelError",
           "load_recognition_model", "model_from_dict", "rating_sequence",
           "save_recognition_model"]


class RecognitionModelError(ValueError):
    """A recognition model file is malformed or names an unknown element or property."""


Key = tuple[str, int]


@dataclass(frozen=True)
class RecognitionModel:
    """Evidence per (key element, repetitions) and a bias per property."""

    properties: tuple[str, ...]
    bias: Mapping[str, float]
    none_logit: float
    #: (element name, repetitions) -> property -> evidence; properties left out are 0.
    evidence: Mapping[Key, Mapping[str, float]]
    provenance: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}))
    path: Path | None = None

    def __post_init__(self) -> None:
        """Check names and numbers so a model built in Python is as valid as a loaded one."""
        _check_model(self, str(self.path) if self.path else "recognition model")

    @property
    def source_label(self) -> str:
        """Return where the model comes from, for plan output."""
        source = self.provenance.get("source")
        if self.path is not None:
            return str(self.path)
        return str(source) if source else "recognition model"

    @property
    def simulated(self) -> bool:
        """Return whether simulated participants' answers went into the model."""
        return self.provenance.get("simulated") is True

    def evidence_for(self, element: str, repetitions: int) -> Mapping[str, float]:
        """Return the evidence vector of one (element, repetitions); empty if unlisted."""
        return self.evidence.get((element, int(repetitions)), _EMPTY)

    def logits(self, sequence: Sequence[tuple[str, int]], *,
               none: bool = False) -> dict[str, float]:
        """Return each choice's logit for a viewer of `sequence` (and "none" if asked)."""
        totals = {p: [float(self.bias.get(p, 0.0))] for p in self.properties}
        for element, repetitions in sequence:
            for p, value in self.evidence_for(element, repetitions).items():
                totals[p].append(value)
        out = {p: math.fsum(values) for p, values in totals.items()}
        if none:
            out[NONE] = float(self.none_logit)
        return out

    def probabilities(self, sequence: Sequence[tuple[str, int]], *,
                      none: bool = False) -> dict[str, float]:
        """Return the probability of each choice for a viewer of `sequence`."""
        return softmax(self.logits(sequence, none=none))

    def to_dict(self) -> dict[str, Any]:
        """Return the JSON form (the recognition model format, docs/formats.md)."""
        return {
            "schema_version": SCHEMA_VERSION, "kind": KIND,
            "properties": list(self.properties),
            "bias": {p: float(self.bias.get(p, 0.0)) for p in self.properties},
            "none_logit": float(self.none_logit),
            "evidence": [{"element": e, "repetitions": r,
                          "evidence": {p: float(v[p]) for p in self.properties if p in v}}
                         for (e, r), v in self.evidence.items()],
            "provenance": dict(self.provenance),
        }

    def check_catalogue(self, catalogue: Catalogue) -> None:
        """Raise RecognitionModelError unless every listed element exists at its count."""
        where = str(self.path) if self.path else "recognition model"
        names = catalogue.names
        for index, (element, repetitions) in enumerate(self.evidence):
            at = f"{where}: evidence[{index}]"
            if element not in names:
                raise RecognitionModelError(
                    f"{at}: unknown key element {element!r} (not in {catalogue.path})."
                    + did_you_mean(element, names, list_valid=False))
            limit = catalogue.motion(element).max_repetitions
            if not 1 <= repetitions <= limit:
                raise RecognitionModelError(
                    f"{at}: {element!r} allows repetitions 1..{limit}, got {repetitions}")


_EMPTY: Mapping[str, float] = MappingProxyType({})


def softmax(logits: Mapping[str, float]) -> dict[str, float]:
    """Return the softmax of named logits (shifted by the largest, so it never overflows)."""
    top = max(logits.values())
    weights = {k: math.exp(v - top) for k, v in logits.items()}
    total = math.fsum(weights.values())
    return {k: w / total for k, w in weights.items()}


def _number(value: Any, where: str) -> float:
    """Return a finite JSON number, else raise naming where it stood."""
    if isinstance(value, bool) or not isinstance(value, int | float) \
            or not math.isfinite(value):
        raise RecognitionModelError(f"{where}: must be a finite number, got {value!r}")
    return float(value)


def _vector(raw: Any, properties: Sequence[str], where: str, *,
            complete: bool) -> dict[str, float]:
    """Return a property -> number object, refusing unknown (and, if complete, missing) names."""
    if not isinstance(raw, dict):
        raise RecognitionModelError(f"{where}: must be an object of property -> number, "
                                    f"got {type(raw).__name__}")
    out = {}
    for name, value in raw.items():
        if name not in properties:
            raise RecognitionModelError(f"{where}: unknown property {name!r}."
                                        + did_you_mean(name, properties))
        out[name] = _number(value, f"{where}[{name!r}]")
    missing = [p for p in properties if p not in out]
    if complete and missing:
        raise RecognitionModelError(f"{where}: missing properties {missing}")
    return out


def _check_model(model: RecognitionModel, where: str) -> None:
    """Raise RecognitionModelError if names or numbers of a model are invalid."""
    props = _known(model.properties, where)
    _vector(dict(model.bias), props, f"{where}: 'bias'", complete=True)
    _number(model.none_logit, f"{where}: 'none_logit'")
    for (element, repetitions), vector in model.evidence.items():
        at = f"{where}: evidence for ({element!r}, {repetitions})"
        if not isinstance(element, str) or not element:
            raise RecognitionModelError(f"{at}: the element must be a non-empty name")
        if isinstance(repetitions, bool) or not isinstance(repetitions, int) \
                or repetitions < 1:
            raise RecognitionModelError(f"{at}: repetitions must be an integer >= 1")
        _vector(dict(vector), props, at, complete=False)


def model_from_dict(data: Any, source: str = "recognition model", *,
                    catalogue: Catalogue | None = None,
                    path: Path | None = None) -> RecognitionModel:
    """Return the recognition model a dict describes, checking names against `catalogue`."""
    try:
        check_header(data, KIND, SCHEMA_VERSION, source)
    except FileFormatError as exc:
        raise RecognitionModelError(str(exc)) from None
    for key in ("properties", "bias", "none_logit", "evidence", "provenance"):
        if key not in data:
            raise RecognitionModelError(f"{source}: missing top-level field {key!r}")
    props = data["properties"]
    if not isinstance(props, list) or not all(isinstance(p, str) for p in props):
        raise RecognitionModelError(f"{source}: 'properties' must be a list of names")
    bias = _vector(data["bias"], _known(props, source), f"{source}: 'bias'", complete=True)
    if not isinstance(data["evidence"], list):
        raise RecognitionModelError(f"{source}: 'evidence' must be a list")
    evidence: dict[Key, dict[str, float]] = {}
    for index, row in enumerate(data["evidence"]):
        at = f"{source}: evidence[{index}]"
        if not isinstance(row, dict):
            raise RecognitionModelError(f"{at}: must be an object")
        for key in ("element", "repetitions", "evidence"):
            if key not in row:
                raise RecognitionModelError(f"{at}: missing field {key!r}")
        element, reps = row["element"], row["repetitions"]
        if not isinstance(element, str) or not element:
            raise RecognitionModelError(f"{at}: 'element' must be a key element name")
        if isinstance(reps, bool) or not isinstance(reps, int) or reps < 1:
            raise RecognitionModelError(f"{at}: 'repetitions' must be an integer >= 1, "
                                        f"got {reps!r}")
        if (element, reps) in evidence:
            raise RecognitionModelError(f"{at}: ({element!r}, {reps}) is listed twice")
        evidence[(element, reps)] = _vector(row["evidence"], props,
                                            f"{at} ({element}), 'evidence'", complete=False)
    provenance = data["provenance"]
    if not isinstance(provenance, dict):
        raise RecognitionModelError(f"{source}: 'provenance' must be an object")
    if "simulated" in provenance and not isinstance(provenance["simulated"], bool):
        raise RecognitionModelError(f"{source}: provenance 'simulated' must be true or false")
    model = RecognitionModel(
        properties=tuple(props),
        bias=MappingProxyType(bias),
        none_logit=_number(data["none_logit"], f"{source}: 'none_logit'"),
        evidence=MappingProxyType({k: MappingProxyType(v) for k, v in evidence.items()}),
        provenance=MappingProxyType(dict(provenance)), path=path)
    if catalogue is not None:
        model.check_catalogue(catalogue)
    return model


def _known(props: Sequence[str], source: str) -> tuple[str, ...]:
    """Return the model's properties after checking each is one of the eight, once."""
    for p in props:
        if p not in PROPERTIES:
            raise RecognitionModelError(f"{source}: 'properties': unknown property {p!r}."
                                        + did_you_mean(p, PROPERTIES))
    if len(props) < 2 or len(set(props)) != len(props):
        raise RecognitionModelError(f"{source}: 'properties' must list at least two distinct "
                                    f"properties, got {list(props)}")
    return tuple(props)


def load_recognition_model(path: Path | str, catalogue: Catalogue | None = None, *,
                           check_elements: bool = True) -> RecognitionModel:
    """Load a model file; its elements must be in `catalogue` (the packaged one by default)."""
    path = Path(path)
    try:
        data = read_json(path)
    except FileFormatError as exc:
        raise RecognitionModelError(str(exc)) from None
    if check_elements and catalogue is None:
        catalogue = load_catalogue()
    return model_from_dict(data, str(path), catalogue=catalogue if check_elements else None,
                           path=path)


def save_recognition_model(model: RecognitionModel, path: Path | str) -> Path:
    """Write `model` as JSON atomically and return the path."""
    return write_json(path, model.to_dict())


def rating_sequence(catalogue: Catalogue, element: str,
                    repetitions: int) -> tuple[tuple[str, int], ...]:
    """Return what a rating clip of one element shows: it plus the defaults it does not replace.

    Matches sim's embedding: the element takes its stage's place in the default sequence
    (grasp from middle, move), or is added before, between or after them by stage.
    """
    motion = catalogue.motion(element)
    order = {s: i for i, s in enumerate(catalogue.stages)}
    steps = [(catalogue.motion(name), 1) for name in catalogue.default_sequence
             if catalogue.motion(name).stage != motion.stage]
    steps.append((motion, int(repetitions)))
    steps.sort(key=lambda step: order[step[0].stage])
    return tuple((m.name, reps) for m, reps in steps)
