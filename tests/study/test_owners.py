"""Owned studies: two experimenters over every route; the CLI's owner and share commands."""

from __future__ import annotations

import re
from typing import Any

import pytest
from click.testing import CliRunner
from flask import Flask
from flask.testing import FlaskClient
from sqlalchemy import func, select

from analysis.bots import Walker, flask_transport, run
from study.access import owned_study, visible_studies
from study.cli import study_group
from study.dashboard.auth import create_user
from study.db import session_factory
from study.models import InterviewNote, Participant, Study, StudyMember, User

OWNER, OTHER, PASSWORD = "owner@example.org", "other@example.org", "correct horse battery"

#: Routes anyone may reach, and why: the participant's own pages and API (their token or
#: the study's public link), the login page, and the lab's device pages (the session key
#: is the credential a tablet or display holds; no experimenter logs in there).
OPEN_ENDPOINTS = {
    "static": "files", "healthz": "liveness", "landing.index": "front page",
    "landing.favicon": "icon", "auth.login": "login form", "auth.logout": "own session",
    "dashboard.index": "lists only the experimenter's own studies (tested below)",
    "dashboard.new_study": "creates a study owned by whoever is logged in (tested below)",
    "lab.state": "device, by key", "lab.tablet": "device, by key",
    "lab.display": "device, by key", "lab.ended_view": "device, by key",
}
OPEN_PREFIXES = ("api.", "participant.", "trial_types.")


class Answers:
    """A participant who rates every clip 1."""

    def demographics(self) -> dict[str, Any]:
        return {"age": 30, "gender": "female"}

    def answer(self, trial: dict[str, Any]) -> dict[str, Any]:
        return {"rating": 1}

    def post(self) -> dict[str, Any]:
        return {"comments": "fine"}


def csrf(client: FlaskClient, path: str) -> str:
    """Return the CSRF token of a page's form."""
    html = client.get(path).get_data(as_text=True)
    match = re.search(r'name="csrf_token" (?:type="hidden" )?value="([^"]+)"', html)
    assert match, html[:300]
    return match.group(1)


def login(app: Flask, email: str) -> FlaskClient:
    """Return a client logged in as the experimenter."""
    client = app.test_client()
    r = client.post("/dashboard/login", data={
        "email": email, "password": PASSWORD, "csrf_token": csrf(client, "/dashboard/login")})
    assert r.status_code == 302, r.get_data(as_text=True)[:300]
    return client


@pytest.fixture
def two(db_url: str, app: Flask, make_study, rating_manifest) -> dict[str, Any]:
    """Two experimenters; the first owns a study with a participant and a lab session."""
    with session_factory(db_url)() as s, s.begin():
        create_user(s, OWNER, PASSWORD)
        create_user(s, OTHER, PASSWORD)
    slug = make_study(db_url, "rating", rating_manifest, owner=OWNER,
                      interview_questions=("What did you notice?",))
    owner, other = login(app, OWNER), login(app, OTHER)
    walker = Walker(slug, Answers(), max_answers=1)
    run(walker, flask_transport(app.test_client()))
    r = owner.post(f"/lab/studies/{slug}/start",
                   data={"label": "L1", "csrf_token": csrf(owner, "/dashboard/")})
    match = re.fullmatch(r".*/lab/([^/]+)/console", r.headers.get("Location", ""))
    assert match, (r.status_code, r.headers.get("Location"))
    with session_factory(db_url)() as s:
        pid = s.scalars(select(Participant.id).where(Participant.lab.is_(False))).one()
    return {"slug": slug, "owner": owner, "other": other, "key": match.group(1), "pid": pid,
            "url": db_url}


def guarded_rules(app: Flask) -> list[Any]:
    """Return every route that must check the study's owner, refusing unclassified ones."""
    guarded = []
    for rule in app.url_map.iter_rules():
        if rule.endpoint in OPEN_ENDPOINTS or rule.endpoint.startswith(OPEN_PREFIXES):
            continue
        unknown = set(rule.arguments) - {"slug", "pid", "name", "key", "index", "question",
                                         "action"}
        assert not unknown, f"{rule}: give the test a value for {unknown}"
        assert rule.arguments & {"slug", "key"}, (
            f"{rule} ({rule.endpoint}) names no study: classify it in OPEN_ENDPOINTS or "
            "give it a study and an owner check")
        guarded.append(rule)
    return guarded


def concrete(rule: Any, two: dict[str, Any]) -> list[tuple[str, str]]:
    """Return (method, path) pairs of a rule over the fixture's study."""
    values = {"slug": two["slug"], "pid": two["pid"], "name": "ratings", "key": two["key"],
              "index": 0, "question": 0}
    actions = ["close", "open"] if "action" in rule.arguments else [None]
    out = []
    for method in sorted((rule.methods or set()) - {"HEAD", "OPTIONS"}):
        for action in actions:
            path = rule.rule
            for arg in rule.arguments:
                value = action if arg == "action" else values[arg]
                path = re.sub(rf"<(?:[^:<>]+:)?{arg}(?:\([^)]*\))?>", str(value), path)
            out.append((method, path))
    return out


def send(client: FlaskClient, method: str, path: str, token: str) -> int:
    """Send one request with the client's CSRF token; return the status."""
    if method == "GET":
        return client.get(path).status_code
    if path.startswith("/lab/") and not path.startswith("/lab/studies/"):
        # The console's fetch() calls: JSON bodies, the token in a header.
        return client.open(path, method=method, json={"text": "probe"},
                           headers={"X-CSRFToken": token}).status_code
    return client.open(path, method=method, data={"csrf_token": token}).status_code


def test_every_experimenter_route_is_a_404_for_another_experimenter(app, two):
    rules = guarded_rules(app)
    assert len(rules) >= 15, [str(r) for r in rules]  # dashboard, exports, lab console
    other, owner = two["other"], two["owner"]
    token = csrf(other, "/dashboard/")
    requests = [pair for rule in rules for pair in concrete(rule, two)]
    answered = {(method, path): send(other, method, path, token) for method, path in requests}
    assert {mp: code for mp, code in answered.items() if code != 404} == {}
    with session_factory(two["url"])() as s:
        study = s.scalars(select(Study)).one()
        assert study.state == "open"
        assert s.scalar(select(func.count()).select_from(Participant)) == 2
        assert s.scalar(select(func.count()).select_from(InterviewNote)) == 0
    # The owner reaches each of them (destructive ones last), so each 404 was the check.
    token = csrf(owner, "/dashboard/")
    requests.sort(key=lambda mp: ("delete" in mp[1], "close" in mp[1], mp[0] != "GET"))
    for method, path in requests:
        assert send(owner, method, path, token) != 404, (method, path)


def test_the_list_and_new_studies_belong_to_whoever_is_logged_in(app, two, rating_manifest):
    assert two["slug"].encode() in two["owner"].get("/dashboard/").data
    assert two["slug"].encode() not in two["other"].get("/dashboard/").data
    other = two["other"]
    form = {"kind": "rating", "slug": "others-study", "manifest": str(rating_manifest),
            "lease_minutes": "60", "language": "en", "researcher": "Dr B",
            "institution": "B Lab", "contact": OTHER, "retention": "two years",
            "csrf_token": csrf(other, "/dashboard/studies/new")}
    assert other.post("/dashboard/studies/new", data=form).status_code == 302
    assert b"others-study" in other.get("/dashboard/").data
    assert b"others-study" not in two["owner"].get("/dashboard/").data
    assert two["owner"].get("/dashboard/studies/others-study").status_code == 404
    with session_factory(two["url"])() as s:
        study = s.scalars(select(Study).where(Study.slug == "others-study")).one()
        assert s.get(User, study.owner_id).email == OTHER


def test_a_member_sees_a_shared_study_and_outsiders_still_do_not(app, two, db_url):
    runner = CliRunner()
    r = runner.invoke(study_group, ["share", "--slug", two["slug"], "--with", OTHER,
                             "--database-url", db_url])
    assert r.exit_code == 0 and "may now see and run" in r.output, r.output
    assert two["other"].get(f"/dashboard/studies/{two['slug']}").status_code == 200
    assert two["slug"].encode() in two["other"].get("/dashboard/").data
    again = runner.invoke(study_group, ["share", "--slug", two["slug"], "--with", OTHER,
                                 "--database-url", db_url])
    assert again.exit_code == 0 and "already a member" in again.output
    nobody = runner.invoke(study_group, ["share", "--slug", two["slug"], "--with",
                                  "nobody@example.org", "--database-url", db_url])
    assert nobody.exit_code == 1 and "no experimenter 'nobody@example.org'" in nobody.output
    with session_factory(db_url)() as s:
        assert s.scalar(select(func.count()).select_from(StudyMember)) == 1
        user = s.scalars(select(User).where(User.email == OTHER)).one()
        assert [st.slug for st in s.scalars(visible_studies(user))] == [two["slug"]]
        assert owned_study(s, two["slug"], user).slug == two["slug"]


def test_study_create_names_the_owner_when_there_are_several(db_url, rating_manifest):
    runner = CliRunner()
    base = ["create", "--kind", "rating", "--clips", str(rating_manifest),
            "--draft-consent", "--database-url", db_url]
    lone = runner.invoke(study_group, [*base, "--slug", "before-any"])
    assert lone.exit_code == 0, lone.output
    with session_factory(db_url)() as s, s.begin():
        first = create_user(s, OWNER, PASSWORD)
        # The first account claims what was made before any account existed.
        assert s.scalars(select(Study.owner_id)).one() == first.id
        create_user(s, OTHER, PASSWORD)
    r = runner.invoke(study_group, [*base, "--slug", "no-owner"])
    assert r.exit_code == 1 and "several experimenter accounts" in r.output
    assert "--owner EMAIL" in r.output
    r = runner.invoke(study_group, [*base, "--slug", "typo", "--owner", "owner@example.com"])
    assert r.exit_code == 1 and "did you mean 'owner@example.org'" in r.output
    r = runner.invoke(study_group, [*base, "--slug", "theirs", "--owner", "Other@Example.org"])
    assert r.exit_code == 0, r.output
    with session_factory(db_url)() as s:
        owners = {slug: email for slug, email in s.execute(
            select(Study.slug, User.email).join(User, User.id == Study.owner_id))}
    assert owners == {"before-any": OWNER, "theirs": OTHER}
