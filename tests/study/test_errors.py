"""Error pages for people: what happened and what to do; near-miss study links resolve."""

from __future__ import annotations

import re
from typing import Any

import pytest
from flask import Flask
from flask.testing import FlaskClient
from sqlalchemy import select

from study.db import session_factory
from study.landing import PAGE_NOT_FOUND, SESSION_NOT_FOUND, STUDY_CLOSED, STUDY_NOT_FOUND
from study.models import Participant, Study
from study.studies import set_state

API = "/api/v1"


@pytest.fixture
def app(sqlite_url: str, app_for) -> Flask:
    return app_for(sqlite_url)


@pytest.fixture
def anon(app: Flask) -> FlaskClient:
    return app.test_client()


@pytest.fixture
def slug(sqlite_url: str, make_study, rating_manifest) -> str:
    return make_study(sqlite_url, "rating", rating_manifest, slug="demo-rating")


def heading(r: Any) -> str:
    """Return the page's first heading."""
    match = re.search(r"<h1>(.*?)</h1>", r.get_data(as_text=True), re.S)
    assert match, r.get_data(as_text=True)[:300]
    return match.group(1).strip()


def assert_page(r: Any, status: int, page: Any) -> None:
    """Check a styled error page: status, HTML in the site's layout, heading and advice."""
    assert r.status_code == status and r.mimetype == "text/html"
    html = r.get_data(as_text=True)
    assert "style.css" in html and 'id="error-page"' in html
    assert heading(r) == page.title.replace("'", "&#39;")
    assert all(step.replace("'", "&#39;") in html for step in page.todo)


def close(url: str, slug: str, state: str = "closed") -> None:
    with session_factory(url)() as s, s.begin():
        set_state(s, slug, state)


def test_unknown_study_gets_a_page_saying_what_to_do(anon, slug):
    assert_page(anon.get("/s/no-such-study"), 404, STUDY_NOT_FOUND)
    # A near miss is not guessed at: it could be another study's name.
    assert_page(anon.get(f"/s/{slug}x"), 404, STUDY_NOT_FOUND)
    assert_page(anon.get("/s/no-such-study/"), 404, STUDY_NOT_FOUND)


@pytest.mark.parametrize("typed", ["{slug}/", "{slug}//", "{upper}", "{upper}/", "{slug}.",
                                   "{slug})"])
def test_a_near_miss_of_a_study_link_redirects_to_it(anon, slug, typed):
    path = "/s/" + typed.format(slug=slug, upper=slug.upper())
    r = anon.get(path + "?PROLIFIC_PID=pp-1&STUDY_ID=st-1")
    assert r.status_code == 302, path
    assert r.headers["Location"] == f"/s/{slug}?PROLIFIC_PID=pp-1&STUDY_ID=st-1"
    joined = anon.get(r.headers["Location"])
    assert joined.status_code == 200 and 'id="join"' in joined.get_data(as_text=True)


def test_bad_session_link_gets_a_page_and_a_trailing_slash_is_forgiven(anon, slug):
    assert_page(anon.get("/p/not-a-token"), 404, SESSION_NOT_FOUND)
    token = anon.post(f"{API}/studies/{slug}/participants", json={}).get_json()["token"]
    assert_page(anon.get(f"/p/{token[:-2]}"), 404, SESSION_NOT_FOUND)
    assert_page(anon.get(f"/p/{token[:-2]}/"), 404, SESSION_NOT_FOUND)
    r = anon.get(f"/p/{token}/")
    assert r.status_code == 302 and r.headers["Location"] == f"/p/{token}"
    assert anon.get(f"/p/{token}").status_code == 200


def test_closed_study_link_gets_the_closed_page_but_sessions_go_on(
    sqlite_url, anon, slug
):
    token = anon.post(f"{API}/studies/{slug}/participants", json={}).get_json()["token"]
    close(sqlite_url, slug)
    assert_page(anon.get(f"/s/{slug}"), 403, STUDY_CLOSED)
    # An old link typed in upper case is redirected first, then told the study is closed.
    assert anon.get(f"/s/{slug.upper()}").headers["Location"] == f"/s/{slug}"
    # Someone already in may finish.
    assert anon.get(f"/p/{token}").status_code == 200
    close(sqlite_url, slug, "open")
    assert anon.get(f"/s/{slug}").status_code == 200
    with session_factory(sqlite_url)() as s:
        assert s.scalars(select(Participant.token)).all() == [token]


def test_other_pages_get_the_generic_pages(app, anon, slug):
    assert_page(anon.get("/no/such/page"), 404, PAGE_NOT_FOUND)
    r = anon.post(f"/s/{slug}")
    assert r.status_code == 405 and 'id="error-page"' in r.get_data(as_text=True)
    assert r.headers["Allow"]  # the method hint survives the styled page


def test_a_server_error_page_leaks_nothing(sqlite_url, app_for):
    app = app_for(sqlite_url, PROPAGATE_EXCEPTIONS=False)

    @app.get("/s/<slug>/boom")
    def boom(slug: str) -> str:
        raise RuntimeError("database password is hunter2")

    r = app.test_client().get("/s/x/boom")
    assert r.status_code == 500 and 'id="error-page"' in r.get_data(as_text=True)
    assert "hunter2" not in r.get_data(as_text=True)
    assert "Something went wrong on our side" in heading(r)


def test_api_errors_stay_json(anon, slug):
    for path in (f"{API}/participants/not-a-token", f"{API}/nowhere", f"{API}/studies/nope/x"):
        r = anon.get(path)
        assert r.status_code == 404 and r.is_json and "error" in r.get_json(), path
    r = anon.post(f"{API}/studies/NOPE/participants", json={})
    assert r.status_code == 404 and r.is_json
    with session_factory(anon.application.config["DATABASE_URL"])() as s:
        assert s.scalars(select(Participant)).all() == []
        assert s.scalars(select(Study.slug)).all() == [slug]


# --- in a browser -------------------------------------------------------------------------

@pytest.mark.slow
@pytest.mark.browser
def test_error_pages_in_a_browser(sqlite_url, app, slug, live_server, chromium_page):
    served = live_server(app)
    page = chromium_page(390, 844)
    errors: list[str] = []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.goto(f"{served.url}/s/{slug}/?PROLIFIC_PID=pp-1")
    assert page.url == f"{served.url}/s/{slug}?PROLIFIC_PID=pp-1"
    assert page.locator("#start").is_visible()
    response = page.goto(f"{served.url}/s/no-such-study")
    assert response is not None and response.status == 404
    assert page.locator("h1").inner_text() == STUDY_NOT_FOUND.title
    # The site's stylesheet applies: the message sits in a white card, not Flask's bare page.
    card = page.locator("#error-page")
    assert card.evaluate("e => getComputedStyle(e).backgroundColor") == "rgb(255, 255, 255)"
    assert card.bounding_box()["width"] <= 390
    # A session link that no longer works (cut short, or the session was deleted).
    response = page.goto(f"{served.url}/p/gone-or-mistyped-token")
    assert response is not None and response.status == 404
    assert page.locator("h1").inner_text() == SESSION_NOT_FOUND.title
    assert page.locator("#what-to-do li").count() == len(SESSION_NOT_FOUND.todo)
    close(sqlite_url, slug)
    response = page.goto(f"{served.url}/s/{slug}")
    assert response is not None and response.status == 403
    assert page.locator("h1").inner_text() == STUDY_CLOSED.title
    assert page.locator("#start").count() == 0
    icon = page.request.get(f"{served.url}/favicon.ico")
    assert icon.status == 200 and icon.headers["content-type"] == "image/vnd.microsoft.icon"
    # Only the deliberate 404 and 403 above may complain in the console.
    assert [e for e in errors if not re.search(r"status of 40[34]", e)] == [], errors
