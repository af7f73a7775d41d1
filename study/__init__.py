"""Study platform: run rating and recognition studies in the browser."""

from __future__ import annotations

import os
import secrets
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from flask import Flask, Response, jsonify, request
from flask.typing import ResponseReturnValue
from werkzeug.exceptions import HTTPException
from werkzeug.middleware.proxy_fix import ProxyFix

SECRET_KEY_FILE = "secret_key"
#: Request body limit of every endpoint but the post-study answers (bytes).
MAX_CONTENT_LENGTH = 16 * 1024
#: JSON.stringify writes at most 6 bytes per UTF-16 code unit (a control character as
#: \u001f); 3 are enough for any script, but the bound makes every body the post-study
#: schema accepts fit, whatever was pasted into the form.
JSON_BYTES_PER_CHAR = 6


def post_body_limit() -> int:
    """Return the byte limit of the post-study request: every answer at full length fits."""
    from study.schemas import MAX_TEXT
    from study.studies import MAX_PROMPTS

    # The answers to up to MAX_PROMPTS prompts, the comments, and room for the JSON around.
    return (MAX_PROMPTS + 1) * MAX_TEXT * JSON_BYTES_PER_CHAR + 4096


def _secret_key(instance: Path) -> str:
    """Return SECRET_KEY from the environment, else the instance file (created once)."""
    if os.environ.get("SECRET_KEY"):
        return os.environ["SECRET_KEY"]
    path = instance / SECRET_KEY_FILE
    if not path.exists():
        # Several workers of a new instance start at once: each writes a whole key to a
        # file of its own and links it into place, so the first link wins and the others
        # read that key complete (never an empty file, never a worker failing to boot).
        instance.mkdir(parents=True, exist_ok=True)
        own = instance / f".{SECRET_KEY_FILE}.{os.getpid()}.{secrets.token_hex(4)}"
        fd = os.open(own, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w") as fh:
            fh.write(secrets.token_hex(32))
        try:
            os.link(own, path)
        except FileExistsError:
            pass
        finally:
            own.unlink()
    from planner.common.instance import PRIVATE_FILE_MODE, restrict_mode

    restrict_mode(path, PRIVATE_FILE_MODE)  # a key copied in or restored may be 0644
    return path.read_text().strip()


def proxy_hops(value: Any) -> int:
    """Return the number of trusted reverse proxies, refusing anything but an integer >= 0."""
    try:
        hops = int(str(value).strip())
    except ValueError:
        hops = -1
    if hops < 0:
        raise ValueError(
            f"PROXY_HOPS (env PROPCOMM_PROXY_HOPS) must be a whole number >= 0, got {value!r}"
        )
    return hops


def _csp(app: Flask) -> str:
    """Return the Content-Security-Policy, admitting the clip CDN if configured."""
    media = "'self'"
    prefix = app.config.get("CLIP_URL_PREFIX")
    if prefix:
        from urllib.parse import urlsplit

        parts = urlsplit(prefix)
        # A relative prefix (e.g. /media/) is same-origin and already covered by 'self'.
        if parts.scheme and parts.netloc:
            media += f" {parts.scheme}://{parts.netloc}"
    return (
        "default-src 'self'; script-src 'self'; style-src 'self'; "
        f"img-src 'self' data: {media}; media-src {media}; connect-src 'self'; "
        "object-src 'none'; base-uri 'none'; frame-ancestors 'none'; form-action 'self'"
    )


def security_headers(config: Mapping[str, Any], secure: bool) -> list[tuple[str, str]]:
    """Return the security headers of every response: CSP and the rest (HSTS over https)."""
    headers = [
        ("Content-Security-Policy", str(config["CSP"])),
        ("X-Content-Type-Options", "nosniff"),
        ("X-Frame-Options", "DENY"),
        # Participant tokens live in URLs, so never leak them through the Referer header.
        ("Referrer-Policy", "no-referrer"),
        ("Cross-Origin-Opener-Policy", "same-origin"),
        ("Permissions-Policy", "camera=(), microphone=(), geolocation=()"),
    ]
    if secure:
        headers.append(("Strict-Transport-Security", "max-age=31536000"))
    return headers


def _with_security_headers(app: Flask, response: Response) -> Response:
    """Attach the security headers to a response of the Flask app."""
    for name, value in security_headers(app.config, request.is_secure):
        response.headers[name] = value
    return response


def _api_errors(app: Flask) -> None:
    """Answer errors on /api/ paths with JSON bodies, and elsewhere with pages for people."""
    from study.errors import ApiError, StudyFlowError
    from study.landing import error_page
    from study.participant.api import error_reply

    def _json_error(exc: Exception) -> ResponseReturnValue:
        payload, status, headers = error_reply(exc, request.max_content_length)
        return jsonify(payload), status, headers

    app.register_error_handler(ApiError, _json_error)
    app.register_error_handler(StudyFlowError, _json_error)

    @app.errorhandler(HTTPException)
    def _http_error(exc: HTTPException) -> ResponseReturnValue:
        if request.path.startswith("/api/"):
            return _json_error(exc)
        return error_page(exc)


def _config_defaults() -> dict[str, Any]:
    """Return the app's settings before a test config: built-in values and the environment."""
    from study.db import default_database_url

    return dict(
        DATABASE_URL=default_database_url(),
        MAX_CONTENT_LENGTH=MAX_CONTENT_LENGTH,
        POST_MAX_CONTENT_LENGTH=post_body_limit(),
        JOIN_RATE_LIMIT=os.environ.get("PROPCOMM_JOIN_RATE_LIMIT", "30 per minute"),
        # memory:// counts per worker; a redis:// or memcached:// URI shares the count.
        RATELIMIT_STORAGE_URI=os.environ.get("PROPCOMM_RATELIMIT_STORAGE_URI", "memory://"),
        RATELIMIT_HEADERS_ENABLED=True,
        CLIP_URL_PREFIX=os.environ.get("CLIP_URL_PREFIX"),
        CLIP_MAX_AGE=3600,
        PROGRESS_POLL_MS=10000,
        # Dashboard figures: computed in a background thread, at most once per interval
        # per study while answers keep coming (the page shows the last ones meanwhile).
        FIGURES_IN_BACKGROUND=True,
        FIGURES_MIN_INTERVAL_S=float(os.environ.get("PROPCOMM_FIGURES_MIN_INTERVAL_S", "30")),
        SESSION_COOKIE_HTTPONLY=True,
        SESSION_COOKIE_SAMESITE="Lax",
        # Also on whenever PUBLIC_URL or the request is https (study.extensions).
        SESSION_COOKIE_SECURE=os.environ.get("PROPCOMM_SECURE_COOKIES") == "1",
        WTF_CSRF_TIME_LIMIT=None,
        PUBLIC_URL=os.environ.get("PROPCOMM_PUBLIC_URL"),
        PROXY_HOPS=os.environ.get("PROPCOMM_PROXY_HOPS", "0"),
    )


def create_app(test_config: dict[str, Any] | None = None) -> Flask:
    """Build the study platform application."""
    from planner.common.instance import instance_dir
    from study import i18n, landing
    from study.dashboard import auth
    from study.dashboard import views as dashboard
    from study.db import session_factory
    from study.extensions import csrf, limiter, login_manager, secure_cookies
    from study.lab import pages as lab
    from study.participant import api
    from study.participant import pages as participant
    from study.text_input import NoControlPaths
    from study.trial_types import blueprint as trial_types

    instance = instance_dir()
    app = Flask(__name__, instance_path=str(instance), instance_relative_config=True)
    app.config.from_mapping(_config_defaults())
    if test_config:
        app.config.update(test_config)
    if not app.config.get("SECRET_KEY"):
        app.config["SECRET_KEY"] = _secret_key(instance)
    app.config["CSP"] = _csp(app)
    app.config["PROXY_HOPS"] = hops = proxy_hops(app.config["PROXY_HOPS"])
    url = app.config["DATABASE_URL"]
    app.extensions["propcomm.sessions"] = session_factory(url)
    app.extensions["propcomm.read_sessions"] = session_factory(url, write=False)

    secure_cookies(app)
    csrf.init_app(app)
    limiter.init_app(app)
    login_manager.init_app(app)
    i18n.init_app(app)
    app.register_blueprint(api.bp)
    csrf.exempt(api.bp)  # token-in-path JSON API: no cookies, and non-JSON bodies get 415
    app.register_blueprint(participant.bp)
    app.register_blueprint(auth.bp)
    app.register_blueprint(dashboard.bp)
    app.register_blueprint(lab.bp)
    app.register_blueprint(trial_types)
    landing.init_app(app)
    _api_errors(app)
    app.after_request(lambda response: _with_security_headers(app, response))
    # The participant requests go to their own WSGI app (study.participant.api), which
    # sees the client's scheme and prefix too: ProxyFix wraps both.
    api.mount(app)
    # Outside both apps: no route looks a token, slug or key up with a control character.
    app.wsgi_app = NoControlPaths(  # type: ignore[method-assign]
        app.wsgi_app, app.config, security_headers)
    if hops:
        # Behind N proxies the client is the Nth address from the right of X-Forwarded-For;
        # anything further left was sent by the client and is not trusted.
        app.wsgi_app = ProxyFix(  # type: ignore[method-assign]
            app.wsgi_app, x_for=hops, x_proto=hops, x_host=hops, x_port=hops, x_prefix=hops
        )

    @app.get("/healthz")
    def healthz() -> ResponseReturnValue:
        return jsonify(ok=True)

    return app
