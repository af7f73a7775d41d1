"""Lab sessions: the experimenter's console, the participant's tablet and the display.

One lab session wraps one participant (CONTRACTS5 L1): the participant answers on the
tablet through the ordinary API, and a trial opens only when the experimenter releases
it, either by pressing "Performed on the robot" or when the display reports that the clip
it was asked to play has ended. The three pages keep in step by short polling of
GET /lab/<key>/state (docs/walkthrough.md says why not server-sent events).
"""

from __future__ import annotations

import json
import secrets
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime
from functools import wraps
from pathlib import Path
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
from sqlalchemy import select
from sqlalchemy.orm import Session
from wtforms import SelectField, StringField
from wtforms.fields.choices import SelectChoice
from wtforms.validators import Length, Optional, Regexp, ValidationError

from study import assignment, i18n, service
from study.api import clip_url, transaction
from study.design import Trial
from study.design_cache import design_of
from study.errors import NotFound, NotOpen, StudyFlowError
from study.extensions import csrf
from study.languages import LANGUAGE_NAMES, LANGUAGES
from study.models import InterviewNote, LabEvent, LabSession, Participant, Study, utcnow
from study.schemas import MAX_TEXT
from study.trial_types import answer_text, trial_type

bp = Blueprint("lab", __name__, url_prefix="/lab")

#: What a lab event records (LabEvent.event).
EVENTS = ("play_requested", "clip_ended", "performed", "released")
#: How a trial was released (LabEvent.how on a "released" event).
HOW = ("performed", "display")
#: The longest interview note per question, in characters.
MAX_NOTE_CHARS = 20_000
#: A note's request body may carry every character JSON-escaped (6 bytes each).
NOTE_BODY_BYTES = MAX_NOTE_CHARS * 6 + 1024
#: The longest participant label (Participant.external_id holds 128).
MAX_LABEL = 64
#: Who a display's report is recorded as.
DISPLAY = "display"


class LabError(Exception):
    """A lab request that cannot be carried out, with its HTTP status and what it names."""

    def __init__(self, status: int, error: str, **extra: Any) -> None:
        super().__init__(error)
        self.status = status
        self.payload: dict[str, Any] = {"error": error, **extra}


@bp.errorhandler(LabError)
def _lab_error(error: LabError) -> ResponseReturnValue:
    """Answer a refused lab request as JSON; nothing was stored."""
    return jsonify(error.payload), error.status


def new_lab_key() -> str:
    """Return a random url-safe key naming one lab session's pages."""
    return secrets.token_urlsafe(18)


def _generated_label() -> str:
    """Return a participant label for a lab session started without one."""
    return f"lab-{secrets.token_hex(3)}"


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


def start(
    session: Session, slug: str, label: str | None, created_by: str | None,
    language: str | None = None,
) -> tuple[LabSession, bool]:
    """Return the lab session of a label in a study (created, or the one it has); caller commits."""
    label = (label or "").strip() or _generated_label()
    if language is not None and language not in LANGUAGES:
        raise LabError(422, f"no catalogue for language {language!r} (shipped: "
                            f"{', '.join(LANGUAGES)})", field="language")
    # The same design rows, leases and resume as online participants (CONTRACTS5 L1).
    participant, _created = assignment.join(session, slug, label, lab=True, language=language)
    if not participant.lab:
        raise LabError(409, f"{label!r} is already the id of an online participant of this "
                            "study; choose another label", field="label")
    known = session.scalars(
        select(LabSession).where(LabSession.participant_id == participant.id)
    ).first()
    if known is not None:
        return known, False
    lab = LabSession(key=new_lab_key(), study_id=participant.study_id,
                     participant_id=participant.id, created_by=created_by,
                     created_at=utcnow())
    session.add(lab)
    session.flush()
    return lab, True


def find_lab(session: Session, key: str, lock: bool = False) -> LabSession:
    """Return the lab session of a key, or answer 404."""
    query = select(LabSession).where(LabSession.key == key)
    lab = session.scalars(query.with_for_update() if lock else query).first()
    if lab is None:
        raise LabError(404, "unknown lab session key")
    return lab


def lab_sessions(session: Session, study: Study) -> list[LabSession]:
    """Return a study's lab sessions, newest first."""
    return list(session.scalars(
        select(LabSession).where(LabSession.study_id == study.id)
        .order_by(LabSession.created_at.desc(), LabSession.id.desc())
    ))


# --- what each page is told --------------------------------------------------------------

def _events_of(session: Session, lab: LabSession, index: int | None = None) -> list[LabEvent]:
    """Return the lab session's events (of one trial), oldest first."""
    query = select(LabEvent).where(LabEvent.lab_session_id == lab.id)
    if index is not None:
        query = query.where(LabEvent.trial_index == index)
    return list(session.scalars(query.order_by(LabEvent.id)))


def _pending_play(events: list[LabEvent]) -> LabEvent | None:
    """Return the last play request of a trial that no clip end has answered yet."""
    last_play = next((e for e in reversed(events) if e.event == "play_requested"), None)
    if last_play is None:
        return None
    ended = any(e.event == "clip_ended" and e.id > last_play.id for e in events)
    return None if ended else last_play


def _current_index(participant: Participant) -> int | None:
    """Return the index of the participant's next trial, None outside the trials."""
    return participant.answered if participant.state == "trials" else None


def state_of(session: Session, lab: LabSession, now: datetime | None = None) -> dict[str, Any]:
    """Return the session's state as the tablet and the display read it (no condition named)."""
    now = now or utcnow()
    participant = lab.participant
    study = participant.study
    index = _current_index(participant)
    body: dict[str, Any] = {
        "state": participant.state,
        "trial_count": study.trial_count,
        "next_index": participant.answered,
        "trial_index": index,
        "released": False,
        "released_ago_ms": None,
        "play": None,
        "closed": lab.closed_at is not None,
    }
    if index is None:
        return body
    since = service.served_at(participant, index)
    if since is not None:
        body["released"] = True
        # The tablet measures reaction time from the release itself, not from when its
        # poll happened to see it: it subtracts this from its own clock.
        body["released_ago_ms"] = max(0, int((now - since).total_seconds() * 1000))
    pending = _pending_play(_events_of(session, lab, index))
    if pending is not None:
        trial = service.trials_of(participant)[index]
        # The display gets the clip by the study's opaque public name only.
        body["play"] = {"id": pending.id, "clip_url": clip_url(study, trial.clip_id)}
    return body


@dataclass(frozen=True)
class PlanStep:
    """One row of a demonstration's plan as the console lists it."""

    element: str
    stage: str
    repetitions: int | None
    duration_s: float | None
    subgoals: str


@dataclass(frozen=True)
class Demonstration:
    """What the console shows the experimenter about one trial's demonstration."""

    index: int
    clip_id: str
    kind: str
    property: str
    time_ratio: float | None
    element: str | None
    repetitions: int | None
    duration_s: float | None
    plan_duration_s: float | None
    time_limit_s: float | None
    utility: float | None
    steps: tuple[PlanStep, ...]
    catch_instruction: str | None
    source: str
    #: The play_motion2 motion `propcomm export motion` writes for it (what the robot plays).
    motion_name: str | None = None


def motion_name(trial: Trial) -> str | None:
    """Return the play_motion2 motion name `propcomm export motion` gives a trial's motion."""
    # The same rule as sim.export_motion.motion_key (a test checks they agree); sim itself
    # is not imported here, since the study server never needs the simulator.
    def key(text: str) -> str:
        return "propcomm_" + "_".join("".join(c if c.isalnum() else " " for c in text.lower())
                                      .split())

    if trial.time_ratio is not None:
        return key(f"{trial.property} ratio {trial.time_ratio:g}")
    if trial.element:
        return key(f"{trial.element} r{trial.repetitions or 1}")
    return None


_manifest_clips: dict[tuple[str, int], dict[str, dict[str, Any]]] = {}


def _manifest_records(path: str) -> dict[str, dict[str, Any]]:
    """Return the clip records of a manifest file by id (empty if it cannot be read)."""
    try:
        stamp = Path(path).stat().st_mtime_ns
    except OSError:
        return {}
    key = (path, stamp)
    found = _manifest_clips.get(key)
    if found is None:
        try:
            data = json.loads(Path(path).read_text(encoding="utf-8"))
            found = {str(c["id"]): c for c in data.get("clips", []) if isinstance(c, dict)}
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            found = {}
        if len(_manifest_clips) > 32:
            _manifest_clips.clear()
        _manifest_clips[key] = found
    return found


def _subgoal_names(raw: Any) -> str:
    """Return a plan element's or a motion's sub-goal pose names, in order, as one line."""
    if isinstance(raw, list):
        return ", ".join(str(g.get("name", g)) if isinstance(g, dict) else str(g) for g in raw)
    if isinstance(raw, dict):  # the catalogue's {"enter": [...], "cycle": [...], "exit": [...]}
        parts = [f"{part}: {', '.join(map(str, raw.get(part) or []))}"
                 for part in ("enter", "cycle", "exit") if raw.get(part)]
        return "; ".join(parts)
    return ""


def _motion_step(element: str, repetitions: int | None, duration: float | None) -> PlanStep:
    """Return the catalogue's stage and sub-goals of a rated key element."""
    try:
        from planner.catalogue import load_catalogue

        motion = load_catalogue().motion(element)
    except (ValueError, OSError):
        return PlanStep(element, "", repetitions, duration, "")
    goals = motion.subgoals
    names = {"enter": list(goals.enter), "cycle": list(goals.cycle), "exit": list(goals.exit)}
    return PlanStep(element, motion.stage, repetitions, duration, _subgoal_names(names))


def _float(value: Any) -> float | None:
    """Return a number from a record, None when it has none."""
    try:
        return None if value is None else float(value)
    except (TypeError, ValueError):
        return None


def demonstration(study: Study, trial: Trial) -> Demonstration:
    """Describe the demonstration of one trial from the study's clip record and the manifest."""
    record = design_of(study).clip(trial.clip_id) or {}
    # The study stores only a clip's condition; the plan (elements, sub-goals) is in the
    # manifest file beside the clips, when it is still there.
    full = _manifest_records(study.manifest_path).get(trial.clip_id, {})
    plan = full.get("plan") if isinstance(full.get("plan"), dict) else None
    steps: list[PlanStep] = []
    if plan and isinstance(plan.get("elements"), list):
        for e in plan["elements"]:
            if isinstance(e, dict):
                steps.append(PlanStep(
                    str(e.get("element") or e.get("motion") or "?"), str(e.get("stage") or ""),
                    e.get("repetitions"), _float(e.get("duration_s")),
                    _subgoal_names(e.get("subgoals")),
                ))
    elif trial.element:
        steps.append(_motion_step(trial.element, trial.repetitions, None))
    source = ("the clip manifest's plan" if steps and plan else
              "the catalogue (the manifest carries no plan)" if steps else
              "the study's clip record (the manifest carries no plan)")
    return Demonstration(
        index=trial.index, clip_id=trial.clip_id, kind=trial.kind, property=trial.property,
        time_ratio=trial.time_ratio, element=trial.element, repetitions=trial.repetitions,
        duration_s=_float(record.get("duration_s")),
        plan_duration_s=_float(plan.get("duration_s")) if plan else None,
        time_limit_s=_float(plan.get("time_limit_s")) if plan else None,
        utility=_float(plan.get("utility")) if plan else None,
        steps=tuple(steps), catch_instruction=trial.catch_instruction, source=source,
        motion_name=motion_name(trial),
    )


def _release_of(events: list[LabEvent]) -> dict[int, LabEvent]:
    """Return each trial's release event by trial index."""
    return {e.trial_index: e for e in events if e.event == "released"}


def console_state(session: Session, lab: LabSession) -> dict[str, Any]:
    """Return what the console polls: the shared state, progress, notes and, at the end, answers."""
    participant = lab.participant
    body = state_of(session, lab)
    events = _events_of(session, lab)
    releases = _release_of(events)
    index = body["trial_index"]
    plays = [e for e in events if e.event == "play_requested" and e.trial_index == index]
    ended = [e for e in events if e.event == "clip_ended" and e.trial_index == index]
    release = releases.get(index) if index is not None else None
    body.update({
        "participant": participant_label(participant),
        "answered": participant.answered,
        "plays": len(plays),
        "clip_ends": len(ended),
        "released_how": release.how if release else None,
        "released_at": release.at.isoformat() if release else None,
        "released_trials": len(releases),
        # The answers stay hidden until every trial is answered (docs/walkthrough.md).
        "answers": None,
        "notes": {str(n.question_index): {"text": n.text, "updated_at": n.updated_at.isoformat()}
                  for n in notes_of(session, participant)},
    })
    if participant.trials_completed_at is not None:
        body["answers"] = [
            {"trial_index": r.trial_index, "clip_id": r.clip_id, "property": r.shown_property,
             "time_ratio": r.time_ratio, "element": r.element, "repetitions": r.repetitions,
             "answer": answer_text(r), "rt_ms": r.rt_ms,
             "how": releases[r.trial_index].how if r.trial_index in releases else None}
            for r in participant.responses
        ]
    return body


def participant_label(participant: Participant) -> str:
    """Return a participant's opaque export id (as study.export names them)."""
    from study.export import participant_label as label

    return label(participant)


def notes_of(session: Session, participant: Participant) -> list[InterviewNote]:
    """Return a participant's interview notes by question."""
    return list(session.scalars(
        select(InterviewNote).where(InterviewNote.participant_id == participant.id)
        .order_by(InterviewNote.question_index)
    ))


# --- what the console and the display change -----------------------------------------------

def _check_next(lab: LabSession, participant: Participant, index: int) -> None:
    """Refuse to act on a trial that is not the participant's next one (409)."""
    if lab.closed_at is not None:
        raise LabError(409, "this lab session is closed", state=participant.state)
    state = participant.state
    if state in ("post", "done"):
        raise LabError(409, f"every trial is answered; the participant is at the {state} step",
                       state=state, expected_index=None)
    if state != "trials":
        raise LabError(
            409, f"the participant is at the {state} step: trial {index} can be released "
                 "once the tablet shows it", state=state, expected_index=0)
    expected = participant.answered
    if index != expected:
        raise LabError(
            409, f"trial {index} is not the next one: the next demonstration is trial "
                 f"{expected} ({expected + 1} of {participant.study.trial_count})",
            state=state, expected_index=expected)


def _locked_next(session: Session, lab: LabSession, index: int) -> Participant:
    """Lock the session's participant, read afresh, and refuse unless `index` is its next trial."""
    # populate_existing: the participant may already be loaded (lab.participant) from
    # before the lock waited for an answer; its stale progress would misjudge the trial.
    participant = session.scalars(
        select(Participant).where(Participant.id == lab.participant_id)
        .with_for_update(of=Participant).execution_options(populate_existing=True)
    ).one()
    _check_next(lab, participant, index)
    return participant


def _released(
    session: Session, lab: LabSession, participant: Participant, index: int, how: str,
    by: str | None, now: datetime,
) -> bool:
    """Serve a checked, locked trial and record how; False if it already was."""
    if service.served_at(participant, index) is not None:
        return False
    service.release(session, participant.id, index, now)
    session.add(LabEvent(lab_session_id=lab.id, trial_index=index, event="released",
                         how=how, by=by, at=now))
    return True


def release(
    session: Session, lab: LabSession, index: int, how: str, by: str | None,
    now: datetime | None = None,
) -> bool:
    """Release trial `index` (serve it: answers are accepted); False if it already was."""
    if how not in HOW:
        raise ValueError(f"how must be one of {', '.join(HOW)}, not {how!r}")
    participant = _locked_next(session, lab, index)
    return _released(session, lab, participant, index, how, by, now or utcnow())


def performed(session: Session, lab: LabSession, index: int, by: str | None) -> bool:
    """Record that the robot performed trial `index` and release it at once."""
    participant = _locked_next(session, lab, index)
    if service.served_at(participant, index) is not None:
        return False  # a second press changes nothing
    now = utcnow()
    session.add(LabEvent(lab_session_id=lab.id, trial_index=index, event="performed",
                         by=by, at=now))
    return _released(session, lab, participant, index, "performed", by, now)


def request_play(session: Session, lab: LabSession, index: int, by: str | None) -> LabEvent:
    """Ask the display to play trial `index`'s clip (again, after a release)."""
    _locked_next(session, lab, index)
    event = LabEvent(lab_session_id=lab.id, trial_index=index, event="play_requested",
                     by=by, at=utcnow())
    session.add(event)
    session.flush()
    return event


def clip_ended(session: Session, lab: LabSession, index: int, play_id: int) -> bool:
    """Record the display's report that a requested clip ended; release the trial."""
    participant = _locked_next(session, lab, index)
    events = _events_of(session, lab, index)
    asked = next((e for e in events if e.id == play_id and e.event == "play_requested"), None)
    if asked is None:
        raise LabError(409, f"no play request {play_id} for trial {index}", field="play")
    if any(e.event == "clip_ended" and e.id > asked.id for e in events):
        return False  # a reload reported the same end again
    now = utcnow()
    # The display's report is anonymous (the key is its only credential, and the tablet
    # has the key too): an end sooner than the clip could have played is not believed, as
    # the online answer path's viewing rule would not believe it either.
    trial = service.trials_of(participant)[index]
    wait_ms = service.answerable_in_ms(participant.study, trial, asked.at, now)
    if wait_ms > 0:
        raise LabError(409, f"the clip of play request {play_id} cannot have ended yet: it "
                            f"lasts {service.clip_duration(participant.study, trial):g} s "
                            f"(wait {wait_ms} ms more); nothing was released", field="play")
    session.add(LabEvent(lab_session_id=lab.id, trial_index=index, event="clip_ended",
                         by=DISPLAY, at=now))
    return _released(session, lab, participant, index, "display", DISPLAY, now)


#: A save that does not say which version of the note it replaces (it replaces any).
ANY_BASE = object()


def _base_time(base: Any) -> datetime | None:
    """Return the save time a note's `base` names (None: the console saw no note)."""
    if base is None:
        return None
    if isinstance(base, str):
        try:
            return datetime.fromisoformat(base)
        except ValueError:
            pass
    raise LabError(422, "base must be null or the saved_at of the note this text replaces",
                   field="base")


def save_note(
    session: Session, lab: LabSession, question: int, text: Any, by: str | None,
    base: Any = ANY_BASE,
) -> InterviewNote:
    """Store the experimenter's note on one interview question (replacing the last one)."""
    questions = lab.participant.study.interview_questions or []
    if not 0 <= question < len(questions):
        raise LabError(404, f"the study has no interview question {question} (it has "
                            f"{len(questions)})", field="question")
    if not isinstance(text, str):
        raise LabError(422, "text must be a string", field="text")
    if len(text) > MAX_NOTE_CHARS:
        raise LabError(422, f"a note may have at most {MAX_NOTE_CHARS:,} characters, this one "
                            f"has {len(text):,}; nothing was saved", field="text")
    note = session.scalars(
        select(InterviewNote).where(InterviewNote.participant_id == lab.participant_id,
                                    InterviewNote.question_index == question)
        .with_for_update()
    ).first()
    # `base` is the saved_at the console last saw (None: no note): a note another console,
    # or a later request of this one, saved meanwhile is never overwritten by older text.
    if base is not ANY_BASE and (note.updated_at if note else None) != _base_time(base):
        raise LabError(
            409, "this note was saved meanwhile (in another console, or by a later save): "
                 "nothing was saved; copy your text and reload the page to see the saved one",
            field="base", text=note.text if note else None,
            saved_at=note.updated_at.isoformat() if note else None)
    if note is None:
        note = InterviewNote(participant_id=lab.participant_id, question_index=question)
        session.add(note)
    note.text, note.updated_by, note.updated_at = text, by, utcnow()
    session.flush()
    return note


# --- routes ---------------------------------------------------------------------------------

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
    from study.api import status_of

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
            lab, created = start(session, slug, form.label.data, _who(),
                                 language=form.language.data or None)
            key, label = lab.key, participant_label(lab.participant)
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
    flash(f"Lab session for {label} {'started' if created else 'resumed'}.", "info")
    return redirect(url_for("lab.console", key=key))


def _page_or_404(session: Session, key: str) -> LabSession:
    """Return the lab session of a page's key, or the 404 page."""
    try:
        return find_lab(session, key)
    except LabError:
        abort(404)


@bp.get("/<key>/console")
@login_required
def console(key: str) -> ResponseReturnValue:
    """Show the experimenter's console (English): the next demonstration, progress, notes."""
    with transaction(write=False) as session:
        lab = _page_or_404(session, key)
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
        return jsonify(console_state(session, find_lab(session, key)))


@bp.get("/<key>/state")
def state(key: str) -> ResponseReturnValue:
    """Report the session's state to the tablet and the display (they poll it)."""
    with transaction(write=False) as session:
        return jsonify(state_of(session, find_lab(session, key)))


def tablet_text(offer_groups: dict[str, list[str]] | None) -> dict[str, Any]:
    """Return the tablet script's words in the page's language (CONTRACTS5 L3)."""
    return {
        # The session page's texts (post.js and the trial types' scripts read them too).
        **i18n.page_text(offer_groups),
        "watch": gettext("Please watch the robot."),
        "watch_note": gettext("The question unlocks when the demonstration is over."),
        "answer_now": gettext("Please answer now."),
        "demonstration_number": gettext("Demonstration %(number)s"),
        "lab_begin_failed": gettext("Could not start; please try again."),
    }


@bp.get("/<key>/tablet")
def tablet(key: str) -> ResponseReturnValue:
    """Show the participant's tablet: the session's steps, each trial locked until released."""
    from study.participant import record_language

    with transaction(write=False) as session:
        lab = _page_or_404(session, key)
        participant = lab.participant
        study = participant.study
        # ?lang=, else the participant's recorded language, else the study's (CONTRACTS5 L6).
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


@bp.post("/<key>/trials/<int:index>/performed")
@experimenter_json
def performed_view(key: str, index: int) -> ResponseReturnValue:
    """Record "Performed on the robot" for trial `index`: it is released at once."""
    _check_csrf()
    with transaction() as session:
        lab = find_lab(session, key, lock=True)
        changed = performed(session, lab, index, _who())
        return _reply(session, lab, changed=changed)


@bp.post("/<key>/trials/<int:index>/play")
@experimenter_json
def play_view(key: str, index: int) -> ResponseReturnValue:
    """Ask the display to play trial `index`'s clip; the trial opens when it has ended."""
    _check_csrf()
    with transaction() as session:
        lab = find_lab(session, key, lock=True)
        event = request_play(session, lab, index, _who())
        return _reply(session, lab, changed=True, play_id=event.id)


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
        lab = find_lab(session, key)
        note = save_note(session, lab, question, body["text"], _who(),
                         body.get("base", ANY_BASE))
        return jsonify(question=question, saved_at=note.updated_at.isoformat(),
                       characters=len(note.text))


@bp.post("/<key>/close")
@experimenter_json
def close_view(key: str) -> ResponseReturnValue:
    """Close the lab session: no more releases or plays (notes stay editable)."""
    _check_csrf()
    with transaction() as session:
        lab = find_lab(session, key, lock=True)
        if lab.closed_at is None:
            lab.closed_at = utcnow()
        return _reply(session, lab, closed_at=lab.closed_at.isoformat())


# Every lab POST checks its CSRF token itself (_check_csrf), after the note endpoint has
# raised its body limit: the app-wide check would read the body under the 16 KiB limit.
for _view in (performed_view, play_view, ended_view, note_view, close_view):
    csrf.exempt(_view)
