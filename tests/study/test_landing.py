"""The server's front page and its icon."""

from __future__ import annotations

import re

import pytest
from flask.testing import FlaskClient


@pytest.fixture
def anon(sqlite_url: str, app_for) -> FlaskClient:
    return app_for(sqlite_url).test_client()


def test_the_front_page_says_what_this_is_and_where_to_go(
    sqlite_url, anon, make_study, rating_manifest
):
    slug = make_study(sqlite_url, "rating", rating_manifest, slug="secret-pilot")
    r = anon.get("/")
    assert r.status_code == 200 and r.mimetype == "text/html"
    page = r.get_data(as_text=True)
    assert "<h1>propcomm study server</h1>" in page
    login = re.search(r'id="login-link" href="([^"]+)"', page)
    assert login and anon.get(login.group(1)).status_code == 200
    assert "Experimenter login" in anon.get(login.group(1)).get_data(as_text=True)
    help_text = re.search(r'<p id="participant-help">(.*?)</p>', page, re.S)
    assert help_text and "/s/" in help_text.group(1) and "invitation" in help_text.group(1)
    # The front page is public, so it lists no study: a slug may name a condition.
    assert slug not in page
    assert "default-src 'self'" in r.headers["Content-Security-Policy"]


def test_the_favicon_is_an_icon(anon):
    r = anon.get("/favicon.ico")
    assert r.status_code == 200
    assert r.mimetype == "image/vnd.microsoft.icon"
    assert r.data[:4] == b"\x00\x00\x01\x00"  # the ICO header: reserved 0, type 1 (icon)
    assert "max-age=86400" in r.headers["Cache-Control"]
