"""Request and reply bodies are declared once as msgspec Structs; the document comes from them."""

from __future__ import annotations

import json
import time
from typing import Any

import msgspec
import pytest
from flask.testing import FlaskClient

from study import schemas
from study.trial_types import TRIAL_EXTRAS, TRIAL_TYPES

API = "/api/v1"


def refused(struct: type[msgspec.Struct], body: Any) -> tuple[str, str]:
    """Return the field and message of the SchemaError a body raises."""
    raw = body if isinstance(body, bytes) else json.dumps(body).encode()
    with pytest.raises(schemas.SchemaError) as caught:
        schemas.validate(struct, raw)
    return caught.value.field, caught.value.message


def test_answer_structs_are_built_from_the_trial_types_declarations():
    for kind, declared in TRIAL_TYPES.items():
        struct = schemas.answer_struct(kind)
        assert struct.__struct_fields__ == (*declared.answer_fields, *TRIAL_EXTRAS)
        component = schemas.answer_component(kind)
        assert sorted(component["required"]) == sorted(declared.required_fields)
        assert component["additionalProperties"] is False
        for name, schema in {**declared.answer_fields, **TRIAL_EXTRAS}.items():
            got = component["properties"][name]
            for key in ("minimum", "maximum", "maxItems", "uniqueItems"):
                assert got.get(key) == schema.get(key), (kind, name, key)
            if "enum" in schema:
                assert sorted(got["enum"]) == sorted(schema["enum"])


def test_document_components_are_the_structs_schemas():
    doc = schemas.openapi_document()
    _refs, generated = msgspec.json.schema_components(
        [*schemas.REQUESTS, *schemas.REPLIES], ref_template="#/components/schemas/{name}")
    components = doc["components"]["schemas"]
    assert set(components) == set(generated)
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
    answer = doc["paths"]["/api/v1/participants/{token}/trials/{index}"]["post"]
    assert len(answer["requestBody"]["content"]["application/json"]["schema"]["oneOf"]) == len(
        TRIAL_TYPES)


@pytest.mark.parametrize(("struct", "body", "field", "words"), [
    (schemas.Join, {"external_id": ""}, "external_id", "at least 1 characters"),
    (schemas.Join, {"external_id": "a b"}, "external_id", "not allowed"),
    (schemas.Join, {"simulated": "yes"}, "simulated", "of type boolean"),
    (schemas.Join, {"bad": 1}, "bad", "valid: external_id, study_id, session_id, simulated"),
    (schemas.Consent, {"agree": False}, "agree", "must be True"),
    (schemas.Consent, {}, "agree", "agree is required"),
    (schemas.Demographics, {"age": 17, "gender": "male"}, "age", "at least 18"),
    (schemas.Demographics, {"age": 30.0, "gender": "male"}, "age", "of type integer"),
    (schemas.Demographics, {"age": 30, "gender": "femal"}, "gender",
     "one of: female, male, non-binary"),
    (schemas.Instructions, {"x": 1}, "x", "valid: none (send {})"),
    (schemas.Post, {"comments": "x" * (schemas.MAX_TEXT + 1)}, "comments", "at most 5000"),
    (schemas.Post, {"comments": "", "answers": ["a"] * 11}, "answers", "at most 10 items"),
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
        ({"rating": 4}, "rating"), ({"rating": 2.0}, "rating"), ({"rating": True}, "rating"),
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
