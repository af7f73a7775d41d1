"""The study's exclusion policy: each rule, catch trials, older exports and the CLI."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import pandas as pd
import pytest
from click.testing import CliRunner

from analysis.inputs import InputError, validate_ratings, validate_recognition
from analysis.quality import ExclusionPolicy, PolicyError, screen, study_settings
from analysis.recognition import analyse_recognition
from analysis.utilities import estimate_utilities
from planner.common.cli import main
from planner.common.method import PROPERTIES

CLIPS = (("light", "rotate", 1), ("light", "rotate", 2), ("heavy", "fail", 1))


def _ratings(participants: int = 4) -> pd.DataFrame:
    """Return rating answers as a new export has them, every viewing value good."""
    rows = []
    for p in range(participants):
        for i, (prop, element, reps) in enumerate(CLIPS):
            rows.append({"participant": f"P{p}", "property": prop, "element": element,
                         "repetitions": reps, "rating": (p + i) % 4 - 1, "trial_index": i,
                         "rt_ms": 900, "watched_fraction": 1.0, "replays": 0,
                         "playback_errors": 0, "simulated": 0, "catch_expected": ""})
    return pd.DataFrame(rows)


def _clean(frame: pd.DataFrame) -> pd.DataFrame:
    return validate_ratings(frame, source="test ratings")


@pytest.mark.parametrize(("column", "bad", "field"), [
    ("watched_fraction", 0.5, "min_watched_fraction"),
    ("playback_errors", 1, "max_playback_errors"),
    ("rt_ms", 50, "min_rt_ms"),
])
def test_each_answer_rule_excludes_its_answer_and_can_be_switched_off(
    column: str, bad: float, field: str
) -> None:
    frame = _ratings()
    frame.loc[(frame["participant"] == "P1") & (frame["repetitions"] == 2), column] = bad
    answers = _clean(frame)
    screening = screen(answers, ExclusionPolicy(), "rating")
    counts = {r.rule: r.answers for r in screening.rules}
    assert counts[f"answer: {column}"] == 1
    assert sum(counts.values()) == 1
    assert len(screening.kept) == len(answers) - 1
    table, _ = estimate_utilities(screening.kept, n_boot=100, mixed=False)
    n = table.set_index(["property", "element", "repetitions"])["n"]
    assert n[("light", "rotate", 2)] == 3 and n[("heavy", "fail", 1)] == 4
    # Every participant keeps their other answers: an answer rule drops answers only.
    assert screening.participants_kept == 4

    off = screen(answers, ExclusionPolicy(**{field: None}), "rating")
    assert len(off.kept) == len(answers)
    rule = next(r for r in off.rules if r.rule == f"answer: {column}")
    assert not rule.applied and rule.note == "switched off"


def test_a_failed_catch_trial_excludes_the_participant_and_catch_answers_never_count() -> None:
    frame = _ratings()
    catch = [{**frame.iloc[0].to_dict(), "participant": pid, "rating": given,
              "catch_expected": "+2", "trial_index": 9}
             for pid, given in (("P0", 2), ("P1", 2), ("P2", -1), ("P3", 2))]
    answers = _clean(pd.concat([frame, pd.DataFrame(catch)], ignore_index=True))
    screening = screen(answers, ExclusionPolicy(), "rating")
    assert len(screening.catch) == 4
    assert set(screening.kept["participant"]) == {"P0", "P1", "P3"}
    rule = next(r for r in screening.rules if r.rule == "participant: catch trials")
    assert (rule.participants, rule.answers) == (1, len(CLIPS))
    assert screening.excluded == {"P2": ("failed a catch trial",)}
    assert screening.answers_total == len(frame)
    # With the policy off, P2 stays but the catch trials still do not enter the means.
    off = screen(answers, ExclusionPolicy.off(), "rating")
    assert len(off.kept) == len(frame) and off.catch["rating"].tolist() == [2, 2, -1, 2]
    direct, _ = estimate_utilities(answers, n_boot=100, mixed=False)
    expected = frame.groupby(["property", "element", "repetitions"])["rating"].mean()
    for prop, element, reps, mean in direct[["property", "element", "repetitions",
                                             "mean"]].itertuples(index=False):
        assert mean == expected[(prop, element, reps)]


def test_identical_answers_throughout_exclude_the_participant() -> None:
    frame = _ratings()
    frame.loc[frame["participant"] == "P3", "rating"] = 1
    answers = _clean(frame)
    screening = screen(answers, ExclusionPolicy(), "rating")
    assert "P3" not in set(screening.kept["participant"])
    rule = next(r for r in screening.rules if r.rule == "participant: identical answers")
    assert (rule.participants, rule.answers) == (1, len(CLIPS))
    kept = screen(answers, ExclusionPolicy(identical_answers=False), "rating")
    assert "P3" in set(kept.kept["participant"])


def test_rules_count_in_order_so_an_answer_is_excluded_once() -> None:
    frame = _ratings()
    first = (frame["participant"] == "P0") & (frame["repetitions"] == 2)
    frame.loc[first, ["watched_fraction", "rt_ms"]] = [0.2, 10]
    screening = screen(_clean(frame), ExclusionPolicy(), "rating")
    counts = {r.rule: r.answers for r in screening.rules}
    assert counts["answer: watched_fraction"] == 1 and counts["answer: rt_ms"] == 0
    assert screening.answers_total - len(screening.kept) == 1


def test_recognition_catch_trial_is_an_instructed_property() -> None:
    rows = [{"participant": f"P{p}", "time_ratio": 1.0, "shown_property": shown,
             "chosen_property": shown if p else "heavy", "catch_expected": None}
            for p in range(3) for shown in PROPERTIES]
    rows += [{"participant": f"P{p}", "time_ratio": 1.0, "shown_property": "hot",
              "chosen_property": chosen, "catch_expected": "smelly"}
             for p, chosen in ((0, "smelly"), (1, "smelly"), (2, "cold"))]
    answers = validate_recognition(pd.DataFrame(rows))
    screening = screen(answers, ExclusionPolicy(), "chosen_property")
    # P2 failed the catch trial; P0 chose heavy for every clip (identical answers).
    assert set(screening.kept["participant"]) == {"P1"}
    assert screening.excluded == {"P2": ("failed a catch trial",),
                                  "P0": ("gave the same answer to every trial",)}
    results = analyse_recognition(screen(answers, ExclusionPolicy.off(), "chosen_property").kept,
                                  PROPERTIES, n_boot=100)
    # The catch answers (shown hot, chosen smelly) are not in hot's column.
    assert int(results.confusions[1.0]["hot"].sum()) == 3


def test_an_older_export_without_the_columns_excludes_nothing_and_says_why() -> None:
    frame = _ratings()[["participant", "property", "element", "repetitions", "rating"]]
    answers = _clean(frame)
    assert not answers["simulated"].any()
    screening = screen(answers, ExclusionPolicy(), "rating")
    assert len(screening.kept) == len(frame)
    notes = {r.rule: r.note for r in screening.rules if not r.applied}
    assert notes["participant: catch trials"] == "the export has no catch_expected column"
    assert notes["answer: rt_ms"] == "the answers have no rt_ms column"


def test_a_catch_trial_may_repeat_a_rated_clip_but_ordinary_duplicates_are_refused() -> None:
    frame = _ratings(2)
    catch = {**frame.iloc[0].to_dict(), "catch_expected": "2", "rating": 2}
    validate_ratings(pd.concat([frame, pd.DataFrame([catch])], ignore_index=True))
    twice = pd.concat([frame, frame.iloc[[0]]], ignore_index=True)
    with pytest.raises(InputError, match="duplicate"):
        validate_ratings(twice)


@pytest.mark.parametrize(("column", "value", "message"), [
    ("simulated", "maybe", "simulated must be 0 or 1"),
    ("watched_fraction", 1.5, "watched_fraction must be a number 0..1"),
    ("rt_ms", "fast", "rt_ms must be a whole number >= 0"),
])
def test_bad_quality_values_are_named(column: str, value: object, message: str) -> None:
    frame = _ratings(2).astype({column: object})
    frame.loc[1, column] = value
    with pytest.raises(InputError, match=message) as err:
        validate_ratings(frame)
    assert "line 3" in str(err.value)


@pytest.mark.parametrize(("policy", "message"), [
    ({"min_rt": 100}, "unknown field 'min_rt'. Did you mean 'min_rt_ms'"),
    ({"min_watched_fraction": 2}, "must lie in 0..1"),
    ({"catch_trials": "yes"}, "must be true, false or null"),
    ({"max_playback_errors": 0.5}, "must be a whole number"),
])
def test_a_malformed_policy_is_refused_naming_the_field(policy: dict, message: str) -> None:
    with pytest.raises(PolicyError, match=message):
        study_settings({"exclusion_policy": policy}, "study.json")


def _study_json(folder: Path, policy: dict) -> None:
    (folder / "study.json").write_text(json.dumps({
        "schema_version": 1, "kind": "propcomm.study-export", "slug": "s",
        "study_kind": "rating", "viewing_tolerance_s": 0.25, "exclusion_policy": policy,
        "catch_trials": 0}))


def test_cli_applies_the_declared_policy_and_can_switch_it_off(tmp_path: Path) -> None:
    frame = _ratings(5)
    slow = frame["participant"].isin(["P3", "P4"]) & (frame["repetitions"] == 1)
    frame.loc[slow, "rt_ms"] = 500
    source = tmp_path / "ratings.csv"
    frame.to_csv(source, index=False)
    _study_json(tmp_path, {"min_rt_ms": 600, "identical_answers": None})
    out = tmp_path / "u"
    result = CliRunner().invoke(main, ["analyze", "utilities", "--ratings", str(source),
                                       "--out", str(out), "--n-boot", "100"])
    assert result.exit_code == 0, result.output
    assert "rt_ms < 600: 4 answers" in result.output
    assert "identical_answers off" in result.output
    assert "kept: 5 of 5 participants, 11 of 15 answers" in result.output
    written = json.loads((out / "exclusions.json").read_text())
    assert written["answers_kept"] == 11 and written["policy"]["min_rt_ms"] == 600
    n = pd.read_csv(out / "utilities.csv").set_index("repetitions")["n"]
    assert n.loc[2] == 5 and (n.loc[1] == 3).all()

    result = CliRunner().invoke(main, ["analyze", "utilities", "--ratings", str(source),
                                       "--out", str(out), "--n-boot", "100",
                                       "--no-exclusions"])
    assert result.exit_code == 0, result.output
    assert "exclusion policy off" in result.output
    assert (pd.read_csv(out / "utilities.csv")["n"] == 5).all()


def test_cli_refuses_a_bad_study_json_and_writes_nothing(
    tmp_path: Path, refused: Callable[[list[str]], str],
) -> None:
    source = tmp_path / "ratings.csv"
    _ratings().to_csv(source, index=False)
    _study_json(tmp_path, {"min_rt_ms": -5})
    out = tmp_path / "u"
    output = refused(["analyze", "utilities", "--ratings", str(source),
                      "--out", str(out)])
    assert "exclusion_policy.min_rt_ms must not be negative" in output
    assert not out.exists()


def test_cli_refuses_when_the_policy_leaves_no_answer(
    tmp_path: Path, refused: Callable[[list[str]], str],
) -> None:
    source = tmp_path / "ratings.csv"
    _ratings().assign(rt_ms=10).to_csv(source, index=False)
    out = tmp_path / "u"
    output = refused(["analyze", "utilities", "--ratings", str(source),
                      "--out", str(out)])
    assert "no answers are left after the exclusion policy" in output
    assert "--no-exclusions" in output and not out.exists()


def _fake_export(monkeypatch: pytest.MonkeyPatch, frames: dict) -> None:
    """Make `study.export.export_frames` return these frames (the responses export's shape)."""
    import study.export

    monkeypatch.setattr(study.export, "export_frames", lambda url, slug: frames)


def test_study_source_applies_the_policy_the_study_declared(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    ratings = _ratings(4)
    ratings.loc[ratings["participant"] == "P0", "rt_ms"] = 700
    catch = {**ratings.iloc[3].to_dict(), "catch_expected": "2", "rating": -3}
    _fake_export(monkeypatch, {
        "ratings": pd.concat([ratings, pd.DataFrame([catch])], ignore_index=True),
        "study": {"schema_version": 1, "kind": "propcomm.study-export", "slug": "s",
                  "study_kind": "rating", "viewing_tolerance_s": 0.25, "catch_trials": 1,
                  "exclusion_policy": {"min_watched_fraction": 0.95,
                                       "max_playback_errors": 0, "min_rt_ms": 800,
                                       "catch_trials": True, "identical_answers": True}},
    })
    out = tmp_path / "u"
    result = CliRunner().invoke(main, ["analyze", "utilities", "--study", "s", "--database-url",
                                       "sqlite://", "--out", str(out), "--n-boot", "100"])
    assert result.exit_code == 0, result.output
    assert "exclusion policy (study 's')" in result.output
    assert "catch trials left out of every estimate: 1 answers" in result.output
    assert "failed a catch trial: 1 participant (3 answers)" in result.output
    assert "rt_ms < 800: 3 answers" in result.output
    assert "kept: 2 of 4 participants, 6 of 12 answers" in result.output


def test_an_export_without_study_settings_gets_the_default_policy(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    ratings = _ratings(3)
    ratings.loc[0, "watched_fraction"] = 0.9
    _fake_export(monkeypatch, {"ratings": ratings})
    result = CliRunner().invoke(main, ["analyze", "utilities", "--study", "s", "--database-url",
                                       "sqlite://", "--out", str(tmp_path / "u"),
                                       "--n-boot", "100"])
    assert result.exit_code == 0, result.output
    assert "exclusion policy (study 's': defaults)" in result.output
    assert "watched_fraction < 0.95: 1 answer" in result.output
