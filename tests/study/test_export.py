"""Exports a lab can open safely: neutralised formulas, plain UTF-8, one answer file."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

from flask.testing import FlaskClient
from sqlalchemy import text

from study.db import get_engine
from study.export import FORMULA_STARTS, export_frames, spreadsheet_safe, write_export

from .walks import Person, walk

FORMULA = '=HYPERLINK("http://example.org/x?"&A1, "click")'
ANSWERS = ["+1 it was fine", "ünïcødé — 重い箱を持ち上げた", "@SUM(A1:A9)"]


def session_with(client: FlaskClient, slug: str, comments: str, answers: list[str],
                 **join: Any) -> None:
    """Walk one participant through every step over the API, ending with these answers."""
    walk(client, slug, Person(age=40, gender="other", comments=comments, closing=answers),
         **join)


def read_rows(path: Path) -> list[dict[str, str]]:
    """Read a CSV file as a spreadsheet importer would, as UTF-8."""
    with path.open(encoding="utf-8", newline="") as fh:
        return list(csv.DictReader(fh))


def test_spreadsheet_safe_prefixes_only_formula_starts():
    for start in FORMULA_STARTS:
        assert spreadsheet_safe(f"{start}x") == f"'{start}x"
    assert spreadsheet_safe("fine =1+1") == "fine =1+1"
    assert spreadsheet_safe("") == "" and spreadsheet_safe(None) is None
    assert spreadsheet_safe(-3) == -3  # numbers are data, not text


def test_free_text_is_neutralised_and_post_answers_read_back_as_utf8(
    client, db_url, new_study, rating_manifest, tmp_path
):
    slug = new_study("rating", rating_manifest)
    session_with(client, slug, FORMULA, ANSWERS, external_id="-cmd|calc")
    session_with(client, slug, "\tindented", ["plain"])
    # Stored as readable UTF-8 in the database itself, not as \u escapes.
    with get_engine(db_url).connect() as connection:
        raw = connection.execute(
            text("SELECT CAST(post_answers AS TEXT) FROM participants ORDER BY id")
        ).scalars().all()
    assert "ünïcødé — 重い箱を持ち上げた" in raw[0] and "\\u" not in raw[0]
    out = tmp_path / "export"
    write_export(export_frames(db_url, slug), out)
    first, second = read_rows(out / "participants.csv")
    assert first["comments"] == "'" + FORMULA
    assert first["external_id"] == "'-cmd|calc"
    assert second["comments"] == "'\tindented"
    # Each answer comes with the closing question it answers, as study.json has them.
    prompts = json.loads((out / "study.json").read_text())["post_prompts"]
    assert json.loads(second["post_answers"]) == [{"question": prompts[0], "answer": "plain"}]
    # The JSON inside is the answers as typed (no leading ': a list starts with "[").
    assert json.loads(first["post_answers"]) == [
        {"question": prompts[i] if i < len(prompts) else None, "answer": answer}
        for i, answer in enumerate(ANSWERS)]
    assert "\\u" not in (out / "participants.csv").read_text(encoding="utf-8")
    # Ratings stay numbers: a negative rating is data, not a formula.
    assert {row["rating"] for row in read_rows(out / "ratings.csv")} == {"1"}
    codebook = {(r["file"], r["column"]): r["description"] for r in read_rows(out / "codebook.csv")}
    assert "OWASP" in codebook[("participants.csv", "comments")]
    assert "UTF-8" in codebook[("participants.csv", "post_answers")]


def test_an_export_carries_only_its_own_answer_file(
    client, db_url, new_study, rating_manifest, small_recognition_manifest, tmp_path
):
    for kind, manifest, own, other in (
        ("rating", rating_manifest, "ratings", "recognition"),
        ("recognition", small_recognition_manifest, "recognition", "ratings"),
    ):
        slug = new_study(kind, manifest)
        session_with(client, slug, "ok", [])
        out = tmp_path / kind
        names = {path.name for path in write_export(export_frames(db_url, slug), out)}
        assert f"{own}.csv" in names and f"{other}.csv" not in names
        assert names == {p.name for p in out.iterdir()}
        files = {row["file"] for row in read_rows(out / "codebook.csv")}
        assert files == {f"{own}.csv", "participants.csv", "stimuli.csv"}
        assert len(read_rows(out / f"{own}.csv")) >= 1


def test_every_exported_column_has_a_codebook_row_and_online_people_are_not_lab(
    client, db_url, new_study, rating_manifest, tmp_path
):
    slug = new_study("rating", rating_manifest, language="ja",
                     interview_questions=("What did you notice?",))
    session_with(client, slug, "ok", [])
    session_with(client, slug, "ok", [], language="en")
    out = tmp_path / "export"
    written = write_export(export_frames(db_url, slug), out)
    names = {p.name for p in written}
    # A study with interview questions has interview.csv (empty here: nobody was in the
    # lab), and one without lab sessions no lab_events.csv.
    assert "interview.csv" in names and "lab_events.csv" not in names
    assert read_rows(out / "interview.csv") == []
    codebook = {(r["file"], r["column"]) for r in read_rows(out / "codebook.csv")}
    for name in names - {"codebook.csv", "study.json"}:
        with (out / name).open(encoding="utf-8", newline="") as fh:
            header = next(csv.reader(fh))
        assert [c for c in header if (name, c) not in codebook] == [], name
    people = read_rows(out / "participants.csv")
    assert [(p["language"], p["lab"]) for p in people] == [("ja", "False"), ("en", "False")]
    settings = json.loads((out / "study.json").read_text(encoding="utf-8"))
    assert settings["language"] == "ja"
    assert settings["interview_questions"] == ["What did you notice?"]


def test_study_json_says_what_was_asked(client, db_url, new_study, rating_manifest, tmp_path):
    slug = new_study("rating", rating_manifest, consent_text="You agree to watch clips.",
                     post_prompts=("What helped?", "What confused you?"))
    session_with(client, slug, "ok", ["the arm", "nothing"])
    out = tmp_path / "export"
    write_export(export_frames(db_url, slug), out)
    study = json.loads((out / "study.json").read_text())
    assert study["consent_text"] == "You agree to watch clips."
    assert study["post_prompts"] == ["What helped?", "What confused you?"]
    (person,) = read_rows(out / "participants.csv")
    assert json.loads(person["post_answers"]) == [
        {"question": "What helped?", "answer": "the arm"},
        {"question": "What confused you?", "answer": "nothing"}]
    codebook = {(r["file"], r["column"]): r["description"] for r in read_rows(out / "codebook.csv")}
    assert "question" in codebook[("participants.csv", "post_answers")]


def test_participant_columns_follow_the_table():
    from study.export import PARTICIPANT_COLUMNS, PARTICIPANT_DOC, STORED_COLUMNS
    from study.models import Participant

    table = [c.name for c in Participant.__table__.c]
    # Every stored column is exported or left out on purpose; secrets never go out.
    assert [c for c in table if c in STORED_COLUMNS] == STORED_COLUMNS
    assert {"token", "completion_code", "bot_credential_id"}.isdisjoint(PARTICIPANT_COLUMNS)
    assert set(PARTICIPANT_DOC) == set(PARTICIPANT_COLUMNS)
