"""Validation of rating and recognition answers: clear errors naming the rows."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pandas as pd
import pytest

from analysis.inputs import InputError, load_ratings, load_recognition, validate_ratings

GOOD_RATINGS = (
    "participant,property,element,repetitions,rating\n"
    "p1,light,rotate,1,2\n"
    "p1,light,rotate,2,3\n"
    "p2,light,rotate,1,-1\n"
)


def _write(tmp_path: Path, text: str, name: str = "ratings.csv") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _ratings_refusal(tmp_path: Path, text: str) -> str:
    """Return the message load_ratings refuses a ratings.csv of `text` with."""
    with pytest.raises(InputError) as err:
        load_ratings(_write(tmp_path, text))
    return str(err.value)


def test_good_ratings_load_as_integers(tmp_path: Path) -> None:
    df = load_ratings(_write(tmp_path, GOOD_RATINGS))
    assert df["rating"].tolist() == [2, 3, -1]
    assert df["repetitions"].tolist() == [1, 2, 1]


def test_unknown_property_and_element_name_rows_and_suggest(tmp_path: Path) -> None:
    text = GOOD_RATINGS + "p3,ligth,rotate,1,1\np3,light,rotat,1,1\n"
    message = _ratings_refusal(tmp_path, text)
    assert "line 5: property 'ligth' is unknown. Did you mean 'light'?" in message
    assert "line 6: element 'rotat' is unknown. Did you mean 'rotate'" in message
    assert "ratings.csv" in message


def test_rating_out_of_range_and_non_integer(tmp_path: Path) -> None:
    text = GOOD_RATINGS + "p3,light,rotate,1,4\np3,light,rotate,2,1.5\np3,light,rotate,3,x\n"
    message = _ratings_refusal(tmp_path, text)
    assert "rating outside -3..3" in message and "line 5: rating '4'" in message
    assert "line 6: rating '1.5'" in message and "line 7: rating 'x'" in message


def test_repetitions_beyond_an_unrepeatable_element(tmp_path: Path) -> None:
    text = GOOD_RATINGS + "p3,smelly,cover while grasp,2,1\np3,light,rotate,5,1\n"
    message = _ratings_refusal(tmp_path, text)
    assert "line 5: repetitions 2 for 'cover while grasp' (allowed 1..1)" in message
    assert "line 6: repetitions 5 for 'rotate' (allowed 1..4)" in message


def test_duplicate_participant_clip_rows_are_named(tmp_path: Path) -> None:
    text = GOOD_RATINGS + "p2,light,rotate,1,2\n"
    message = _ratings_refusal(tmp_path, text)
    assert "duplicate (participant, clip)" in message
    assert "line 4:" in message and "line 5:" in message and "line 2:" not in message


def test_missing_columns_are_listed(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="missing column\\(s\\) repetitions, rating"):
        load_ratings(_write(tmp_path, "participant,property,element\np1,light,rotate\n"))


def test_recognition_validation(tmp_path: Path) -> None:
    text = (
        "participant,time_ratio,shown_property,chosen_property,plausible\n"
        "p1,1.0,light,light,light;heavy\n"
        "p1,1.0,light,heavy,\n"
        "p1,zero,hot,colt,hot;fragil\n"
    )
    with pytest.raises(InputError) as err:
        load_recognition(_write(tmp_path, text, "recognition.csv"))
    message = str(err.value)
    assert "line 4: chosen_property 'colt' is unknown. Did you mean 'cold'" in message
    assert "line 4: time_ratio 'zero'" in message
    assert "line 4: plausible 'fragil' is unknown. Did you mean 'fragile'" in message
    assert "duplicate" in message and "line 2:" in message and "line 3:" in message


def test_recognition_marks_correct_answers(tmp_path: Path) -> None:
    text = (
        "participant,time_ratio,shown_property,chosen_property\n"
        "p1,1,light,light\np1,1,heavy,light\np1,2,heavy,heavy\n"
    )
    df = load_recognition(_write(tmp_path, text, "recognition.csv"))
    assert df["correct"].tolist() == [1, 0, 1]
    assert df["time_ratio"].tolist() == [1.0, 1.0, 2.0]


def test_cli_bad_input_writes_nothing(
    tmp_path: Path, refused: Callable[[list[str]], str],
) -> None:
    bad = _write(tmp_path, GOOD_RATINGS + "p2,light,rotate,2,9\n")
    out = tmp_path / "out"
    output = refused(["analyze", "utilities", "--ratings", str(bad),
                      "--out", str(out)])
    assert "line 5: rating '9'" in output
    assert not out.exists()
    assert list(tmp_path.iterdir()) == [bad]


def test_frames_from_a_database_validate_like_files() -> None:
    frame = pd.DataFrame(
        {"participant": ["a", "a"], "property": ["light", "light"],
         "element": ["rotate", "rotate"], "repetitions": [1, 1], "rating": [1, 2]}
    )
    with pytest.raises(InputError, match="duplicate"):
        validate_ratings(frame, source="study 'x' ratings")


def test_an_unknown_study_or_an_unupgraded_database_is_an_input_error(tmp_path: Path) -> None:
    from click.testing import CliRunner

    from analysis.inputs import study_rating_answers
    from planner.common.cli import main

    bare = f"sqlite:///{tmp_path / 'bare.db'}"
    with pytest.raises(InputError, match="propcomm db upgrade"):
        study_rating_answers(bare, "nope")
    upgraded = f"sqlite:///{tmp_path / 'upgraded.db'}"
    assert CliRunner().invoke(main, ["db", "upgrade", "--database-url", upgraded]).exit_code == 0
    with pytest.raises(InputError, match="no study 'nope'"):
        study_rating_answers(upgraded, "nope")
    result = CliRunner().invoke(main, ["report", "--study", "nope", "--database-url", upgraded,
                                       "--out", str(tmp_path / "report")])
    assert result.exit_code != 0 and "no study 'nope'" in result.output
    assert result.exception is None or isinstance(result.exception, SystemExit)
