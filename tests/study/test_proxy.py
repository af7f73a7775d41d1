"""PROXY_HOPS: behind a trusted reverse proxy the client's own address counts."""

from __future__ import annotations

from pathlib import Path

import pytest
from flask import jsonify, request

from study import create_app, proxy_hops

API = "/api/v1"


def joins(client, slug, forwarded_for):
    """Return the join status codes of one request per X-Forwarded-For value."""
    return [
        client.post(
            f"{API}/studies/{slug}/participants", json={}, headers={"X-Forwarded-For": xff}
        ).status_code
        for xff in forwarded_for
    ]


def test_join_limit_is_per_client_behind_one_proxy(
    sqlite_url, app_for, make_study, rating_manifest
):
    slug = make_study(sqlite_url, "rating", rating_manifest)
    client = app_for(sqlite_url, JOIN_RATE_LIMIT="2 per minute", PROXY_HOPS=1).test_client()
    # The proxy appends the address it saw; what the client put before it is not trusted.
    assert joins(client, slug, ["198.51.100.7"] * 3) == [201, 201, 429]
    assert joins(client, slug, ["6.6.6.6, 198.51.100.7"]) == [429]
    assert joins(client, slug, ["198.51.100.7, 203.0.113.9"] * 3) == [201, 201, 429]


def test_forwarded_headers_are_ignored_without_proxy_hops(
    sqlite_url, app_for, make_study, rating_manifest
):
    slug = make_study(sqlite_url, "rating", rating_manifest)
    client = app_for(sqlite_url, JOIN_RATE_LIMIT="2 per minute").test_client()
    # Without a trusted proxy a client cannot dodge the limit by inventing addresses.
    assert joins(client, slug, ["198.51.100.1", "198.51.100.2", "198.51.100.3"]) == [201, 201, 429]


def test_proxy_hops_from_the_environment_sets_address_and_scheme(monkeypatch, sqlite_url):
    monkeypatch.setenv("PROPCOMM_PROXY_HOPS", "2")
    app = create_app({"TESTING": True, "SECRET_KEY": "x", "DATABASE_URL": sqlite_url})
    assert app.config["PROXY_HOPS"] == 2
    app.add_url_rule(
        "/whoami", "whoami", lambda: jsonify(addr=request.remote_addr, scheme=request.scheme)
    )
    headers = {
        "X-Forwarded-For": "6.6.6.6, 192.0.2.4, 10.0.0.2", "X-Forwarded-Proto": "https, http"
    }
    r = app.test_client().get("/whoami", headers=headers, environ_base={"REMOTE_ADDR": "10.0.0.1"})
    assert r.get_json() == {"addr": "192.0.2.4", "scheme": "https"}
    assert r.headers["Strict-Transport-Security"]  # the app now knows the client used HTTPS


@pytest.mark.parametrize("value", ["two", "-1", "1.5", ""])
def test_bad_proxy_hops_are_refused_by_name(monkeypatch, sqlite_url, value):
    monkeypatch.setenv("PROPCOMM_PROXY_HOPS", value)
    with pytest.raises(ValueError, match="PROPCOMM_PROXY_HOPS"):
        create_app({"TESTING": True, "SECRET_KEY": "x", "DATABASE_URL": sqlite_url})
    assert proxy_hops(" 3 ") == 3 and proxy_hops(0) == 0


def test_the_join_limit_comes_from_the_environment(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("PROPCOMM_JOIN_RATE_LIMIT", "2 per minute")
    app = create_app({"TESTING": True, "DATABASE_URL": f"sqlite:///{tmp_path / 'env.db'}",
                      "SECRET_KEY": "test"})
    assert app.config["JOIN_RATE_LIMIT"] == "2 per minute"
