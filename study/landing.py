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
from flask_babel import gettext
from sqlalchemy import select
from werkzeug.exceptions import HTTPException

from study import i18n
from study.models import Participant, Study

bp = Blueprint("landing", __name__)

# A study link as people retype or paste it: /s/<slug>, maybe with slashes or the
# punctuation of the sentence it was copied from after it.
_STUDY_LINK = re.compile(r"^/s/(?P<slug>[^/]+?)[/.,;:!)\]]*$")
_SESSION_LINK = re.compile(r"^/p/(?P<token>[^/]+)/+$")


def N_(message: str) -> str:
    """Mark a message for the catalogue; it is translated when the page is rendered."""
    return message


@dataclass(frozen=True)
class ErrorPage:
    """What a person is told: a heading, what happened, and what to do next."""

    title: str
    happened: str
    todo: tuple[str, ...]

    def translated(self) -> ErrorPage:
        """Return the page in the request's language (texts outside the catalogue as they are)."""
        return ErrorPage(gettext(self.title), gettext(self.happened),
                         tuple(gettext(step) for step in self.todo))


STUDY_NOT_FOUND = ErrorPage(
    N_("We could not find this study"),
    N_("The link you followed does not lead to a study on this server. It may have been "
       "mistyped, or cut short when it was copied."),
    (
        N_("Open the link again from the invitation you received, copied whole (everything "
           "after /s/ belongs to it)."),
        N_("If it still does not work, contact the researcher who invited you. If a "
           "recruitment site such as Prolific sent you here, return there and report the problem."),
    ),
)
SESSION_NOT_FOUND = ErrorPage(
    N_("This session link is not valid"),
    N_("Addresses that start with /p/ belong to one person's session, and this one is not "
       "known here: it may be incomplete, or the session was removed."),
    (
        N_("To start or continue, open the study link from your invitation again (it starts "
           "with /s/); in the same browser it takes you back to where you were."),
        N_("If you had already finished, there is nothing more to do. If you are unsure, contact "
           "the researcher who invited you."),
    ),
)
STUDY_CLOSED = ErrorPage(
    N_("This study is closed"),
    N_("The study is not taking new participants at the moment: it may be full or finished. "
       "Opening this link recorded nothing about you."),
    (
        N_("If you had already started, go back to your session page (its address starts with "
           "/p/) to finish; your answers so far are kept."),
        N_("If a recruitment site such as Prolific sent you here, return the study there and "
           "say that it was closed; you do not need a completion code. Questions go to the "
           "researcher who invited you."),
    ),
)
PAGE_NOT_FOUND = ErrorPage(
    N_("Page not found"),
    N_("There is no page at this address."),
    (
        N_("If you are taking part in a study, open the link from your invitation again."),
        N_("If you run studies here, go to the experimenter login."),
    ),
)


def _generic(exc: HTTPException) -> ErrorPage:
    """Describe any other error in plain words."""
    code = exc.code or 500
    if code >= 500:
        return ErrorPage(
            N_("Something went wrong on our side"),
            N_("The server could not complete this request. Your earlier answers are kept."),
            (N_("Wait a moment and reload the page."),
             N_("If it keeps happening, contact the researcher who invited you.")),
        )
    if code == 429:
        return ErrorPage(
            N_("Too many requests"),
            N_("This address was asked for too often in a short time."),
            (N_("Wait a minute, then reload the page."),),
        )
    return ErrorPage(
        _TITLES.get(code, exc.name),
        N_("The server could not accept this request."),
        (N_("Go back and try again; if it keeps happening, contact the researcher who "
            "invited you."),),
    )


#: Headings of the other errors a person may meet (Werkzeug's names are English only).
_TITLES = {
    400: N_("The request could not be read"),
    403: N_("Access denied"),
    405: N_("This address does not accept that request"),
    410: N_("This page is gone"),
    413: N_("What was sent is too large"),
    415: N_("The request could not be read"),
}


def render_error(
    page: ErrorPage, status: int, headers: list[tuple[str, str]] | None = None
) -> ResponseReturnValue:
    """Render an error page with its HTTP status (and headers such as Allow or Retry-After)."""
    shown = page.translated()
    return render_template("errors/page.html", page=shown, status=status), status, headers or []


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
        i18n.use_language(study=study.language)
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
