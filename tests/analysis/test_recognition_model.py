"""Element recognition analysis and the recognition model fit (issue 12, parts 1 and 2)."""

from __future__ import annotations

from pathlib import Path
from types import MappingProxyType

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from analysis.elements import element_choices, element_confusion, validate_elements
from analysis.inputs import InputError, load_vocabulary
from analysis.recognition_model import (
    fit_recognition_model,
    parse_sequence,
    simulate_choices,
    simulate_element_answers,
)
from planner.catalogue import load_catalogue
from planner.common.cli import main
from planner.common.method import PROPERTIES
from planner.recognition import RecognitionModel, load_recognition_model, rating_sequence
from planner.utilities import load_utilities

#: Rating clips of distinct (element, repetitions), across all four stages.
ELEMENT_CLIPS: tuple[tuple[str, str, int], ...] = (
    ("hot", "fan", 1), ("hot", "fan", 2), ("hot", "grasp from top", 1),
    ("cold", "rub", 2), ("sticky", "touch and withdraw with pause", 1),
    ("heavy", "jitter while move", 1), ("light", "raise and lower", 2),
    ("slippery", "slip", 1), ("fragile", "tap", 2), ("smelly", "cover while grasp", 1),
    ("light", "rotate", 3), ("heavy", "fail", 2),
)


def known_model(seed: int, scale: float = 1.5) -> RecognitionModel:
    """Return a made-up true model: random evidence for every clip, zero for the defaults."""
    rng = np.random.default_rng(seed)
    evidence = {(e, r): MappingProxyType({p: float(rng.normal(0.0, scale)) for p in PROPERTIES})
                for _, e, r in ELEMENT_CLIPS}
    for default in ("grasp from middle", "move"):
        evidence[(default, 1)] = MappingProxyType({p: 0.0 for p in PROPERTIES})
    return RecognitionModel(
        properties=PROPERTIES, bias=MappingProxyType({p: 0.0 for p in PROPERTIES}),
        none_logit=0.3, evidence=MappingProxyType(evidence))


def _probability_error(truth: RecognitionModel, fitted: RecognitionModel) -> np.ndarray:
    """Return the fitted minus the true choice probabilities over every clip and answer."""
    catalogue = load_catalogue()
    errors = []
    for _, element, reps in ELEMENT_CLIPS:
        sequence = rating_sequence(catalogue, element, reps)
        want = truth.probabilities(sequence, none=True)
        got = fitted.probabilities(sequence, none=True)
        errors += [got[k] - want[k] for k in want]
    return np.array(errors)


def test_fit_recovers_known_evidence() -> None:
    truth = known_model(1)
    answers = validate_elements(simulate_element_answers(truth, ELEMENT_CLIPS, 60, seed=2))
    result = fit_recognition_model(answers, None, utilities=load_utilities(), seed=0)
    error = _probability_error(truth, result.model)
    rmse = float(np.sqrt(np.mean(error**2)))
    # 60 answers per clip: the sampling error of a share is at most 0.065.
    assert rmse < 0.05, rmse
    # Evidence itself (up to the per-clip level the softmax cannot see): centred vectors.
    # A very unlikely answer's evidence is barely seen, so correlation, not equality.
    catalogue = load_catalogue()
    correlations = []
    for _, element, reps in ELEMENT_CLIPS:
        want = np.array([truth.evidence[(element, reps)][p] for p in PROPERTIES])
        got = np.array([result.model.logits(rating_sequence(catalogue, element, reps))[p]
                        for p in PROPERTIES])
        correlations.append(np.corrcoef(want, got)[0, 1])
    assert np.mean(correlations) > 0.8, correlations
    assert result.cv.model["log_loss"] < result.cv.uniform["log_loss"]
    assert result.cv.model["accuracy"] > result.cv.uniform["accuracy"]
    assert result.model.provenance["simulated"] is True
    assert result.model.provenance["penalty"]["lambda"] in (0.03, 0.1, 0.3, 1.0, 3.0, 10.0, 30.0)


def test_fit_on_sequences_alone_and_both() -> None:
    truth = known_model(3)
    catalogue = load_catalogue()
    sequences = [(("fan", 2), ("grasp from top", 1), ("move", 1)),
                 (("grasp from middle", 1), ("raise and lower", 2), ("move", 1)),
                 (("slip", 1), ("grasp from middle", 1), ("jitter while move", 1)),
                 (("cover while grasp", 1), ("tap", 2), ("move", 1)),
                 (("rub", 2), ("grasp from middle", 1), ("move", 1))]
    drawn = simulate_choices(truth, sequences, 40, seed=5)
    text = [" + ".join(f"{e} x{r}" for e, r in sequences[i]) for i in drawn["trial"]]
    responses = pd.DataFrame({"participant": drawn["participant"], "sequence": text,
                              "chosen_property": drawn["chosen"]})
    alone = fit_recognition_model(None, responses, seed=0)
    assert alone.model.provenance["fitted_on"] == ["recognition"]
    for seq in sequences:
        want, got = truth.probabilities(seq), alone.model.probabilities(seq)
        assert max(abs(want[p] - got[p]) for p in PROPERTIES) < 0.2
    elements = validate_elements(simulate_element_answers(truth, ELEMENT_CLIPS, 20, seed=6))
    both = fit_recognition_model(elements, responses, seed=0)
    assert both.model.provenance["fitted_on"] == ["element-recognition", "recognition"]
    assert both.cv.trials == len(elements) + len(responses)
    assert rating_sequence(catalogue, "fan", 2) == (("fan", 2), ("grasp from middle", 1),
                                                    ("move", 1))


def test_unknown_element_or_property_is_refused() -> None:
    answers = simulate_element_answers(known_model(0), ELEMENT_CLIPS[:3], 3, seed=0)
    bad_element = answers.copy()
    bad_element.loc[1, "element"] = "fann"
    with pytest.raises(InputError, match=r"element 'fann' is unknown.*fan"):
        validate_elements(bad_element)
    bad_chosen = answers.copy()
    bad_chosen.loc[0, "chosen"] = "warm"
    with pytest.raises(InputError, match=r"chosen 'warm' is unknown"):
        validate_elements(bad_chosen)
    with pytest.raises(InputError, match=r"unknown key element 'jiggle'"):
        parse_sequence("grasp from middle + jiggle x2", load_vocabulary(), "answer 3")
    with pytest.raises(InputError, match=r"'grasp from top' allows repetitions 1..1"):
        parse_sequence("grasp from top x2 + move", load_vocabulary(), "answer 3")
    responses = pd.DataFrame({"participant": ["a", "b"], "sequence": ["fan + move", "wiggle"],
                              "chosen_property": ["hot", "cold"]})
    with pytest.raises(InputError, match="wiggle"):
        fit_recognition_model(None, responses)


def test_element_confusion_rates_and_intervals() -> None:
    rows = []
    # Known shares per cell: 7 of 10 choose hot for fan x2, 5 of 10 none for rub.
    for p in range(10):
        rows.append({"participant": f"p{p}", "property": "hot", "element": "fan",
                     "repetitions": 2, "chosen": "hot" if p < 7 else "smelly"})
        rows.append({"participant": f"p{p}", "property": "cold", "element": "rub",
                     "repetitions": 1, "chosen": "none" if p < 5 else "sticky"})
    answers = validate_elements(pd.DataFrame(rows))
    results = element_confusion(answers, element_choices(load_vocabulary(), {}), n_boot=500)
    table = results.table.set_index(["element", "repetitions", "chosen"])
    assert table.loc[("fan", 2, "hot"), "rate"] == pytest.approx(0.7)
    assert table.loc[("fan", 2, "smelly"), "count"] == 3
    assert table.loc[("rub", 1, "none"), "rate"] == pytest.approx(0.5)
    low, high = table.loc[("fan", 2, "hot"), ["ci_low", "ci_high"]]
    assert 0.3 < low < 0.7 < high <= 1.0
    matrix = results.matrix()
    assert list(matrix.columns) == [*PROPERTIES, "none"]
    np.testing.assert_allclose(matrix.sum(axis=1), 1.0)


def test_cli_elements_and_model(tmp_path: Path) -> None:
    truth = known_model(4)
    elements = simulate_element_answers(truth, ELEMENT_CLIPS, 12, seed=1)
    path = tmp_path / "element_recognition.csv"
    elements.assign(simulated=1).to_csv(path, index=False)
    runner = CliRunner()
    out = tmp_path / "elements"
    result = runner.invoke(main, ["analyze", "elements", "--responses", str(path),
                                  "--out", str(out), "--n-boot", "200"])
    assert result.exit_code == 0, result.output
    assert (out / "element_heatmap.png").read_bytes()[:4] == b"\x89PNG"
    table = pd.read_csv(out / "element_confusion.csv")
    assert set(table["chosen"]) == {*PROPERTIES, "none"}
    assert "SIMULATED" in result.output
    model_dir = tmp_path / "model"
    result = runner.invoke(main, ["analyze", "recognition-model", "--elements", str(path),
                                  "--out", str(model_dir), "--lambdas", "0.3,3"])
    assert result.exit_code == 0, result.output
    assert "uniform guess" in result.output and "softmax of summed utilities" in result.output
    model = load_recognition_model(model_dir / "recognition_model.json")
    assert model.provenance["penalty"]["lambda"] in (0.3, 3.0)
    assert model.provenance["simulated"] is True
    bad = elements.copy()
    bad.loc[0, "element"] = "rubb"
    bad.to_csv(path, index=False)
    result = runner.invoke(main, ["analyze", "recognition-model", "--elements", str(path),
                                  "--out", str(tmp_path / "bad")])
    assert result.exit_code != 0
    assert "'rubb' is unknown" in result.output
    assert not (tmp_path / "bad").exists()


def test_l1_penalty_keeps_most_evidence_on_its_utility_centre() -> None:
    """Evidence equal to utility except one element: L1 moves that one, leaves the rest."""
    table = load_utilities()
    evidence = {}
    for prop, row in table.rows.items():
        for element, values in row.items():
            for k, value in enumerate(values):
                if value is not None:
                    evidence.setdefault((element, k + 1), {})[prop] = float(value)
    # rub x2 reads as sticky, which its utility row does not say.
    evidence[("rub", 2)] = {"sticky": 2.0}
    truth = RecognitionModel(PROPERTIES, MappingProxyType({p: 0.0 for p in PROPERTIES}), 0.5,
                             MappingProxyType({k: MappingProxyType(v)
                                               for k, v in evidence.items()}))
    answers = validate_elements(simulate_element_answers(truth, ELEMENT_CLIPS, 60, seed=9))
    fit = fit_recognition_model(answers, None, utilities=table, penalty="l1",
                                lambdas=(1.0, 3.0, 10.0))
    assert fit.model.provenance["penalty"]["kind"] == "l1"
    rub = fit.model.evidence[("rub", 2)]
    assert rub["sticky"] > rub["cold"] + 0.5
    with pytest.raises(InputError, match="penalty must be one of l2, l1"):
        fit_recognition_model(answers, None, penalty="l3")


def test_cli_fits_on_sequence_recognition_answers(tmp_path: Path) -> None:
    truth = known_model(8)
    sequences = [(("fan", 2), ("grasp from top", 1), ("move", 1)),
                 (("slip", 1), ("grasp from middle", 1), ("jitter while move", 1))]
    drawn = simulate_choices(truth, sequences, 10, seed=4)
    frame = pd.DataFrame({
        "participant": drawn["participant"], "time_ratio": 1.0 + drawn["trial"],
        "shown_property": ["hot" if t == 0 else "slippery" for t in drawn["trial"]],
        "chosen_property": drawn["chosen"],
        "sequence": [" + ".join(f"{e} x{r}" for e, r in sequences[t]) for t in drawn["trial"]]})
    path = tmp_path / "recognition.csv"
    frame.to_csv(path, index=False)
    out = tmp_path / "model"
    result = CliRunner().invoke(main, ["analyze", "recognition-model", "--responses", str(path),
                                       "--out", str(out), "--no-exclusions",
                                       "--lambdas", "1,10", "--prior", "zero"])
    assert result.exit_code == 0, result.output
    model = load_recognition_model(out / "recognition_model.json")
    assert model.provenance["fitted_on"] == ["recognition"]
    assert model.provenance["penalty"]["toward"] == "zero"
    assert ("jitter while move", 1) in model.evidence
