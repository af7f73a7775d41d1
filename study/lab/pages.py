"""Lab pages: the experimenter's console, the participant's tablet and the display.

The three pages keep in step by short polling of GET /lab/<key>/state
(docs/walkthrough.md says why not server-sent events); the rules live in study.lab.sessions.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from functools import wraps
from typing import Any

from flask import (
    Blueprint,
    abort,
    current_app,
    flash,
    jsonify,
    redirect,
    render_template,
    request,
    url_for,
)
from flask.typing import ResponseReturnValue
from flask_babel import gettext
from flask_login import current_user, login_required
from flask_wtf import FlaskForm
from flask_wtf.csrf import validate_csrf
from sqlalchemy.orm import Session
from wtforms import SelectField, StringField
from wtforms.fields.choices import SelectChoice
from wtforms.validators import Length, Optional, Regexp, ValidationError

from study import i18n
from study.access import may_see, owned_study
from study.db import transaction
from study.errors import NotFound, NotOpen, StudyFlowError
from study.extensions import csrf
from study.lab.demonstration import demonstration
from study.lab.sessions import (
    ANY_BASE,
    MAX_LABEL,
    MAX_NOTE_CHARS,
    LabError,
    clip_ended,
    close,
    closed_state,
    console_state,
    find_lab,
    notes_of,
    participant_label,
    performed,
    reopen,
    request_play,
    save_note,
    start,
    state_of,
)
from study.languages import LANGUAGE_NAMES, LANGUAGES
from study.models import LabSession
from study.participant import service
from study.schemas import MAX_TEXT
from study.trial_types import trial_type

bp = Blueprint("lab", __name__, url_prefix="/lab")


#: A note's request body may carry every character JSON-escaped (6 bytes each).
NOTE_BODY_BYTES = MAX_NOTE_CHARS * 6 + 1024


@bp.errorhandler(LabError)
def _lab_error(error: LabError) -> ResponseReturnValue:
    """Answer a refused lab request as JSON; nothing was stored."""
    return jsonify(error.payload), error.status


class StartLabForm(FlaskForm):
    """The dashboard's "Start lab session" form: an optional label and the tablet's language."""

    label = StringField(
        "Participant label (optional; blank: one is made up)",
        validators=[Optional(), Length(max=MAX_LABEL),
                    Regexp(r"^[A-Za-z0-9._-]+$",
                           message="use letters, digits, '.', '_' or '-' only")],
    )
    language = SelectField(
        "Tablet language",
        choices=[SelectChoice("", "the study's language"),
                 *(SelectChoice(code, LANGUAGE_NAMES.get(code, code)) for code in LANGUAGES)],
        validators=[Optional()],
    )


def _who() -> str | None:
    """Return the logged-in experimenter's email."""
    return getattr(current_user, "email", None)


def experimenter_json(
    view: Callable[..., ResponseReturnValue],
) -> Callable[..., ResponseReturnValue]:
    """Refuse a console request without a login with a JSON 401, not the login page."""
    # login_required would redirect to the login form, which fetch() follows to a 200 HTML
    # page: the console would take an unsaved note for a saved one.
    @wraps(view)
    def checked(*args: Any, **kwargs: Any) -> ResponseReturnValue:
        if not current_user.is_authenticated:
            raise LabError(401, "you are logged out: log in again in another tab (this page "
                                "keeps what you typed) and retry; nothing was saved",
                           field="login")
        return view(*args, **kwargs)

    return checked


def _check_csrf() -> None:
    """Refuse a lab POST whose X-CSRFToken header is missing or wrong."""
    try:
        validate_csrf(request.headers.get("X-CSRFToken", ""))
    except ValidationError as exc:
        raise LabError(400, f"missing or wrong CSRF token ({exc}); reload the page",
                       field="csrf_token") from None


def _json() -> dict[str, Any]:
    """Return the request's JSON object (an empty one for an empty body)."""
    if not request.get_data(cache=True):
        return {}
    if request.mimetype != "application/json":
        raise LabError(415, "send the body as application/json")
    try:
        body = json.loads(request.get_data(cache=True))
    except ValueError as exc:
        raise LabError(400, f"body is not valid JSON: {exc}") from exc
    if not isinstance(body, dict):
        raise LabError(422, "the body must be a JSON object")
    return body


@bp.errorhandler(StudyFlowError)
def _flow_error(error: StudyFlowError) -> ResponseReturnValue:
    """Answer a domain error of the participant's progress as the API does."""
    from study.participant.api import status_of

    return jsonify(error.payload), status_of(error)


@bp.post("/studies/<slug>/start")
@login_required
def start_session(slug: str) -> ResponseReturnValue:
    """Start (or resume) a lab session from the study's dashboard page."""
    form = StartLabForm()
    if not form.validate_on_submit():
        if "csrf_token" in form.errors:
            abort(400)
        problems = "; ".join(f"{getattr(form, name).label.text}: {', '.join(errs)}"
                             for name, errs in form.errors.items())
        flash(f"No lab session started: {problems}", "error")
        return redirect(url_for("dashboard.study_page", slug=slug))
    try:
        with transaction() as session:
            owned_study(session, slug, current_user)  # someone else's study: 404
            lab, created = start(session, slug, form.label.data, _who(),
                                 language=form.language.data or None)
            key, label, closed = lab.key, participant_label(lab.participant), lab.closed_at
    except NotOpen:
        flash("No lab session started: the study is closed; open it first.", "error")
        return redirect(url_for("dashboard.study_page", slug=slug))
    except NotFound:
        abort(404)
    except StudyFlowError as exc:
        flash(f"No lab session started: {exc.error}", "error")
        return redirect(url_for("dashboard.study_page", slug=slug))
    except LabError as exc:
        flash(f"No lab session started: {exc.payload['error']}", "error")
        return redirect(url_for("dashboard.study_page", slug=slug))
    if closed is not None:
        # The label's session is over: say so, and how to go on, rather than "resumed".
        flash(f"The lab session for {label} was closed at {closed:%H:%M}: reopen it below "
              "(\"Reopen lab session\") to go on with it, or start a new session with "
              "another label.", "error")
    else:
        flash(f"Lab session for {label} {'started' if created else 'resumed'}.", "info")
    return redirect(url_for("lab.console", key=key))


def _page_or_404(session: Session, key: str) -> LabSession:
    """Return the lab session of a page's key, or the 404 page."""
    try:
        return find_lab(session, key)
    except LabError:
        abort(404)


def _owned(session: Session, key: str, lock: bool = False) -> LabSession:
    """Return the lab session of a console's key if the experimenter may see its study (404)."""
    lab = find_lab(session, key, lock=lock)
    # The same answer as an unknown key, so keys of other experimenters' studies stay private.
    if not may_see(session, lab.participant.study, current_user):
        raise LabError(404, "unknown lab session key")
    return lab


@bp.get("/<key>/console")
@login_required
def console(key: str) -> ResponseReturnValue:
    """Show the experimenter's console (English): the next demonstration, progress, notes."""
    with transaction(write=False) as session:
        try:
            lab = _owned(session, key)
        except LabError:
            abort(404)
        participant = lab.participant
        study = participant.study
        demos = [demonstration(study, t) for t in service.trials_of(participant)]
        notes = {n.question_index: n for n in notes_of(session, participant)}
        return render_template(
            "lab/console.html", lab=lab, study=study, participant=participant,
            label=participant_label(participant), demos=demos, notes=notes,
            state=console_state(session, lab), max_note=MAX_NOTE_CHARS,
            poll_ms=current_app.config.get("LAB_CONSOLE_POLL_MS", 1000),
            kind_name=trial_type(study.kind).name,
        )


@bp.get("/<key>/console.json")
@experimenter_json
def console_json(key: str) -> ResponseReturnValue:
    """Report what the console shows, which it polls."""
    with transaction(write=False) as session:
        return jsonify(console_state(session, _owned(session, key)))


@bp.get("/<key>/state")
def state(key: str) -> ResponseReturnValue:
    """Report the session's state to the tablet and the display (they poll it)."""
    with transaction(write=False) as session:
        lab = find_lab(session, key)
        # A closed session's key tells nothing more than that it has ended.
        return jsonify(closed_state() if lab.closed_at else state_of(session, lab))


def tablet_text(offer_groups: dict[str, list[str]] | None) -> dict[str, Any]:
    """Return the tablet script's words in the page's language."""
    return {
        # The session page's texts (post.js and the trial types' scripts read them too).
        **i18n.page_text(offer_groups),
        "watch": gettext("Please watch the robot."),
        "watch_note": gettext("The question unlocks when the demonstration is over."),
        "answer_now": gettext("Please answer now."),
        "demonstration_number": gettext("Demonstration %(number)s"),
        "lab_begin_failed": gettext("Could not start; please try again."),
    }


def _ended_page(lab: LabSession, display: bool = False) -> ResponseReturnValue:
    """Show a closed session's tablet or display: it has ended; no token, no clip."""
    i18n.use_language(lab.participant.language, lab.participant.study.language)
    return render_template(
        "lab/ended.html", lab=lab, display=display, language=i18n.page_language(),
        poll_ms=current_app.config.get("LAB_POLL_MS", 500) * 4,
    )


@bp.get("/<key>/tablet")
def tablet(key: str) -> ResponseReturnValue:
    """Show the participant's tablet: the session's steps, each trial locked until released."""
    from study.participant.pages import record_language

    with transaction(write=False) as session:
        lab = _page_or_404(session, key)
        if lab.closed_at is not None:
            return _ended_page(lab)
        participant = lab.participant
        study = participant.study
        # ?lang=, else the participant's recorded language, else the study's.
        i18n.use_language(participant.language, study.language)
        language = i18n.page_language()
        page = render_template(
            "lab/tablet.html", lab=lab, study=study, token=participant.token,
            trial_type=trial_type(study.kind), max_text=MAX_TEXT, language=language,
            post_max_bytes=current_app.config.get("POST_MAX_CONTENT_LENGTH")
            or current_app.config["MAX_CONTENT_LENGTH"],
            page_text=tablet_text(study.offer_groups),
            poll_ms=current_app.config.get("LAB_POLL_MS", 500),
        )
        changed = participant.language != language
        participant_id = participant.id
    if changed:
        record_language(participant_id, language)  # the export says what the participant saw
    return page


@bp.get("/<key>/display")
def display(key: str) -> ResponseReturnValue:
    """Show the second screen: it plays the current clip when asked and nothing else."""
    with transaction(write=False) as session:
        lab = _page_or_404(session, key)
        if lab.closed_at is not None:
            return _ended_page(lab, display=True)
        i18n.use_language(lab.participant.language, lab.participant.study.language)
        return render_template(
            "lab/display.html", lab=lab, language=i18n.page_language(),
            page_text={"error": gettext("The video could not be played.")},
            poll_ms=current_app.config.get("LAB_POLL_MS", 500),
        )


def _reply(session: Session, lab: LabSession, **extra: Any) -> ResponseReturnValue:
    """Answer a console or display action with the state after it."""
    session.flush()
    session.expire_all()
    lab = find_lab(session, lab.key)
    return jsonify({**state_of(session, lab), **extra})


#: A console action on its locked session; it returns what the reply adds to the state.
ConsoleAction = Callable[..., dict[str, Any]]


def console_action(act: ConsoleAction) -> Callable[..., ResponseReturnValue]:
    """Make `act(session, lab, **url_values)` a console POST answered with the state after it."""
    @wraps(act)
    def view(key: str, **url_values: Any) -> ResponseReturnValue:
        _check_csrf()
        with transaction() as session:
            lab = _owned(session, key, lock=True)
            return _reply(session, lab, **act(session, lab, **url_values))

    return view


@bp.post("/<key>/trials/<int:index>/performed")
@experimenter_json
@console_action
def performed_view(session: Session, lab: LabSession, index: int) -> dict[str, Any]:
    """Record "Performed on the robot" for trial `index`: it is released at once."""
    return {"changed": performed(session, lab, index, _who())}


@bp.post("/<key>/trials/<int:index>/play")
@experimenter_json
@console_action
def play_view(session: Session, lab: LabSession, index: int) -> dict[str, Any]:
    """Ask the display to play trial `index`'s clip; the trial opens when it has ended."""
    event = request_play(session, lab, index, _who())
    return {"changed": True, "play_id": event.id}


@bp.post("/<key>/trials/<int:index>/ended")
def ended_view(key: str, index: int) -> ResponseReturnValue:
    """Take the display's report that the clip it was asked to play has ended."""
    _check_csrf()
    body = _json()
    play = body.get("play")
    if not isinstance(play, int) or isinstance(play, bool):
        raise LabError(422, "play must be the id of the play request (an integer)", field="play")
    with transaction() as session:
        lab = find_lab(session, key, lock=True)
        changed = clip_ended(session, lab, index, play)
        return _reply(session, lab, changed=changed)


@bp.post("/<key>/notes/<int:question>")
@experimenter_json
def note_view(key: str, question: int) -> ResponseReturnValue:
    """Save the experimenter's note on one interview question."""
    # Notes may be long: this request alone may carry more than the app's 16 KiB.
    request.max_content_length = NOTE_BODY_BYTES
    _check_csrf()
    body = _json()
    if "text" not in body:
        raise LabError(422, "send the note as {\"text\": ...}", field="text")
    with transaction() as session:
        lab = _owned(session, key)
        note = save_note(session, lab, question, body["text"], _who(),
                         body.get("base", ANY_BASE))
        return jsonify(question=question, saved_at=note.updated_at.isoformat(),
                       characters=len(note.text))


@bp.post("/<key>/close")
@experimenter_json
@console_action
def close_view(session: Session, lab: LabSession) -> dict[str, Any]:
    """Close the lab session: its tablet and display say it has ended (notes stay editable)."""
    return {"closed_at": close(lab).isoformat()}


@bp.post("/<key>/reopen")
@experimenter_json
@console_action
def reopen_view(session: Session, lab: LabSession) -> dict[str, Any]:
    """Reopen a closed lab session: the tablet and display go on where it stopped."""
    reopen(lab)
    return {"closed_at": None}


# Every lab POST checks its CSRF token itself (_check_csrf), after the note endpoint has
# raised its body limit: the app-wide check would read the body under the 16 KiB limit.
for _view in (performed_view, play_view, ended_view, note_view, close_view, reopen_view):
    csrf.exempt(_view)
