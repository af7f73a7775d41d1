"""Recognition model files: round trip, probabilities, and errors that name what is wrong."""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path
from typing import Any

import pytest

from planner.catalogue import load_catalogue
from planner.common.method import PROPERTIES
from planner.recognition import (
    NONE,
    RecognitionModel,
    RecognitionModelError,
    load_recognition_model,
    rating_sequence,
    save_recognition_model,
)

BASE: dict[str, Any] = {
    "schema_version": 1, "kind": "propcomm.recognition-model",
    "properties": list(PROPERTIES),
    "bias": {p: 0.1 * i for i, p in enumerate(PROPERTIES)},
    "none_logit": -1.0,
    "evidence": [
        {"element": "fan", "repetitions": 2, "evidence": {"hot": 1.2, "smelly": 0.8}},
        {"element": "touch and withdraw with pause", "repetitions": 1,
         "evidence": {"cold": 1.0, "sticky": 0.9}},
    ],
    "provenance": {"source": "test", "date": "2026-12-16", "simulated": True},
}


def write(tmp_path: Path, data: dict[str, Any]) -> Path:
    """Write a model dict to a file and return its path."""
    path = tmp_path / "recognition_model.json"
    path.write_text(json.dumps(data), encoding="utf-8")
    return path


def test_round_trip_keeps_every_number(tmp_path: Path) -> None:
    model = load_recognition_model(write(tmp_path, BASE))
    again = load_recognition_model(save_recognition_model(model, tmp_path / "copy.json"))
    assert again.to_dict() == model.to_dict()
    assert again.evidence_for("fan", 2)["hot"] == 1.2
    assert again.simulated is True


def test_probabilities_are_the_softmax_of_bias_plus_summed_evidence(tmp_path: Path) -> None:
    model = load_recognition_model(write(tmp_path, BASE))
    seq = [("fan", 2), ("touch and withdraw with pause", 1), ("move", 1), ("fan", 1)]
    probs = model.probabilities(seq)
    logit = {p: BASE["bias"][p] for p in PROPERTIES}
    logit["hot"] += 1.2
    logit["smelly"] += 0.8
    logit["cold"] += 1.0
    logit["sticky"] += 0.9
    total = sum(math.exp(v) for v in logit.values())
    for p in PROPERTIES:
        assert probs[p] == pytest.approx(math.exp(logit[p]) / total)
    with_none = model.probabilities(seq, none=True)
    assert set(with_none) == {*PROPERTIES, NONE}
    assert with_none[NONE] == pytest.approx(
        math.exp(-1.0) / (total + math.exp(-1.0)))
    assert sum(with_none.values()) == pytest.approx(1.0)


def test_large_logits_do_not_overflow() -> None:
    model = RecognitionModel(("hot", "cold"), {"hot": 0.0, "cold": 0.0}, 0.0,
                             {("fan", 1): {"hot": 900.0}})
    assert model.probabilities([("fan", 1)])["hot"] == pytest.approx(1.0)


def test_rating_sequence_embeds_the_element_like_the_rating_clips() -> None:
    c = load_catalogue()
    assert rating_sequence(c, "fan", 2) == (("fan", 2), ("grasp from middle", 1), ("move", 1))
    assert rating_sequence(c, "grasp from top", 1) == (("grasp from top", 1), ("move", 1))
    assert rating_sequence(c, "rub while hold", 3) == (
        ("grasp from middle", 1), ("rub while hold", 3), ("move", 1))
    assert rating_sequence(c, "fan while move", 1) == (
        ("grasp from middle", 1), ("fan while move", 1))


def _edit(change: Any) -> dict[str, Any]:
    data = copy.deepcopy(BASE)
    change(data)
    return data


@pytest.mark.parametrize(("change", "message"), [
    (lambda d: d.update(kind="propcomm.utilities"), "kind must be"),
    (lambda d: d.update(schema_version=2), "schema_version 2"),
    (lambda d: d["evidence"][0].update(element="fann"), "unknown key element 'fann'"),
    (lambda d: d["evidence"][0]["evidence"].update(hott=1.0), "unknown property 'hott'"),
    (lambda d: d["bias"].update(warm=1.0), "unknown property 'warm'"),
    (lambda d: d["bias"].pop("cold"), "missing properties ['cold']"),
    (lambda d: d["properties"].append("spiky"), "unknown property 'spiky'"),
    (lambda d: d["properties"].append("hot"), "distinct"),
    (lambda d: d["evidence"][1].update(element="grasp from top", repetitions=2),
     "allows repetitions 1..1"),
    (lambda d: d["evidence"][0].update(repetitions=5), "allows repetitions 1..4"),
    (lambda d: d["evidence"][0].update(repetitions=0), "integer >= 1"),
    (lambda d: d["evidence"].append(copy.deepcopy(d["evidence"][0])), "listed twice"),
    (lambda d: d.update(none_logit="low"), "finite number"),
    (lambda d: d["evidence"][0]["evidence"].update(hot=True), "finite number"),
    (lambda d: d.pop("provenance"), "'provenance'"),
    (lambda d: d["provenance"].update(simulated="yes"), "simulated"),
])
def test_bad_files_are_refused_naming_the_file_and_the_fault(
        tmp_path: Path, change: Any, message: str) -> None:
    path = write(tmp_path, _edit(change))
    with pytest.raises(RecognitionModelError) as info:
        load_recognition_model(path)
    assert message in str(info.value)
    assert str(path) in str(info.value)


def test_unknown_element_is_allowed_without_a_catalogue_check(tmp_path: Path) -> None:
    path = write(tmp_path, _edit(lambda d: d["evidence"][0].update(element="wave")))
    model = load_recognition_model(path, check_elements=False)
    assert model.evidence_for("wave", 2)["hot"] == 1.2
    with pytest.raises(RecognitionModelError, match="unknown key element 'wave'"):
        model.check_catalogue(load_catalogue())


def test_missing_file_and_bad_json_are_refused(tmp_path: Path) -> None:
    with pytest.raises(RecognitionModelError, match="no such file"):
        load_recognition_model(tmp_path / "absent.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{", encoding="utf-8")
    with pytest.raises(RecognitionModelError, match="not readable JSON"):
        load_recognition_model(bad)


def test_a_model_built_in_python_is_checked_too() -> None:
    with pytest.raises(RecognitionModelError, match="unknown property 'warm'"):
        RecognitionModel(("hot", "cold"), {"hot": 0.0, "cold": 0.0}, 0.0,
                         {("fan", 1): {"warm": 1.0}})
