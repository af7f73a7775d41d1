"""Dashboard sessions: same-site `next`, equal-cost logins, sessions that end, private files."""

from __future__ import annotations

import re
import stat
from pathlib import Path

import pytest
from flask import Flask
from flask.testing import FlaskClient

from study.dashboard import auth
from study.dashboard.auth import create_user, ensure_user, safe_next, set_password
from study.db import session_factory
from study.serving import plain_http_warning

EMAIL, PASSWORD = "lab@example.org", "correct horse battery"


def csrf(client: FlaskClient, path: str) -> str:
    """Return the CSRF token of a page's form."""
    html = client.get(path).get_data(as_text=True)
    match = re.search(r'name="csrf_token" (?:type="hidden" )?value="([^"]+)"', html)
    assert match, html[:300]
    return match.group(1)


def login(client: FlaskClient, password: str = PASSWORD, query: str = "") -> object:
    """Post the login form; return the response."""
    return client.post(f"/dashboard/login{query}", data={
        "email": EMAIL, "password": password, "csrf_token": csrf(client, "/dashboard/login")})


@pytest.fixture
def app(sqlite_url: str, app_for) -> Flask:
    with session_factory(sqlite_url)() as s, s.begin():
        create_user(s, EMAIL, PASSWORD)
    built: Flask = app_for(sqlite_url)
    return built


@pytest.mark.parametrize("target", [
    "/%09/evil.example/x", "/\t/evil.example/x", "//evil.example", "\\\\evil.example",
    "/\\evil.example", "https://evil.example/", "javascript:alert(1)", "evil.example",
    "/\n/evil.example", "///evil.example", "http:/evil.example",
])
def test_next_leaves_the_site_never(app, target):
    client = app.test_client()
    from urllib.parse import quote

    r = login(client, query=f"?next={quote(target, safe='')}")
    assert r.status_code == 302 and r.headers["Location"] == "/dashboard/", target


def test_next_within_the_site_is_followed(app):
    r = login(app.test_client(), query="?next=/dashboard/studies/new%3Fx%3D1")
    assert r.status_code == 302 and r.headers["Location"] == "/dashboard/studies/new?x=1"
    assert safe_next("/dashboard/?q=%2F") == "/dashboard/?q=%2F" and safe_next("/%09/h") is None


def test_an_unknown_email_costs_a_password_check_too(app, monkeypatch):
    checked: list[str] = []
    real = auth.check_password_hash

    def counting(hashed: str, password: str) -> bool:
        checked.append(password)
        return real(hashed, password)

    monkeypatch.setattr(auth, "check_password_hash", counting)
    client = app.test_client()
    token = csrf(client, "/dashboard/login")
    r = client.post("/dashboard/login", data={
        "email": "nobody@example.org", "password": "whatever-it-is", "csrf_token": token})
    assert r.status_code == 200 and b"Wrong email or password" in r.data
    assert checked == ["whatever-it-is"]  # hashed against the dummy, as for a known email


def logged_in(app: Flask) -> FlaskClient:
    """Return a client logged in as the experimenter."""
    client = app.test_client()
    assert login(client).status_code == 302
    assert client.get("/dashboard/").status_code == 200
    return client


def test_logout_ends_every_session_of_the_user(app):
    laptop, phone = logged_in(app), logged_in(app)
    r = laptop.post("/dashboard/logout", data={"csrf_token": csrf(laptop, "/dashboard/")})
    assert r.status_code == 302
    for client in (laptop, phone):
        r = client.get("/dashboard/")
        assert r.status_code == 302 and "/dashboard/login" in r.headers["Location"]
    assert logged_in(app).get("/dashboard/").status_code == 200  # a new login works


@pytest.mark.parametrize("how", ["set_password", "reset", "cli"])
def test_a_new_password_ends_every_session_of_the_user(app, sqlite_url, how):
    old = logged_in(app)
    new_password = "a different one"
    if how == "cli":
        from click.testing import CliRunner

        from study.cli import user_group

        r = CliRunner().invoke(user_group, ["password", EMAIL, "--database-url", sqlite_url],
                               input=new_password + "\n")
        assert r.exit_code == 0 and "open sessions ended" in r.output, r.output
    else:
        with session_factory(sqlite_url)() as s, s.begin():
            if how == "reset":
                ensure_user(s, EMAIL, new_password, reset=True)
            else:
                set_password(s, EMAIL, new_password)
    r = old.get("/dashboard/")
    assert r.status_code == 302 and "/dashboard/login" in r.headers["Location"]
    client = app.test_client()
    assert login(client, PASSWORD).status_code == 200  # the old password is refused
    assert login(client, new_password).status_code == 302


def mode(path: Path) -> int:
    """Return the permission bits of a path."""
    return stat.S_IMODE(path.stat().st_mode)


def test_instance_database_and_secret_are_private(tmp_path, monkeypatch):
    from study import create_app
    from study.db import dispose_engine, upgrade

    instance = tmp_path / "fresh-instance"
    monkeypatch.setenv("PROPCOMM_INSTANCE", str(instance))
    monkeypatch.delenv("SECRET_KEY", raising=False)
    monkeypatch.delenv("DATABASE_URL", raising=False)
    from study.db import default_database_url

    url = default_database_url()
    upgrade(url)
    create_app({"TESTING": True})
    try:
        assert mode(instance) == 0o700
        assert mode(instance / "propcomm.db") == 0o600
        assert mode(instance / "secret_key") == 0o600
        # An instance left readable by an older version is tightened on the next start.
        instance.chmod(0o755)
        (instance / "secret_key").chmod(0o644)
        (instance / "propcomm.db").chmod(0o644)
        dispose_engine(url)
        create_app({"TESTING": True})
        assert mode(instance) == 0o700
        assert mode(instance / "secret_key") == 0o600
        assert mode(instance / "propcomm.db") == 0o600
    finally:
        dispose_engine(url)


def session_cookie(client: FlaskClient, base: str = "http://localhost") -> str:
    """Log in and return the Set-Cookie header of the session."""
    html = client.get("/dashboard/login", base_url=base).get_data(as_text=True)
    token = re.search(r'name="csrf_token" (?:type="hidden" )?value="([^"]+)"', html)
    assert token
    # Over https, Flask-WTF also wants a same-origin Referer.
    r = client.post("/dashboard/login", base_url=base,
                    headers={"Referer": f"{base}/dashboard/login"},
                    data={"email": EMAIL, "password": PASSWORD, "csrf_token": token.group(1)})
    cookies = [v for k, v in r.headers.items() if k == "Set-Cookie" and "session=" in v]
    assert cookies, r.headers
    return cookies[-1]


def test_cookies_are_secure_over_https_or_with_an_https_public_url(sqlite_url, app_for):
    with session_factory(sqlite_url)() as s, s.begin():
        create_user(s, EMAIL, PASSWORD)
    plain = app_for(sqlite_url)
    assert "Secure" not in session_cookie(plain.test_client())
    assert "Secure" in session_cookie(plain.test_client(), "https://localhost")
    public = app_for(sqlite_url, PUBLIC_URL="https://study.example.org")
    assert "Secure" in session_cookie(public.test_client())


def test_serving_beyond_loopback_over_http_is_warned(monkeypatch):
    monkeypatch.delenv("PROPCOMM_PUBLIC_URL", raising=False)
    for host in ("127.0.0.1", "localhost", "::1", "127.0.0.2"):
        assert plain_http_warning(host) is None, host
    for host in ("0.0.0.0", "192.168.1.5", "::"):
        warning = plain_http_warning(host)
        assert warning and "plain http" in warning and "https" in warning, host
    monkeypatch.setenv("PROPCOMM_PUBLIC_URL", "https://study.example.org")
    assert plain_http_warning("0.0.0.0") is None
