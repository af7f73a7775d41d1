"""Issue 6 bad-input list: foreign tokens, replays, oversized and mistyped bodies, CSRF,
path traversal and every experimenter route without login. Nothing may be stored."""

from __future__ import annotations

import re
from typing import Any

import pytest
from flask.testing import FlaskClient
from werkzeug.routing import Rule
from werkzeug.routing.converters import AnyConverter, IntegerConverter

from analysis.bots import study_stimuli
from study.lab.sessions import start as start_lab

#: Routes anyone may call; every other route must refuse a visitor who is not logged in.
PUBLIC_ENDPOINTS = {"static", "healthz", "auth.login", "auth.logout",
                    # Each trial type's page script, served from its folder as static is.
                    "trial_types.script",
                    # A lab session's tablet and display pages, addressed by its key as a
                    # participant's pages are by their token (tests/study/test_lab.py).
                    "lab.state", "lab.tablet", "lab.display", "lab.ended_view"}
PUBLIC_BLUEPRINTS = {"api", "participant", "landing"}


def answer(client: FlaskClient, token: str, index: int | str, **body: Any) -> Any:
    """Submit one rating answer at once (accepted answers go through `platform.answer`)."""
    return client.post(f"/api/v1/participants/{token}/trials/{index}",
                       json=body or {"rating": 2})


def next_index(client: FlaskClient, token: str) -> int:
    """Return where the participant would resume."""
    return int(client.get(f"/api/v1/participants/{token}").get_json()["next_index"])


def csrf_token(client: FlaskClient, path: str = "/dashboard/login") -> str:
    """Return the CSRF token embedded in a page's form."""
    page = client.get(path).get_data(as_text=True)
    found = re.search(r'name="csrf_token"[^>]*value="([^"]+)"', page) or re.search(
        r'value="([^"]+)"[^>]*name="csrf_token"', page)
    assert found, f"no csrf_token field on {path}"
    return found.group(1)


def log_in(client: FlaskClient, email: str, password: str = "correct horse") -> None:
    """Log in through the login form, CSRF token included."""
    reply = client.post("/dashboard/login", data={
        "email": email, "password": password, "csrf_token": csrf_token(client)})
    assert reply.status_code == 302, reply.get_data(as_text=True)


# --- tokens of other participants -------------------------------------------------------

def test_a_token_acts_only_on_its_own_participant(platform: Any) -> None:
    slug = platform.study("rating")
    client = platform.app.test_client()
    alice, bob = platform.join(client, slug), platform.join(client, slug)
    platform.answer(client, alice, 2)
    # Bob is untouched by Alice's answers, and cannot answer "her" next trial as his own.
    assert next_index(client, bob) == 0
    refused = answer(client, bob, 2)
    assert refused.status_code == 409
    assert refused.get_json()["expected_index"] == 0
    assert (next_index(client, alice), next_index(client, bob)) == (2, 0)


def test_a_near_miss_or_deleted_token_is_unknown(platform: Any) -> None:
    slug = platform.study("rating")
    client = platform.app.test_client()
    token = platform.join(client, slug)
    near = token[:-1] + ("A" if token[-1] != "A" else "B")
    before = platform.rows()
    for path in (f"/api/v1/participants/{near}", f"/api/v1/participants/{near}/trials/next",
                 f"/p/{near}"):
        assert client.get(path).status_code == 404, path
    assert answer(client, near, 0).status_code == 404
    assert client.post(f"/api/v1/participants/{near}/post",
                       json={"comments": "x"}).status_code == 404
    assert platform.rows() == before


def test_a_token_from_another_study_does_not_reach_this_study(platform: Any) -> None:
    rating, other = platform.study("rating"), platform.study("rating")
    client = platform.app.test_client()
    theirs = platform.join(client, other, external_id="shared-pid")
    mine = platform.join(client, rating, external_id="shared-pid")
    # The same recruiter id in two studies is two participants with two tokens.
    assert mine != theirs
    platform.answer(client, theirs, 1)
    assert next_index(client, mine) == 0


# --- replayed and out-of-order submissions ----------------------------------------------

def test_a_replayed_answer_is_stored_once_and_a_changed_one_is_refused(platform: Any) -> None:
    slug = platform.study("rating")
    client = platform.app.test_client()
    token = platform.join(client, slug)
    first = platform.answer(client, token, 1).acked[0]
    stored = platform.rows()
    replay = answer(client, token, 0, **first)
    assert replay.status_code == 200
    assert platform.rows() == stored
    changed = answer(client, token, 0, **{**first, "rating": -first["rating"] or 1})
    assert changed.status_code == 409
    assert changed.get_json()["expected_index"] == 1
    assert platform.rows() == stored
    assert next_index(client, token) == 1


@pytest.mark.parametrize("index", ["2", "7", "999999999"])
def test_an_out_of_order_index_names_the_expected_one(platform: Any, index: str) -> None:
    slug = platform.study("rating")
    client = platform.app.test_client()
    token = platform.join(client, slug)
    platform.answer(client, token, 1)
    before = platform.rows()
    refused = answer(client, token, index)
    assert refused.status_code == 409
    assert refused.get_json()["expected_index"] == 1
    assert "1" in refused.get_json()["error"]
    assert platform.rows() == before


@pytest.mark.parametrize("index", ["-1", "1e3", "0x1", "１", "0 ", "1.0"])
def test_a_malformed_index_is_refused_naming_the_index(platform: Any, index: str) -> None:
    slug = platform.study("rating")
    client = platform.app.test_client()
    token = platform.join(client, slug)
    before = platform.rows()
    refused = answer(client, token, index)
    assert refused.status_code in (404, 422)
    if refused.status_code == 422:
        assert refused.get_json()["field"] == "index"
    assert platform.rows() == before


def test_the_post_questions_replay_once_and_refuse_a_change(platform: Any) -> None:
    slug = platform.study("rating")
    client = platform.app.test_client()
    token = platform.join(client, slug)
    early = client.post(f"/api/v1/participants/{token}/post", json={"comments": "too soon"})
    assert early.status_code == 409
    trials = client.get(f"/api/v1/participants/{token}").get_json()["trial_count"]
    platform.answer(client, token, trials)
    first = client.post(f"/api/v1/participants/{token}/post", json={"comments": "fine"})
    again = client.post(f"/api/v1/participants/{token}/post", json={"comments": "fine"})
    assert first.status_code == again.status_code == 200
    assert first.get_json()["completion_code"] == again.get_json()["completion_code"]
    changed = client.post(f"/api/v1/participants/{token}/post", json={"comments": "other"})
    assert changed.status_code == 409


def test_an_answer_past_the_last_trial_is_refused(platform: Any) -> None:
    slug = platform.study("rating")
    client = platform.app.test_client()
    token = platform.join(client, slug)
    trials = client.get(f"/api/v1/participants/{token}").get_json()["trial_count"]
    platform.answer(client, token, trials)
    before = platform.rows()
    assert answer(client, token, trials).status_code == 409
    assert platform.rows() == before


# --- oversized bodies -------------------------------------------------------------------

def _oversized_targets(client: FlaskClient, platform: Any) -> list[str]:
    """Return every participant-API POST path, with a real token and slug in it."""
    slug = platform.study("rating")
    token = platform.join(client, slug)
    base = f"/api/v1/participants/{token}"
    return [f"/api/v1/studies/{slug}/participants", f"{base}/consent", f"{base}/demographics",
            f"{base}/trials/0", f"{base}/post"]


def test_an_oversized_body_is_refused_with_413_and_nothing_stored(platform: Any) -> None:
    client = platform.app.test_client()
    targets = _oversized_targets(client, platform)
    before = platform.rows()
    big = '{"rating": 1, "comments": "' + "x" * (1024 * 1024) + '"}'
    for path in targets:
        reply = client.post(path, data=big, content_type="application/json")
        assert reply.status_code == 413, path
        assert "too large" in reply.get_json()["error"]
    assert platform.rows() == before


def test_long_comments_under_the_body_limit_are_refused_naming_the_field(platform: Any) -> None:
    client = platform.app.test_client()
    slug = platform.study("rating")
    token = platform.join(client, slug)
    platform.answer(client, token, 4)
    before = platform.rows()
    reply = client.post(f"/api/v1/participants/{token}/post", json={"comments": "y" * 12000})
    assert reply.status_code == 422
    assert reply.get_json()["field"] == "comments"
    assert platform.rows() == before


# --- wrong content types ----------------------------------------------------------------

@pytest.mark.parametrize("content_type", [
    None, "text/plain", "application/x-www-form-urlencoded", "multipart/form-data",
    "application/xml", "application/json-patch+json",
])
def test_a_body_that_is_not_json_is_refused_with_415(
    platform: Any, content_type: str | None
) -> None:
    client = platform.app.test_client()
    targets = _oversized_targets(client, platform)
    before = platform.rows()
    for path in targets:
        headers = {"Content-Type": content_type} if content_type else {}
        reply = client.post(path, data='{"rating": 1, "agree": true}', headers=headers)
        assert reply.status_code == 415, (path, content_type, reply.status_code)
        assert "application/json" in reply.get_json()["error"]
    assert platform.rows() == before


@pytest.mark.parametrize("raw", ["", "null", "[]", '"text"', "{", '{"rating": NaN}',
                                 '{"rating": 1, "rating": 9}', b"\xff\xfe"])
def test_a_json_body_of_the_wrong_shape_is_refused(platform: Any, raw: str | bytes) -> None:
    client = platform.app.test_client()
    slug = platform.study("rating")
    token = platform.join(client, slug)
    before = platform.rows()
    reply = client.post(f"/api/v1/participants/{token}/trials/0", data=raw,
                        content_type="application/json")
    assert reply.status_code in (400, 422), (raw, reply.status_code)
    assert reply.get_json()["error"]
    assert platform.rows() == before


# --- CSRF on experimenter forms ---------------------------------------------------------

def test_experimenter_forms_without_a_csrf_token_change_nothing(platform: Any, tmp_path: Any,
                                                                manifest: Any) -> None:
    email = platform.user()
    slug = platform.study("rating")
    client = platform.app.test_client()
    pid_token = platform.join(client, slug)
    log_in(client, email)
    fresh = manifest(tmp_path / "fresh", "rating")
    before = platform.rows()
    forms = {
        "/dashboard/studies/new": {"kind": "rating", "slug": "sneaky", "manifest": str(fresh),
                                   "lease_minutes": "60", "researcher": "Dr A. Researcher",
                                   "institution": "Example University",
                                   "contact": "a@example.org", "retention": "five years"},
        f"/dashboard/studies/{slug}/close": {},
        f"/dashboard/studies/{slug}/participants/1/delete": {},
        "/dashboard/logout": {},
    }
    for path, data in forms.items():
        for token in (None, "forged-token"):
            sent = {**data, **({"csrf_token": token} if token else {})}
            reply = client.post(path, data=sent)
            assert reply.status_code == 400, (path, token, reply.status_code)
    assert platform.rows() == before
    assert client.get(f"/api/v1/studies/{slug}").get_json()["state"] == "open"
    assert client.get(f"/api/v1/participants/{pid_token}").status_code == 200
    # Still logged in (the logout without a token did nothing), and the same forms with
    # the page's token work, so the refusals above were the missing token alone.
    assert client.get("/dashboard/").status_code == 200
    token = csrf_token(client, "/dashboard/studies/new")
    made = client.post("/dashboard/studies/new",
                       data={**forms["/dashboard/studies/new"], "csrf_token": token})
    assert made.status_code == 302
    closed = client.post(f"/dashboard/studies/{slug}/close", data={"csrf_token": token})
    assert closed.status_code == 302
    assert client.get(f"/api/v1/studies/{slug}").get_json()["state"] == "closed"


# --- path traversal in clip URLs --------------------------------------------------------

def test_clip_urls_never_leave_the_study_clips(platform: Any) -> None:
    slug = platform.study("rating")
    folder = platform.clips / slug
    (folder / "secret.txt").write_text("TOP-SECRET-IN-FOLDER")
    (folder.parent / "secret.txt").write_text("TOP-SECRET-OUTSIDE")
    client = platform.app.test_client()
    # Clips are served under their opaque per-study names (blind stimuli).
    names = {clip: name for name, clip in study_stimuli(platform.database_url, slug).items()}
    clip = names.get("rating-hot-fan-r1", "rating-hot-fan-r1")
    assert client.get(f"/clips/{slug}/{clip}").status_code == 200
    attempts = [
        f"/clips/{slug}/secret.txt", f"/clips/{slug}/manifest.json",
        f"/clips/{slug}/{clip}.mp4", f"/clips/{slug}/rating-hot-fan-r1.mp4",
        f"/clips/{slug}/..%2Fsecret.txt",
        f"/clips/{slug}/%2e%2e%2fsecret.txt", f"/clips/{slug}/..%5Csecret.txt",
        f"/clips/{slug}/../secret.txt", f"/clips/{slug}/{clip}/../../secret.txt",
        f"/clips/{slug}/%252e%252e%252fsecret.txt", f"/clips/{slug}/..%00.mp4",
        f"/clips/..%2F{slug}/{clip}", f"/clips/{slug}/{clip}%2F..",
        f"/clips/{slug}/{clip}/poster/..%2F..%2Fsecret.txt",
        "/static/..%2F__init__.py", "/static/../__init__.py", "/static/%2e%2e/__init__.py",
    ]
    if clip != "rating-hot-fan-r1":
        attempts.append(f"/clips/{slug}/rating-hot-fan-r1")  # readable names are not served
    for path in attempts:
        reply = client.get(path)
        body = reply.get_data()
        assert b"TOP-SECRET" not in body, path
        assert b"create_app" not in body, path
        assert reply.status_code in (400, 404), (path, reply.status_code)


def test_a_manifest_pointing_outside_its_folder_creates_no_study(platform: Any,
                                                                  manifest: Any) -> None:
    import json

    from study.studies import StudyError, StudySettings, create_study

    path = manifest(platform.clips / "evil", "rating")
    data = json.loads(path.read_text())
    (platform.clips / "outside.mp4").write_bytes(b"x")
    data["clips"][0]["path"] = "../outside.mp4"
    path.write_text(json.dumps(data))
    before = platform.rows()
    with pytest.raises(StudyError, match="path"), \
            platform.app.extensions["propcomm.sessions"]() as session, session.begin():
        create_study(session, StudySettings(kind="rating", slug="evil", manifest=str(path)))
    assert platform.rows() == before


# --- every experimenter route without login ---------------------------------------------

def _experimenter_rules(platform: Any) -> list[Rule]:
    """Return every route not on the public list (new routes are covered automatically)."""
    return [
        rule for rule in platform.app.url_map.iter_rules()
        if rule.endpoint not in PUBLIC_ENDPOINTS
        and rule.endpoint.split(".")[0] not in PUBLIC_BLUEPRINTS
    ]


def _url_for_rule(rule: Rule, known: dict[str, Any]) -> str:
    """Build a URL for a rule with real values where the argument names are known."""
    values: dict[str, Any] = {}
    for arg in rule.arguments:
        converter = rule._converters[arg]
        if isinstance(converter, AnyConverter):
            values[arg] = sorted(converter.items)[0]
        elif arg in known:
            values[arg] = known[arg]
        else:
            values[arg] = 1 if isinstance(converter, IntegerConverter) else "x"
    return rule.build(values, append_unknown=False)[1]  # type: ignore[index]


def test_every_experimenter_route_refuses_a_visitor_who_is_not_logged_in(platform: Any) -> None:
    email = platform.user()
    slug = platform.study("rating")
    client = platform.app.test_client()
    platform.join(client, slug, external_id="visible-pid")
    with platform.app.extensions["propcomm.sessions"]() as session, session.begin():
        lab_key = start_lab(session, slug, "lab-visible", None)[0].key
    known = {"slug": slug, "pid": 1, "name": "participants", "key": lab_key}
    rules = _experimenter_rules(platform)
    assert len(rules) >= 8, [r.rule for r in rules]
    before = platform.rows()
    # A valid CSRF token, so POSTs reach the login check rather than stopping at CSRF.
    token = csrf_token(client)
    for rule in rules:
        path = _url_for_rule(rule, known)
        for method in sorted((rule.methods or set()) - {"HEAD", "OPTIONS"}):
            reply = client.open(path, method=method, data={"csrf_token": token})
            assert reply.status_code in (302, 401), (method, path, reply.status_code)
            if reply.status_code == 302:
                assert reply.headers["Location"].split("?")[0].endswith("/dashboard/login")
            body = reply.get_data(as_text=True)
            assert "visible-pid" not in body and slug not in body.split("next=")[0]
    assert platform.rows() == before
    assert client.get(f"/api/v1/studies/{slug}").get_json()["state"] == "open"
    # Logged in, the same GET URLs answer, so the refusals were about the login alone.
    log_in(client, email)
    for rule in rules:
        if "GET" in (rule.methods or set()):
            path = _url_for_rule(rule, known)
            assert client.get(path).status_code == 200, path
