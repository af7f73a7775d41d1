"""The landing page, the favicon, and the error pages people (not scripts) see."""

from __future__ import annotations

import re
from dataclasses import dataclass

from flask import (
    Blueprint,
    Flask,
    current_app,
    redirect,
    render_template,
    request,
    send_from_directory,
    url_for,
)
from flask.typing import ResponseReturnValue
from sqlalchemy import select
from werkzeug.exceptions import HTTPException

from study.models import Participant, Study

bp = Blueprint("landing", __name__)

# A study link as people retype or paste it: /s/<slug>, maybe with slashes or the
# punctuation of the sentence it was copied from after it.
_STUDY_LINK = re.compile(r"^/s/(?P<slug>[^/]+?)[/.,;:!)\]]*$")
_SESSION_LINK = re.compile(r"^/p/(?P<token>[^/]+)/+$")


@dataclass(frozen=True)
class ErrorPage:
    """What a person is told: a heading, what happened, and what to do next."""

    title: str
    happened: str
    todo: tuple[str, ...]


STUDY_NOT_FOUND = ErrorPage(
    "We could not find this study",
    "The link you followed does not lead to a study on this server. It may have been "
    "mistyped, or cut short when it was copied.",
    (
        "Open the link again from the invitation you received, copied whole (everything "
        "after /s/ belongs to it).",
        "If it still does not work, contact the researcher who invited you. If a "
        "recruitment site such as Prolific sent you here, return there and report the problem.",
    ),
)
SESSION_NOT_FOUND = ErrorPage(
    "This session link is not valid",
    "Addresses that start with /p/ belong to one person's session, and this one is not "
    "known here: it may be incomplete, or the session was removed.",
    (
        "To start or continue, open the study link from your invitation again (it starts "
        "with /s/); in the same browser it takes you back to where you were.",
        "If you had already finished, there is nothing more to do. If you are unsure, contact "
        "the researcher who invited you.",
    ),
)
STUDY_CLOSED = ErrorPage(
    "This study is closed",
    "The study is not taking new participants at the moment: it may be full or finished. "
    "Opening this link recorded nothing about you.",
    (
        "If you had already started, go back to your session page (its address starts with "
        "/p/) to finish; your answers so far are kept.",
        "If a recruitment site such as Prolific sent you here, return the study there and "
        "say that it was closed; you do not need a completion code. Questions go to the "
        "researcher who invited you.",
    ),
)
PAGE_NOT_FOUND = ErrorPage(
    "Page not found",
    "There is no page at this address.",
    (
        "If you are taking part in a study, open the link from your invitation again.",
        "If you run studies here, go to the experimenter login.",
    ),
)


def _generic(exc: HTTPException) -> ErrorPage:
    """Describe any other error in plain words."""
    code = exc.code or 500
    if code >= 500:
        return ErrorPage(
            "Something went wrong on our side",
            "The server could not complete this request. Your earlier answers are kept.",
            ("Wait a moment and reload the page.",
             "If it keeps happening, contact the researcher who invited you."),
        )
    if code == 429:
        return ErrorPage(
            "Too many requests",
            "This address was asked for too often in a short time.",
            ("Wait a minute, then reload the page.",),
        )
    return ErrorPage(
        exc.name,
        "The server could not accept this request.",
        ("Go back and try again; if it keeps happening, contact the researcher who invited you.",),
    )


def render_error(
    page: ErrorPage, status: int, headers: list[tuple[str, str]] | None = None
) -> ResponseReturnValue:
    """Render an error page with its HTTP status (and headers such as Allow or Retry-After)."""
    return render_template("errors/page.html", page=page, status=status), status, headers or []


def _redirect_keeping_query(location: str) -> ResponseReturnValue:
    """Redirect to a path, keeping the recruiter's ids and anything else in the query."""
    query = request.query_string.decode("latin-1")
    return redirect(f"{location}?{query}" if query else location, code=302)


def _study_by_slug(slug: str) -> Study | None:
    """Return the study with exactly this slug, if any."""
    factory = current_app.extensions["propcomm.read_sessions"]
    with factory() as session:
        return session.scalars(select(Study).where(Study.slug == slug)).first()


def _token_known(token: str) -> bool:
    """Return whether a participant token exists."""
    factory = current_app.extensions["propcomm.read_sessions"]
    with factory() as session:
        found = session.scalar(select(Participant.id).where(Participant.token == token))
    return found is not None


def not_found_page() -> ResponseReturnValue:
    """Answer a 404 for a person: redirect a recognisable study link, else explain."""
    study_link = _STUDY_LINK.match(request.path)
    if study_link:
        # Slugs are lower-case by construction, so the lower-cased slug is the only
        # candidate: the redirect is never a guess between studies.
        slug = study_link["slug"].lower()
        if _study_by_slug(slug) is not None and request.path != f"/s/{slug}":
            return _redirect_keeping_query(url_for("participant.join_page", slug=slug))
        return render_error(STUDY_NOT_FOUND, 404)
    if request.path.startswith("/p/"):
        session_link = _SESSION_LINK.match(request.path)
        if session_link and _token_known(session_link["token"]):
            return _redirect_keeping_query(
                url_for("participant.session_page", token=session_link["token"])
            )
        return render_error(SESSION_NOT_FOUND, 404)
    return render_error(PAGE_NOT_FOUND, 404)


def error_page(exc: HTTPException) -> ResponseReturnValue:
    """Answer an HTTP error on a page people open (API paths answer JSON elsewhere)."""
    if exc.code is None or exc.code < 400:
        return exc  # redirects raised as exceptions are not errors
    if exc.code == 404:
        return not_found_page()
    # Keep what the exception says beyond its body: Allow on a 405, Retry-After on a 429.
    kept = [(k, v) for k, v in exc.get_headers() if k.lower() != "content-type"]
    return render_error(_generic(exc), exc.code, kept)


@bp.before_app_request
def _closed_study_page() -> ResponseReturnValue | None:
    """Show the closed page instead of a join page nobody can use."""
    if request.endpoint != "participant.join_page" or not request.view_args:
        return None
    study = _study_by_slug(str(request.view_args.get("slug", "")))
    if study is not None and study.state != "open":
        return render_error(STUDY_CLOSED, 403)
    return None


@bp.get("/")
def index() -> ResponseReturnValue:
    """Say what this server is, for experimenters and for participants without a link."""
    return render_template("landing.html")


@bp.get("/favicon.ico")
def favicon() -> ResponseReturnValue:
    """Serve the site icon browsers ask for on every page."""
    return send_from_directory(
        current_app.static_folder or "static", "favicon.ico", mimetype="image/vnd.microsoft.icon",
        max_age=86400,
    )


def init_app(app: Flask) -> None:
    """Register the landing page and favicon routes."""
    app.register_blueprint(bp)
