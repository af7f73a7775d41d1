"""API v1 on SQLite and PostgreSQL: whole bot sessions and every failure case."""

from __future__ import annotations

import random
import time
from collections.abc import Mapping
from datetime import timedelta
from typing import Any

from flask.testing import FlaskClient
from sqlalchemy import func, select, update

from analysis.bots import Walker, flask_transport, run
from study.db import session_factory
from study.design import PROPERTIES, trial_list
from study.models import Participant, Response, Study, utcnow
from study.stimuli import public_id

API = "/api/v1"


def join(client: FlaskClient, slug: str, **body: Any) -> dict[str, Any]:
    """Join a study and return the reply body (`headers` go with the request)."""
    headers = body.pop("headers", None) or {}
    r = client.post(f"{API}/studies/{slug}/participants", json=body, headers=headers)
    assert r.status_code in (200, 201), r.get_json()
    return r.get_json()


def row_of(url: str, token: str) -> int:
    """Return the design row a participant holds (the API never says it)."""
    with session_factory(url)() as s:
        return s.scalars(select(Participant.row).where(Participant.token == token)).one()


class Made:
    """A participant's answers made up from a seed (a Walker's Answers); keeps each trial."""

    def __init__(self, seed: int = 0) -> None:
        self.rng = random.Random(seed)
        self.trials: dict[int, dict[str, Any]] = {}

    def demographics(self) -> dict[str, Any]:
        return {"age": 30, "gender": "female"}

    def answer(self, trial: Mapping[str, Any]) -> dict[str, Any]:
        self.trials[int(trial["index"])] = dict(trial)
        return answer_for(dict(trial), self.rng)

    def post(self) -> dict[str, Any]:
        return {"comments": "fine", "answers": ["a", "b"]}


def walked(client: FlaskClient, slug: str, until: str, answers: Made | None = None,
           bot_credential: str | None = None, **body: Any) -> Walker:
    """Walk one participant (analysis.bots) to `until`; a join body is sent by hand first."""
    token = join(client, slug, **body)["token"] if body else ""
    walker = Walker(slug, answers or Made(), simulated=bot_credential is not None,
                    bot_credential=bot_credential, token=token)
    run(walker, flask_transport(client), until=until)
    assert not walker.refusals and not walker.interrupted, walker.refusals
    return walker


def start(client: FlaskClient, slug: str, **body: Any) -> str:
    """Join, consent, give demographics and read the instructions; return the token."""
    walker = walked(client, slug, "ready", **body)
    assert walker.state == "trials", walker.state
    return walker.token


def answer_trials(client: FlaskClient, token: str, count: int) -> Walker:
    """Answer the next `count` trials as a page does (analysis.bots), stopping before post."""
    walker = Walker("", Made(), simulated=False, token=token, max_answers=count)
    run(walker, flask_transport(client))
    assert not walker.refusals and len(walker.acked) == count, walker.refusals
    return walker


def ready(client: FlaskClient, token: str) -> dict[str, Any]:
    """Fetch the next trial and wait until the server accepts its answer, as a page does."""
    trial = client.get(f"{API}/participants/{token}/trials/next").get_json()
    time.sleep(trial.get("answerable_in_ms", 0) / 1000)
    return trial


def answer_next(client: FlaskClient, token: str, body: dict[str, Any]) -> Any:
    """Serve the next trial, wait for its clip and send an answer; return the reply."""
    trial = ready(client, token)
    return client.post(f"{API}/participants/{token}/trials/{trial['index']}", json=body)


def answer_for(trial: dict[str, Any], rng: random.Random) -> dict[str, Any]:
    """Make up a valid answer with trial metrics."""
    body: dict[str, Any] = {
        "rt_ms": rng.randint(200, 5000),
        "watched_fraction": 1.0,
        "replays": rng.randint(0, 2),
        "playback_errors": 0,
    }
    if trial["kind"] == "rating":
        body["rating"] = rng.randint(-3, 3)
    else:
        body["chosen"] = rng.choice(trial["choices"])
        if trial["plausible"]:
            body["plausible"] = sorted(rng.sample(trial["choices"], 2))
    return body


def walk(client: FlaskClient, slug: str, seed: int = 0, bot_credential: str | None = None,
         **join_body: Any) -> tuple[str, list]:
    """Walk one participant through a whole session; return token and (trial, answer) pairs."""
    made = Made(seed)
    walker = walked(client, slug, "done", made, bot_credential, **join_body)
    assert walker.finished
    return walker.token, [(made.trials[i], walker.acked[i]) for i in sorted(walker.acked)]


def stored(url: str) -> tuple[int, int, list[tuple]]:
    """Snapshot what the database holds: participants, responses and their states."""
    with session_factory(url)() as s:
        people = s.scalar(select(func.count()).select_from(Participant))
        answers = s.scalar(select(func.count()).select_from(Response))
        states = [
            (p.state, p.age, p.gender, p.comments, p.consented_at is None)
            for p in s.scalars(select(Participant).order_by(Participant.id))
        ]
    return int(people or 0), int(answers or 0), states


def test_rating_bot_session_stores_every_answer(client, db_url, new_study, rating_manifest):
    slug = new_study("rating", rating_manifest)
    token, given = walk(client, slug, seed=1, external_id="PID-1", study_id="S1", session_id="X1")
    assert len(given) == 6
    state = client.get(f"{API}/participants/{token}").get_json()
    assert state["state"] == "done" and state["next_index"] == 6 and state["completion_code"]
    with session_factory(db_url)() as s:
        p = s.scalars(select(Participant)).one()
        assert (p.external_id, p.recruiter_study_id, p.recruiter_session_id) == (
            "PID-1",
            "S1",
            "X1",
        )
        assert (p.age, p.gender, p.comments, p.post_answers) == (30, "female", "fine", ["a", "b"])
        expected = trial_list("rating", p.study.clips, p.row, key=p.study.stimulus_key)
        assert [r.trial_index for r in p.responses] == list(range(6))
        for r, t, (served, body) in zip(p.responses, expected, given, strict=True):
            assert (r.clip_id, r.shown_property, r.element, r.repetitions) == (
                t.clip_id,
                t.property,
                t.element,
                t.repetitions,
            )
            assert served["clip_id"] == public_id(p.study.stimulus_key, t.clip_id)
            assert served["property"] == t.property
            assert (r.rating, r.rt_ms, r.replays, r.watched_fraction) == (
                body["rating"],
                body["rt_ms"],
                body["replays"],
                1.0,
            )
            assert r.chosen is None and r.served_at is not None and r.answered_at >= r.served_at
        assert p.trials_completed_at is not None and p.finished_at is not None


def test_recognition_bot_sessions_store_every_answer(
    client, db_url, new_study, recognition_manifest
):
    slug = new_study("recognition", recognition_manifest, plausible=True)
    info = client.get(f"{API}/studies/{slug}").get_json()
    assert info == {
        "slug": slug,
        "kind": "recognition",
        "title": info["title"],
        "state": "open",
        "trial_count": 40,
        "rows": 40,
    }
    runs = [walk(client, slug, seed=i) for i in range(3)]
    with session_factory(db_url)() as s:
        people = list(s.scalars(select(Participant).order_by(Participant.id)))
        assert [p.row for p in people] == [0, 1, 2]
        for p, (_token, given) in zip(people, runs, strict=True):
            expected = trial_list("recognition", p.study.clips, p.row,
                                  key=p.study.stimulus_key)
            assert len(p.responses) == 40
            for r, t, (served, body) in zip(p.responses, expected, given, strict=True):
                assert (r.clip_id, r.shown_property, r.time_ratio) == (
                    t.clip_id,
                    t.property,
                    t.time_ratio,
                )
                assert served["choices"] == list(PROPERTIES) and "property" not in served
                assert (r.chosen, r.plausible, r.rt_ms) == (
                    body["chosen"],
                    body["plausible"],
                    body["rt_ms"],
                )
                assert r.rating is None


def test_rejoin_by_external_id_keeps_token_and_row(client, db_url, new_study, rating_manifest):
    slug = new_study("rating", rating_manifest)
    r1 = client.post(f"{API}/studies/{slug}/participants", json={"external_id": "P-42"})
    other = join(client, slug)
    # The stored token is the proof a returning participant sends (tests/study/test_identity).
    r2 = client.post(f"{API}/studies/{slug}/participants",
                     json={"external_id": "P-42", "token": r1.get_json()["token"]})
    assert (r1.status_code, r2.status_code) == (201, 200)
    assert r1.get_json() == r2.get_json() and "row" not in r1.get_json()
    assert row_of(db_url, other["token"]) != row_of(db_url, r1.get_json()["token"])
    assert stored(db_url)[0] == 2


def test_resume_at_first_unanswered_trial(client, new_study, rating_manifest):
    slug = new_study("rating", rating_manifest)
    token = start(client, slug)
    first = ready(client, token)
    client.post(f"{API}/participants/{token}/trials/0", json={"rating": 2})
    # A reload (same token) resumes at trial 1, not at 0.
    again = client.get(f"{API}/participants/{token}/trials/next").get_json()
    assert (first["index"], again["index"]) == (0, 1)
    assert client.get(f"{API}/participants/{token}").get_json()["next_index"] == 1


def test_identical_replay_is_idempotent(client, db_url, new_study, rating_manifest):
    slug = new_study("rating", rating_manifest)
    token = start(client, slug)
    url = f"{API}/participants/{token}/trials/0"
    ready(client, token)
    assert client.post(url, json={"rating": 1, "rt_ms": 900}).status_code == 201
    assert client.post(url, json={"rating": 1, "rt_ms": 900}).status_code == 200
    assert stored(db_url)[1] == 1


def test_least_filled_row_and_expired_lease_returns_row(client, db_url, new_study, rating_manifest):
    slug = new_study("rating", rating_manifest, lease_minutes=5)
    rows = [row_of(db_url, join(client, slug)["token"]) for _ in range(7)]
    assert rows == [0, 1, 2, 3, 4, 5, 0]  # 3 properties -> Williams 6 rows
    with session_factory(db_url)() as s, s.begin():
        # The participant in row 3 walked away an hour ago.
        s.execute(
            update(Participant)
            .where(Participant.row == 3)
            .values(lease_expires_at=utcnow() - timedelta(hours=1))
        )
    assert row_of(db_url, join(client, slug)["token"]) == 3
    assert row_of(db_url, join(client, slug)["token"]) == 1


def test_errors_store_nothing(client, db_url, new_study, rating_manifest):
    slug = new_study("rating", rating_manifest)
    token = start(client, slug)
    assert answer_next(client, token, {"rating": 0}).status_code == 201
    ready(client, token)  # trial 1 is served and its clip over: only the body is at fault
    before = stored(db_url)
    base = f"{API}/participants/{token}"
    cases: list[tuple[str, Any, int, dict[str, Any]]] = [
        ("trials/0", {"rating": 3}, 409, {"expected_index": 1}),
        ("trials/5", {"rating": 3}, 409, {"expected_index": 1}),
        ("trials/1", {"rating": 4}, 422, {"field": "rating"}),
        ("trials/1", {"rating": -4}, 422, {"field": "rating"}),
        ("trials/1", {"rating": 1.5}, 422, {"field": "rating"}),
        ("trials/1", {"rating": True}, 422, {"field": "rating"}),
        ("trials/1", {"rating": "2"}, 422, {"field": "rating"}),
        ("trials/1", {}, 422, {"field": "rating"}),
        ("trials/1", {"rating": 1, "chosen": "hot"}, 422, {"field": "chosen"}),
        ("trials/1", {"rating": 1, "watched_fraction": 1.5}, 422, {"field": "watched_fraction"}),
        ("trials/1", {"rating": 1, "rt_ms": -1}, 422, {"field": "rt_ms"}),
        ("trials/1", [1], 422, {"field": ""}),
        ("trials/-1", {"rating": 1}, 422, {"field": "index"}),
        ("trials/x", {"rating": 1}, 422, {"field": "index"}),
        ("demographics", {"age": 31, "gender": "female"}, 409, {}),
        ("demographics", {"age": 12, "gender": "female"}, 422, {"field": "age"}),
        ("demographics", {"age": 30, "gender": "femal"}, 422, {"field": "gender"}),
        ("consent", {"agree": False}, 422, {"field": "agree"}),
        ("post", {"comments": "too early"}, 409, {}),
        ("post", {"comments": "x" * 5001}, 422, {"field": "comments"}),
    ]
    for path, body, status, extra in cases:
        r = client.post(f"{base}/{path}", json=body)
        assert r.status_code == status, (path, body, r.get_json())
        data = r.get_json()
        assert isinstance(data["error"], str) and data["error"]
        for key, value in extra.items():
            assert data[key] == value, (path, body, data)
    assert stored(db_url) == before


def test_answers_past_the_last_trial_are_refused_naming_the_step(
    client, db_url, new_study, rating_manifest
):
    slug = new_study("rating", rating_manifest)
    token = start(client, slug)
    base = f"{API}/participants/{token}"
    acked = answer_trials(client, token, 6).acked
    before = stored(db_url)
    for index in (6, 7, 0):
        r = client.post(f"{base}/trials/{index}", json={"rating": -2})
        assert r.status_code == 409, (index, r.get_json())
        assert r.get_json()["state"] == "post" and r.get_json()["error"]
    r = client.post(f"{base}/trials/6", json={"rating": -2})
    assert "all 6 trials are answered" in r.get_json()["error"]
    assert client.post(f"{base}/trials/5", json=acked[5]).status_code == 200  # replay
    assert stored(db_url) == before
    assert client.post(f"{base}/post", json={"comments": ""}).status_code == 200
    r = client.post(f"{base}/trials/6", json={"rating": 0})
    assert (r.status_code, r.get_json()["state"]) == (409, "done")
    assert stored(db_url)[1] == 6


def test_completion_url_carries_the_participants_code(client, new_study, rating_manifest):
    slug = new_study("rating", rating_manifest, completion_url="https://r.example/done?cc={code}")
    token = start(client, slug)
    base = f"{API}/participants/{token}"
    assert client.get(base).get_json()["completion_url"] is None  # not before the end
    answer_trials(client, token, 6)
    done = client.post(f"{base}/post", json={"comments": ""}).get_json()
    assert done["completion_url"] == f"https://r.example/done?cc={done['completion_code']}"
    assert client.get(base).get_json()["completion_url"] == done["completion_url"]


def test_transport_errors_are_json_and_store_nothing(client, db_url, new_study, rating_manifest):
    slug = new_study("rating", rating_manifest)
    token = start(client, slug)
    before = stored(db_url)
    url = f"{API}/participants/{token}/trials/0"
    r = client.post(url, data="rating=1", content_type="application/x-www-form-urlencoded")
    assert r.status_code == 415 and "json" in r.get_json()["error"]
    r = client.post(url, data='{"rating": 1', content_type="application/json")
    assert r.status_code == 400 and r.get_json()["error"]
    r = client.post(url, data='{"rating": NaN}', content_type="application/json")
    assert r.status_code == 400
    big = '{"rating": 1, "pad": "' + "x" * 20000 + '"}'
    r = client.post(url, data=big, content_type="application/json")
    # The wording is the app's (study/__init__.py); it must say the body is too big.
    assert r.status_code == 413 and "too" in r.get_json()["error"]
    r = client.post(f"{API}/participants/nope/trials/0", json={"rating": 1})
    assert r.status_code == 404 and r.get_json()["error"] == "unknown participant token"
    assert client.get(f"{API}/participants/nope").status_code == 404
    assert client.post(f"{API}/studies/nope/participants", json={}).status_code == 404
    assert (
        client.post(f"{API}/studies/{slug}/participants", json={"external_id": ""}).status_code
        == 422
    )
    assert (
        client.post(f"{API}/studies/{slug}/participants", json={"bad": 1}).get_json()["field"]
        == "bad"
    )
    assert stored(db_url) == before


def test_steps_out_of_order_are_refused(client, db_url, new_study, rating_manifest):
    slug = new_study("rating", rating_manifest)
    token = join(client, slug)["token"]
    base = f"{API}/participants/{token}"
    assert client.get(f"{base}/trials/next").status_code == 409
    assert client.post(f"{base}/trials/0", json={"rating": 1}).get_json()["expected_index"] == 0
    assert (
        client.post(f"{base}/demographics", json={"age": 30, "gender": "male"}).status_code == 409
    )
    assert stored(db_url)[1] == 0
    assert client.get(base).get_json()["state"] == "consent"


def test_recognition_value_checks(client, db_url, new_study, small_recognition_manifest):
    slug = new_study("recognition", small_recognition_manifest, plausible=False)
    token = start(client, slug)
    url = f"{API}/participants/{token}/trials/0"
    # All eight properties are offered although this study shows only heavy and light.
    assert ready(client, token)["choices"] == list(PROPERTIES)
    before = stored(db_url)
    for body, field in [
        ({"chosen": "HEAVY"}, "chosen"),
        ({"chosen": "hevy"}, "chosen"),
        ({"chosen": ""}, "chosen"),
        ({"chosen": "heavy", "plausible": ["light"]}, "plausible"),  # study does not ask for it
        ({"rating": 2}, "rating"),
    ]:
        r = client.post(url, json=body)
        assert (r.status_code, r.get_json()["field"]) == (422, field), body
    assert stored(db_url) == before
    assert client.post(url, json={"chosen": "hot"}).status_code == 201  # a distractor
    assert client.post(url, json={"chosen": "light"}).get_json()["expected_index"] == 1


def test_closed_study_refuses_new_but_lets_returning_finish(
    client, db_url, new_study, rating_manifest
):
    slug = new_study("rating", rating_manifest)
    token = start(client, slug, external_id="back")
    with session_factory(db_url)() as s, s.begin():
        s.execute(update(Study).values(state="closed"))
    r = client.post(f"{API}/studies/{slug}/participants", json={})
    assert r.status_code == 403 and "not open" in r.get_json()["error"]
    # The join refuses before any lookup, but the participant's own token goes on.
    r = client.post(f"{API}/studies/{slug}/participants", json={"external_id": "back"})
    assert r.status_code == 403 and "token" not in r.get_json()
    assert answer_next(client, token, {"rating": 1}).status_code == 201
    assert stored(db_url)[0] == 1


def test_join_is_rate_limited(db_url, app_for, new_study, rating_manifest):
    slug = new_study("rating", rating_manifest)
    client = app_for(db_url, JOIN_RATE_LIMIT="3 per minute").test_client()
    codes = [
        client.post(f"{API}/studies/{slug}/participants", json={}).status_code for _ in range(5)
    ]
    assert codes == [201, 201, 201, 429, 429]
    r = client.post(f"{API}/studies/{slug}/participants", json={})
    assert r.get_json()["error"].startswith("too many requests")
    assert stored(db_url)[0] == 3


def test_clip_serving_with_range_and_cache(client, new_study, rating_manifest):
    slug = new_study("rating", rating_manifest)
    token = start(client, slug)
    trial = client.get(f"{API}/participants/{token}/trials/next").get_json()
    assert trial["clip_url"] == f"/clips/{slug}/{trial['clip_id']}"
    full = client.get(trial["clip_url"])
    assert full.status_code == 200 and full.mimetype == "video/mp4"
    assert "max-age=3600" in full.headers["Cache-Control"] and full.headers.get("ETag")
    part = client.get(trial["clip_url"], headers={"Range": "bytes=0-99"})
    assert part.status_code == 206 and part.data == full.data[:100]
    assert part.headers["Content-Range"].startswith("bytes 0-99/")
    assert client.get(f"/clips/{slug}/../manifest.json").status_code == 404
    assert client.get(f"/clips/{slug}/no-such-clip").status_code == 404


def test_security_headers_everywhere(client, new_study, rating_manifest):
    slug = new_study("rating", rating_manifest)
    for path in ["/healthz", f"/s/{slug}", f"{API}/openapi.json", "/dashboard/login", "/nowhere"]:
        r = client.get(path)
        csp = r.headers["Content-Security-Policy"]
        assert "default-src 'self'" in csp and "script-src 'self'" in csp, path
        assert r.headers["X-Content-Type-Options"] == "nosniff"
        assert r.headers["Referrer-Policy"] == "no-referrer"
        assert r.headers["X-Frame-Options"] == "DENY"


def test_tokens_are_128_bit_and_unique(client, new_study, rating_manifest):
    slug = new_study("rating", rating_manifest)
    tokens = {join(client, slug)["token"] for _ in range(20)}
    assert len(tokens) == 20 and all(len(t) == 22 for t in tokens)  # 16 bytes, base64url


def test_openapi_describes_every_participant_endpoint(client, new_study, rating_manifest):
    doc = client.get(f"{API}/openapi.json").get_json()
    assert doc["openapi"].startswith("3.1")
    ops = {(path, method) for path, item in doc["paths"].items() for method in item}
    # The answer's body depends on the study's kind: a study's own document describes it.
    slug = new_study("rating", rating_manifest)
    own = client.get(f"{API}/studies/{slug}/openapi.json").get_json()
    answer = ("/api/v1/participants/{token}/trials/{index}", "post")
    assert answer not in ops and answer[1] in own["paths"][answer[0]]
    ops.add(answer)
    assert ops == {
        ("/api/v1/studies/{slug}", "get"),
        ("/api/v1/studies/{slug}/participants", "post"),
        ("/api/v1/participants/{token}", "get"),
        ("/api/v1/participants/{token}/consent", "post"),
        ("/api/v1/participants/{token}/demographics", "post"),
        ("/api/v1/participants/{token}/instructions", "post"),
        ("/api/v1/participants/{token}/trials/next", "get"),
        ("/api/v1/participants/{token}/trials/{index}", "post"),
        ("/api/v1/participants/{token}/post", "post"),
    }
    schemas = doc["components"]["schemas"]
    for name in ["Join", "Consent", "Demographics", "Instructions", "RatingAnswer",
                 "RecognitionAnswer", "Post"]:
        assert schemas[name]["additionalProperties"] is False, name
    assert schemas["RatingAnswer"]["properties"]["rating"] == {
        "type": "integer",
        "minimum": -3,
        "maximum": 3,
    }
    # The eight properties, and whatever group names the type may offer besides.
    assert set(PROPERTIES) <= set(schemas["RecognitionAnswer"]["properties"]["chosen"]["enum"])
    for path, item in doc["paths"].items():
        for method, op in item.items():
            if method == "post":
                assert op["requestBody"]["required"] is True, path
            assert {"400", "404"} <= set(op["responses"]), path


def test_participants_created_by_bots_are_flagged(client, db_url, new_study, rating_manifest):
    from study.participant.credentials import HEADER, issue_for

    slug = new_study("rating", rating_manifest)
    secret = issue_for(db_url, slug, "tests")
    bot = client.post(f"{API}/studies/{slug}/participants", json={},
                      headers={HEADER: secret}).get_json()["token"]
    person = join(client, slug, external_id="PID-7")["token"]
    before = stored(db_url)
    r = client.post(f"{API}/studies/{slug}/participants", json={"simulated": "yes"})
    assert (r.status_code, r.get_json()["field"]) == (422, "simulated")
    assert stored(db_url) == before
    # A returning participant keeps the flag they joined with.
    r = client.post(f"{API}/studies/{slug}/participants", headers={HEADER: secret},
                    json={"external_id": "PID-7", "token": person})
    assert r.get_json()["token"] == person
    with session_factory(db_url)() as s:
        flags = {p.token: p.simulated for p in s.scalars(select(Participant))}
    assert flags == {bot: True, person: False}


def _long_clips(tmp_path, clip_source, seconds: float):
    """Write a rating manifest whose clips last `seconds`."""
    from .manifests import entry, rating_entries, write_manifest

    def make(clip_id, kind, **fields):
        return entry(clip_id, kind, duration_s=seconds, **fields)

    clips = rating_entries([("hot", "fan", 1), ("hot", "fan", 2)], make)
    return write_manifest(tmp_path / "long", "rating", clips, clip_source)


def _backdate_serving(url: str, token: str, seconds: float) -> None:
    """Pretend the participant's current trial was served `seconds` ago."""
    with session_factory(url)() as s, s.begin():
        s.execute(
            update(Participant).where(Participant.token == token)
            .values(served_at=utcnow() - timedelta(seconds=seconds))
        )


def test_an_answer_before_the_clip_could_end_is_refused(
    client, db_url, new_study, tmp_path, clip_source
):
    from study.participant.service import VIEWING_TOLERANCE_S

    slug = new_study("rating", _long_clips(tmp_path, clip_source, 30.0))
    token = start(client, slug)
    url = f"{API}/participants/{token}/trials/0"
    before = stored(db_url)
    # Never served: refused the same way, with the whole clip still to wait. The body is
    # valid; what refuses it is the trial's state, hence a conflict (409), not a 422.
    r = client.post(url, json={"rating": 2})
    assert (r.status_code, r.get_json()["field"]) == (409, "timing")
    assert r.get_json()["retry_after_ms"] == int((30.0 - VIEWING_TOLERANCE_S) * 1000)
    assert "not served" in r.get_json()["error"]
    trial = client.get(f"{API}/participants/{token}/trials/next").get_json()
    assert trial["duration_s"] == 30.0
    assert 0 < trial["answerable_in_ms"] <= int((30.0 - VIEWING_TOLERANCE_S) * 1000)
    r = client.post(url, json={"rating": 2, "rt_ms": 10})
    body = r.get_json()
    assert (r.status_code, body["field"]) == (409, "timing"), body
    assert 0 < body["retry_after_ms"] <= trial["answerable_in_ms"]
    assert stored(db_url) == before
    # Most of the clip has played: the wait shrinks but the answer is still early.
    _backdate_serving(db_url, token, 20.0)
    again = client.get(f"{API}/participants/{token}/trials/next").get_json()
    assert again["index"] == 0 and 0 < again["answerable_in_ms"] <= 10_000
    assert client.post(url, json={"rating": 2}).status_code == 409
    assert stored(db_url) == before
    # Once the clip could have ended, the same answer is stored.
    _backdate_serving(db_url, token, 30.0 - VIEWING_TOLERANCE_S)
    assert client.get(f"{API}/participants/{token}/trials/next").get_json()[
        "answerable_in_ms"] == 0
    assert client.post(url, json={"rating": 2}).status_code == 201
    # A page that reports a playback error may answer at once.
    client.get(f"{API}/participants/{token}/trials/next")
    r = client.post(f"{API}/participants/{token}/trials/1",
                    json={"rating": -1, "playback_errors": 1, "watched_fraction": 0.0})
    assert r.status_code == 201, r.get_json()
    with session_factory(db_url)() as s:
        rows = [(r.trial_index, r.rating, r.playback_errors)
                for r in s.scalars(select(Response).order_by(Response.trial_index))]
    assert rows == [(0, 2, 0), (1, -1, 1)]


def test_waiting_answerable_in_ms_is_enough(client, db_url, new_study, rating_manifest):
    from study.participant.service import VIEWING_TOLERANCE_S

    from .manifests import CLIP_S

    slug = new_study("rating", rating_manifest)
    token = start(client, slug)
    trial = client.get(f"{API}/participants/{token}/trials/next").get_json()
    assert trial["duration_s"] == CLIP_S
    assert trial["answerable_in_ms"] <= round((CLIP_S - VIEWING_TOLERANCE_S) * 1000)
    time.sleep(trial["answerable_in_ms"] / 1000)
    r = client.post(f"{API}/participants/{token}/trials/0", json={"rating": 0})
    assert r.status_code == 201, r.get_json()


def test_export_marks_simulated_participants_and_answers(client, db_url, new_study,
                                                         rating_manifest):
    from study.export import CODEBOOK, export_frames
    from study.participant.credentials import issue_for

    slug = new_study("rating", rating_manifest)
    walk(client, slug, seed=3, bot_credential=issue_for(db_url, slug, "tests"))
    walk(client, slug, seed=4)
    frames = export_frames(db_url, slug)
    people = frames["participants"]
    assert list(people["simulated"]) == [1, 0]
    by_person = dict(zip(people["participant"], people["simulated"], strict=True))
    ratings = frames["ratings"]
    assert len(ratings) == 12
    assert all(ratings["simulated"] == ratings["participant"].map(by_person))
    assert ratings["catch_expected"].isna().all()
    documented = {(f, c) for f, c, _t, _d in CODEBOOK}
    for name in ("ratings", "recognition", "participants"):
        assert (f"{name}.csv", "simulated") in documented
    assert frames["study"]["kind"] == "propcomm.study-export"


def test_a_clip_cdn_is_addressed_by_public_names(db_url, app_for, new_study, rating_manifest):
    slug = new_study("rating", rating_manifest)
    client = app_for(db_url, CLIP_URL_PREFIX="https://cdn.example.org/set/").test_client()
    token = start(client, slug)
    trial = client.get(f"{API}/participants/{token}/trials/next").get_json()
    assert trial["clip_url"] == f"https://cdn.example.org/set/{trial['clip_id']}.mp4"
    assert trial["next_clip_url"].startswith("https://cdn.example.org/set/s")


def test_catch_trials_are_served_with_their_instruction_and_exported(
    client, db_url, new_study, rating_manifest
):
    from study.export import export_frames

    slug = new_study("rating", rating_manifest, catch_trials=2)
    token = start(client, slug)
    assert client.get(f"{API}/participants/{token}").get_json()["trial_count"] == 8
    catches = []
    while True:
        trial = ready(client, token)
        if trial.get("done"):
            break
        if "catch_instruction" in trial:
            # The instruction names the answer to give, and the body says it for bots.
            assert f"{int(trial['catch_expected']):+d}" in trial["catch_instruction"]
            catches.append(trial["index"])
        # Follow the first instruction, not the second: the export keeps both answers.
        rating = int(trial["catch_expected"]) if catches == [trial["index"]] else 0
        r = client.post(f"{API}/participants/{token}/trials/{trial['index']}",
                        json={"rating": rating})
        assert r.status_code == 201
    assert len(catches) == 2 and 0 not in catches and 7 not in catches
    ratings = export_frames(db_url, slug)["ratings"]
    assert len(ratings) == 8
    marked = ratings[ratings["catch_expected"].notna()]
    assert sorted(marked["trial_index"]) == catches
    followed = marked[marked["trial_index"] == catches[0]].iloc[0]
    assert int(followed["catch_expected"]) == followed["rating"]
    assert export_frames(db_url, slug)["study"]["catch_trials"] == 2


def test_too_many_catch_trials_are_refused_by_name(db_url, make_study, rating_manifest):
    import pytest

    from study.studies import StudyError

    with pytest.raises(StudyError, match="catch_trials"):
        make_study(db_url, "rating", rating_manifest, catch_trials=6)
    assert stored(db_url)[0] == 0


def test_one_progress_index_walks_every_step_instructions_included(
    client, db_url, new_study, rating_manifest
):
    slug = new_study("rating", rating_manifest)
    token = join(client, slug)["token"]
    base = f"{API}/participants/{token}"

    def progress() -> tuple[int, str]:
        with session_factory(db_url)() as s:
            p = s.scalars(select(Participant).where(Participant.token == token)).one()
            return p.progress, p.state

    assert progress() == (0, "consent")
    r = client.post(f"{base}/instructions", json={})
    assert (r.status_code, r.get_json()["state"]) == (409, "consent")
    client.post(f"{base}/consent", json={"agree": True})
    client.post(f"{base}/demographics", json={"age": 30, "gender": "male"})
    assert progress() == (2, "instructions")
    # The instructions step lives on the server: no trial before it, a reload stays there.
    assert client.get(f"{base}/trials/next").status_code == 409
    assert client.get(base).get_json()["state"] == "instructions"
    r = client.post(f"{base}/instructions", json={"x": 1})
    assert (r.status_code, r.get_json()["field"]) == (422, "x")
    assert "valid: none" in r.get_json()["error"]
    assert progress() == (2, "instructions")
    assert client.post(f"{base}/instructions", json={}).get_json()["state"] == "trials"
    assert client.post(f"{base}/instructions", json={}).status_code == 200  # a repeat: no-op
    assert progress() == (3, "trials")
    for index in range(6):
        assert answer_next(client, token, {"rating": 0}).status_code == 201
        assert progress()[0] == 4 + index
    assert progress() == (9, "post")
    client.post(f"{base}/post", json={"comments": ""})
    assert progress() == (10, "done")
    assert client.post(f"{base}/instructions", json={}).get_json()["state"] == "done"


def test_service_steps_raise_domain_errors_without_http(db_url, new_study, rating_manifest):
    import pytest

    from study.db import write_engine
    from study.errors import NotFound, OutOfOrder
    from study.participant import assignment, service, store

    slug = new_study("rating", rating_manifest)
    with write_engine(db_url).begin() as connection:
        joined = assignment.join_row(connection, slug, None)
        db = store.Db.of(connection)
        person = store.read(db, joined.token)
        with pytest.raises(OutOfOrder, match="consent comes before demographics"):
            service.give_demographics(db, person, 30, "male")
        service.give_consent(db, person)
        assert person.state == "demographics"
        assert store.read(db, joined.token).state == "demographics"
        with pytest.raises(NotFound):
            store.read(db, "no-such-token")
        with pytest.raises(NotFound, match="no study"):
            assignment.join_row(connection, "no-such-study", None)


def test_the_answer_reply_carries_the_next_trial_served_at_once(
    client, db_url, new_study, tmp_path, clip_source
):
    from study.participant.service import VIEWING_TOLERANCE_S

    slug = new_study("rating", _long_clips(tmp_path, clip_source, 30.0))
    token = start(client, slug)
    base = f"{API}/participants/{token}"
    first = client.get(f"{base}/trials/next").get_json()
    _backdate_serving(db_url, token, 30.0)
    r = client.post(f"{base}/trials/0", json={"rating": 2})
    assert r.status_code == 201, r.get_json()
    handed = r.get_json()["next_trial"]
    # The same body GET trials/next gives, for trial 1, already served: its whole clip
    # is still to be watched, and an answer now is early.
    assert handed["index"] == 1 and handed["clip_id"] != first["clip_id"]
    assert 0 < handed["answerable_in_ms"] <= int((30.0 - VIEWING_TOLERANCE_S) * 1000)
    resumed = client.get(f"{base}/trials/next").get_json()
    assert {k: v for k, v in resumed.items() if k != "answerable_in_ms"} == {
        k: v for k, v in handed.items() if k != "answerable_in_ms"}
    assert 0 < resumed["answerable_in_ms"] <= handed["answerable_in_ms"]
    with session_factory(db_url)() as s:
        person = s.scalars(select(Participant).where(Participant.token == token)).one()
        assert person.served_index == 1 and person.served_at is not None
        served = person.served_at
    early = client.post(f"{base}/trials/1", json={"rating": 1})
    assert (early.status_code, early.get_json()["field"]) == (409, "timing")
    # An identical replay of trial 0 hands out the same next trial, not a fresh stamp.
    again = client.post(f"{base}/trials/0", json={"rating": 2})
    assert again.status_code == 200 and again.get_json()["next_trial"]["index"] == 1
    with session_factory(db_url)() as s:
        person = s.scalars(select(Participant).where(Participant.token == token)).one()
        assert person.served_at == served
    # After the last trial there is no next one; the state names the post-study step.
    _backdate_serving(db_url, token, 30.0)
    last = client.post(f"{base}/trials/1", json={"rating": 1})
    assert last.status_code == 201, last.get_json()
    assert last.get_json()["next_trial"] is None and last.get_json()["state"] == "post"
    assert stored(db_url)[1] == 2


def test_a_walker_makes_one_request_per_trial(client, new_study, rating_manifest):
    from analysis.bots import Walker, flask_transport, run

    class Same:
        def demographics(self):
            return {"age": 40, "gender": "male"}

        def answer(self, trial):
            return {"rating": 1}

        def post(self):
            return {"comments": ""}

    slug = new_study("rating", rating_manifest)
    walker = run(Walker(slug, Same(), simulated=False), flask_transport(client))
    assert walker.finished and not walker.refusals, walker.refusals
    assert len(walker.acked) == walker.trial_count == 6
    # Only the first trial is fetched with GET trials/next; each answer brings the next.
    assert len(walker.timings["next"]) == 1
    assert len(walker.timings["answer"]) == 6
