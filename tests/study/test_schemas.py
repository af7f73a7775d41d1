"""Request and reply bodies are declared once as msgspec Structs; the document comes from them."""

from __future__ import annotations

import json
import time
from typing import Any

import msgspec
import pytest
from flask.testing import FlaskClient

from study import schemas
from study.trial_types import TRIAL_TYPES, TrialAnswer

API = "/api/v1"


def refused(struct: type[msgspec.Struct], body: Any) -> tuple[str, str]:
    """Return the field and message of the SchemaError a body raises."""
    raw = body if isinstance(body, bytes) else json.dumps(body).encode()
    with pytest.raises(schemas.SchemaError) as caught:
        schemas.validate(struct, raw)
    return caught.value.field, caught.value.message


def test_answer_schemas_are_the_trial_types_own_structs():
    for kind, declared in TRIAL_TYPES.items():
        # The document's schema is generated from the Struct the type's folder declares:
        # what is checked is what is shown, with no copy in between.
        assert schemas.answer_struct(kind) is declared.answer
        assert issubclass(declared.answer, TrialAnswer)
        _ref, own = msgspec.json.schema_components([declared.answer])
        generated = {k: v for k, v in own[declared.answer.__name__].items() if k != "title"}
        assert schemas.answer_component(kind) == generated
        assert generated["additionalProperties"] is False
        assert set(TrialAnswer.__struct_fields__) <= set(generated["properties"])


def test_a_study_document_declares_its_own_kind_of_answer_only():
    path = "/api/v1/participants/{token}/trials/{index}"
    # The study-wide document cannot know a study's kind, so it leaves the answer out.
    assert path not in schemas.openapi_document()["paths"]
    for kind in TRIAL_TYPES:
        doc = schemas.openapi_document(kind, "s-1")
        schema = doc["paths"][path]["post"]["requestBody"]["content"]["application/json"]
        assert schema["schema"] == {"$ref": f"#/components/schemas/{kind.capitalize()}Answer"}
        slug = doc["paths"]["/api/v1/studies/{slug}"]["get"]["parameters"][0]["schema"]
        assert slug["enum"] == ["s-1"]


def test_a_recognition_study_document_offers_that_study_s_choices_only():
    from types import SimpleNamespace

    from study.trial_types.recognition import offered_choices

    path = "/api/v1/participants/{token}/trials/{index}"
    plain = SimpleNamespace(offer_groups=None, plausible=False)
    grouped = SimpleNamespace(offer_groups={"temperature": ["hot", "cold"]}, plausible=True)
    for study in (plain, grouped):
        doc = schemas.openapi_document("recognition", "s-1", study)
        body = doc["paths"][path]["post"]["requestBody"]["content"]["application/json"]
        fields = body["schema"]["properties"]
        assert fields["chosen"] == {"enum": offered_choices(study)}
        assert ("plausible" in fields) is study.plausible
    assert "temperature" not in offered_choices(plain)
    assert "temperature" in offered_choices(grouped)


def test_document_components_are_the_structs_schemas():
    doc = schemas.openapi_document()
    _refs, generated = msgspec.json.schema_components(
        [*schemas.REQUESTS, *schemas.REPLIES], ref_template="#/components/schemas/{name}")
    components = doc["components"]["schemas"]
    answers = {f"{kind.capitalize()}Answer" for kind in TRIAL_TYPES}
    assert set(components) == set(generated) | answers
    for name, schema in generated.items():
        assert components[name] == {k: v for k, v in schema.items() if k != "title"}, name
    # Every reference in the document names a component it holds.
    refs = set()

    def walk(node: Any) -> None:
        if isinstance(node, dict):
            if "$ref" in node:
                refs.add(node["$ref"].rsplit("/", 1)[-1])
            for value in node.values():
                walk(value)
        elif isinstance(node, list):
            for value in node:
                walk(value)

    walk(doc)
    assert refs and refs <= set(components)


@pytest.mark.parametrize(("struct", "body", "field", "words"), [
    (schemas.Join, {"external_id": ""}, "external_id", "at least 1 characters"),
    (schemas.Join, {"external_id": "a b"}, "external_id", "not allowed"),
    (schemas.Join, {"simulated": True}, "simulated", "X-Propcomm-Bot-Credential header"),
    (schemas.Join, {"bad": 1}, "bad", "valid: external_id, study_id, session_id, token"),
    (schemas.Join, {"external_id": "a\u0000"}, "external_id", "not allowed"),
    (schemas.Consent, {"agree": False}, "agree", "must be True"),
    (schemas.Consent, {}, "agree", "agree is required"),
    (schemas.Demographics, {"age": 17, "gender": "male"}, "age", "at least 18"),
    (schemas.Demographics, {"age": 30.5, "gender": "male"}, "age", "of type integer"),
    (schemas.Demographics, {"age": 17.0, "gender": "male"}, "age", "at least 18"),
    (schemas.Demographics, {"age": 30, "gender": "femal"}, "gender",
     "one of: female, male, non-binary"),
    (schemas.Instructions, {"x": 1}, "x", "valid: none (send {})"),
    (schemas.Post, {"comments": "x" * (schemas.MAX_TEXT + 1)}, "comments", "at most 5000"),
    (schemas.Post, {"comments": "", "answers": ["a"] * 11}, "answers", "at most 10 items"),
    (schemas.Post, {"comments": "a\u0000b"}, "comments", "control character"),
    (schemas.Post, {"comments": "ok", "answers": ["fine", "\u007f"]}, "answers",
     "control character"),
    (schemas.Post, [1], "", "body must be of type object"),
    (schemas.Post, b"", "", "body must be of type object"),
])
def test_request_bodies_are_refused_naming_the_field(struct, body, field, words):
    got_field, message = refused(struct, body)
    assert got_field == field
    assert words in message


def test_answers_are_strict():
    rating = schemas.answer_struct("rating")
    for body, field in [
        ({"rating": 4}, "rating"), ({"rating": 2.5}, "rating"), ({"rating": True}, "rating"),
        ({"rating": 4.0}, "rating"),
        ({"rating": "2"}, "rating"), ({"rating": None}, "rating"), ({}, "rating"),
        ({"rating": 1, "chosen": "hot"}, "chosen"),
        ({"rating": 1, "rt_ms": None}, "rt_ms"),
        ({"rating": 1, "watched_fraction": 1.5}, "watched_fraction"),
        ({"rating": 1, "replays": -1}, "replays"),
        (b'{"rating": 1, "rt_ms": 1e999}', "rt_ms"),
    ]:
        assert refused(rating, body)[0] == field, body
    recognition = schemas.answer_struct("recognition")
    assert refused(recognition, {"chosen": "hot", "plausible": ["cold", "cold"]}) == (
        "plausible", "plausible must not repeat an item")
    assert refused(recognition, {"chosen": "hot", "plausible": ["warm"]})[0] == "plausible"
    assert refused(recognition, {"rating": 2})[0] == "rating"
    # Only the fields given come back: the service tells "not sent" from any value.
    assert schemas.validate(rating, b'{"rating": -3, "watched_fraction": 1}') == {
        "rating": -3, "watched_fraction": 1.0}


@pytest.mark.parametrize("char", ["\x00", "\x01", "\x08", "\x0b", "\x0c", "\x1b", "\x1f",
                                  "\x7f", "\x80", "\x9f"])
def test_free_text_refuses_control_characters(char):
    for body, field in [({"comments": f"a{char}b"}, "comments"),
                        ({"comments": "", "answers": ["ok", f"{char}"]}, "answers")]:
        got, message = refused(schemas.Post, body)
        assert got == field and "control character" in message, (char, body)
    assert schemas.control_character(f"x{char}") == char


def test_free_text_keeps_tab_newline_and_any_printable_text():
    text = "line one\n\tindented\r\nline two: あ 🤖 \u00a0 «»"
    assert schemas.validate(schemas.Post, json.dumps({"comments": text, "answers": [text]})
                            .encode()) == {"comments": text, "answers": [text]}
    assert schemas.control_character(text) is None


def test_integral_numbers_are_integers_as_json_schema_says():
    assert schemas.validate(schemas.Demographics, b'{"age": 35.0, "gender": "male"}') == {
        "age": 35, "gender": "male"}
    assert schemas.validate(schemas.answer_struct("rating"),
                            b'{"rating": -2.0, "rt_ms": 1e3, "watched_fraction": 1}') == {
        "rating": -2, "rt_ms": 1000, "watched_fraction": 1.0}


@pytest.mark.parametrize("raw", [b'{"rating": NaN}', b'{"rating": Infinity}', b'{"rating": 1',
                                 b'{"rating": 1} x', b"\xff"])
def test_text_that_is_not_json_is_told_apart(raw):
    with pytest.raises(schemas.BodyNotJson):
        schemas.validate(schemas.answer_struct("rating"), raw)


def check_reply(struct: type[msgspec.Struct], data: Any) -> None:
    """Assert a reply converts strictly into its Struct and carries no undeclared field."""
    msgspec.convert(data, struct, strict=True)
    assert set(data) <= set(struct.__struct_fields__), (struct.__name__, data)


def walk_checked(client: FlaskClient, slug: str, **join: Any) -> int:
    """Walk one participant through a session, checking every reply; return answers given."""
    study = client.get(f"{API}/studies/{slug}")
    check_reply(schemas.StudyInfo, study.get_json())
    r = client.post(f"{API}/studies/{slug}/participants", json=join)
    check_reply(schemas.Joined, r.get_json())
    token = r.get_json()["token"]
    base = f"{API}/participants/{token}"
    for step, body in [("consent", {"agree": True}),
                       ("demographics", {"age": 40, "gender": "other"}),
                       ("instructions", {})]:
        r = client.post(f"{base}/{step}", json=body)
        assert r.status_code == 200, r.get_json()
        check_reply(schemas.ParticipantState, r.get_json())
    r = client.post(f"{base}/trials/0", json={"nonsense": 1})
    check_reply(schemas.Error, r.get_json())
    r = client.post(f"{base}/trials/7", json={})
    check_reply(schemas.Conflict, r.get_json())
    trial = client.get(f"{base}/trials/next").get_json()
    answers = 0
    while trial is not None and not trial.get("done"):
        check_reply(schemas.TrialBody, trial)
        time.sleep(trial["answerable_in_ms"] / 1000)
        choices = trial.get("choices")
        answer = {"chosen": choices[0]} if choices else {"rating": 1}
        if trial.get("catch_expected") is not None:
            key = "chosen" if choices else "rating"
            answer = {key: trial["catch_expected"] if choices else int(trial["catch_expected"])}
        r = client.post(f"{base}/trials/{trial['index']}", json={**answer, "rt_ms": 900})
        assert r.status_code == 201, r.get_json()
        check_reply(schemas.AnswerStored, r.get_json())
        answers += 1
        trial = r.get_json()["next_trial"]
    r = client.post(f"{base}/post", json={"comments": "ok"})
    assert r.status_code == 200, r.get_json()
    check_reply(schemas.Finished, r.get_json())
    check_reply(schemas.ParticipantState, client.get(base).get_json())
    return answers


def test_every_reply_of_a_session_matches_its_declared_struct(
    client, new_study, rating_manifest, small_recognition_manifest
):
    rating = new_study("rating", rating_manifest, catch_trials=1)
    assert walk_checked(client, rating, external_id="P-1") == 7
    recognition = new_study("recognition", small_recognition_manifest, slug="rec")
    assert walk_checked(client, recognition) > 0
    # Element recognition shows the rating clips, each once, with its own page fields.
    elements = new_study("element-recognition", rating_manifest, slug="elements")
    assert walk_checked(client, elements) > 0
