"""Lab sessions: release of trials, the state each page reads, interview notes.

One lab session wraps one participant: the participant answers on the
tablet through the ordinary API, and a trial opens only when the experimenter releases
it, either by pressing "Performed on the robot" or when the display reports that the clip
it was asked to play has ended.
"""

from __future__ import annotations

import secrets
from datetime import datetime
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from study.languages import LANGUAGES
from study.models import InterviewNote, LabEvent, LabSession, Participant, Study, utcnow
from study.participant import assignment, service
from study.participant.api import clip_url
from study.trial_types import answer_text

#: What a lab event records (LabEvent.event).
EVENTS = ("play_requested", "clip_ended", "performed", "released")
#: How a trial was released (LabEvent.how on a "released" event).
HOW = ("performed", "display")
#: The longest interview note per question, in characters.
MAX_NOTE_CHARS = 20_000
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


def new_lab_key() -> str:
    """Return a random url-safe key naming one lab session's pages."""
    return secrets.token_urlsafe(18)


def _generated_label() -> str:
    """Return a participant label for a lab session started without one."""
    return f"lab-{secrets.token_hex(3)}"


def start(
    session: Session, slug: str, label: str | None, created_by: str | None,
    language: str | None = None,
) -> tuple[LabSession, bool]:
    """Return the lab session of a label in a study (created, or the one it has); caller commits."""
    label = (label or "").strip() or _generated_label()
    if language is not None and language not in LANGUAGES:
        raise LabError(422, f"no catalogue for language {language!r} (shipped: "
                            f"{', '.join(LANGUAGES)})", field="language")
    # The same design rows, leases and resume as online participants.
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


def close(lab: LabSession) -> datetime:
    """Close a lab session (once): no more releases or plays; return when it was closed."""
    if lab.closed_at is None:
        lab.closed_at = utcnow()
    return lab.closed_at


def reopen(lab: LabSession) -> None:
    """Reopen a closed lab session: releases, plays and the tablet's pages work again."""
    lab.closed_at = None


def closed_state() -> dict[str, Any]:
    """Return what a closed session's key still tells the tablet and the display: that it ended."""
    return {"state": "closed", "closed": True}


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
