"""Tidy long-form export of a study's answers and settings (what the analysis reads)."""

from __future__ import annotations

import hashlib
import json
from datetime import datetime
from pathlib import Path
from typing import Any

import pandas as pd
from sqlalchemy import JSON, Boolean, DateTime, Integer, Table, select
from sqlalchemy.orm import Session

from planner.common.files import write_json
from study.db import session_factory
from study.models import InterviewNote, LabEvent, LabSession, Participant, Response, Study, utcnow
from study.participant.service import VIEWING_TOLERANCE_S
from study.stimuli import stimulus_map
from study.studies import exclusion_policy_of, find_study
from study.trial_types import TRIAL_TYPES, trial_type

#: Kind and schema version of the study settings file (study.json).
STUDY_EXPORT_KIND, STUDY_EXPORT_SCHEMA = "propcomm.study-export", 1
# New columns go last: readers accept extra trailing columns (docs/formats.md).
TRIAL_COLUMNS = [
    "trial_index", "rt_ms", "watched_fraction", "replays", "clip_id", "answered_at",
    "playback_errors", "served_at", "catch_expected", "simulated",
]
#: The columns of each trial type's answer file, by file name (e.g. "ratings").
ANSWER_COLUMNS: dict[str, list[str]] = {
    kind.export_name: [
        "participant", *kind.leading_trial_columns, *(c.name for c in kind.columns),
        *(c for c in TRIAL_COLUMNS if c not in kind.leading_trial_columns),
    ]
    for kind in TRIAL_TYPES.values()
}
RATING_COLUMNS = ANSWER_COLUMNS["ratings"]
RECOGNITION_COLUMNS = ANSWER_COLUMNS["recognition"]
_PARTICIPANTS: Table = Participant.__table__  # type: ignore[assignment]
#: Participant columns participants.csv leaves out, each for a reason: the opaque label
#: stands for the id; one study per export; the token is a secret (its hash goes out);
#: the completion code is the recruiter's proof of payment; the serving stamps and the
#: adaptive clip list are in each answer row; `simulated` says what the credential did.
_NOT_EXPORTED = frozenset({"id", "study_id", "token", "completion_code", "served_index",
                           "served_at", "clip_ids", "bot_credential_id"})
#: Table columns participants.csv carries, in the table's order (models.Participant).
STORED_COLUMNS = [c.name for c in _PARTICIPANTS.c if c.name not in _NOT_EXPORTED]
#: Columns computed from the participant rather than stored (after "participant").
_DERIVED_COLUMNS = ["token_hash", "state", "abandoned", "answers"]
PARTICIPANT_COLUMNS = ["participant", *_DERIVED_COLUMNS, *STORED_COLUMNS]
#: Boolean columns exported as 0/1, as the answer files' `simulated` is.
_AS_INTEGER = frozenset({"simulated"})
INTERVIEW_COLUMNS = ["participant", "question_index", "question", "note", "updated_at"]
LAB_EVENT_COLUMNS = [
    "participant", "trial_index", "clip_id", "released_at", "how", "released_by",
    "performed_at", "play_requested_at", "plays", "clip_ended_at", "answered_at",
]
STIMULI_COLUMNS = ["public_id", "clip_id", "source"]
#: Columns whose text comes from participants or their links (free text and recruiter ids).
FREE_TEXT_COLUMNS = (
    "external_id", "recruiter_study_id", "recruiter_session_id", "comments", "post_answers",
)
#: First characters that make a spreadsheet read a cell as a formula (OWASP, CSV injection).
FORMULA_STARTS = ("=", "+", "-", "@", "\t", "\r")
_TRIAL_DOC = [
    ("trial_index", "integer", "position of the trial in the participant's order, from 0"),
    ("rt_ms", "integer", "milliseconds from the clip's end to the answer (browser clock); for a "
     "lab participant (participants.csv lab) from the trial's release: performed on the "
     "robot, or the clip's end on the display (lab_events.csv), including the tablet's poll "
     "until it unlocked the question (at most one poll interval)"),
    ("watched_fraction", "number", "largest fraction of the clip played, 0..1; empty for a lab "
     "participant, whose tablet plays no clip"),
    ("replays", "integer", "times the participant replayed the clip"),
    ("clip_id", "string", "clip id in the study's clip manifest"),
    ("answered_at", "datetime", "when the server stored the answer (UTC, ISO-8601)"),
    ("playback_errors", "integer", "times the browser failed to play the clip"),
    ("served_at", "datetime", "when the server first handed out the trial (UTC, ISO-8601); "
     "for a lab participant, when the experimenter released it"),
    ("catch_expected", "string", "instructed answer of a catch trial (rating: e.g. 2; "
     "recognition: a property; element recognition: a property or none); "
     "empty for an ordinary trial. Analyses leave catch trials out"),
    ("simulated", "integer", "1 if the participant was a bot (propcomm bots), 0 for a person"),
]
#: The codebook entry (type, description) of every participants.csv column.
PARTICIPANT_DOC: dict[str, tuple[str, str]] = {
    "participant": ("string", "opaque participant id"),
    "token_hash": ("string", "sha256 of the participant token"),
    "row": ("integer", "design row (Latin-square order) assigned"),
    "external_id": ("string", "recruiter id, e.g. PROLIFIC_PID (spreadsheet-safe, see comments)"),
    "recruiter_study_id": ("string", "recruiter STUDY_ID (spreadsheet-safe, see comments)"),
    "recruiter_session_id": ("string", "recruiter SESSION_ID (spreadsheet-safe, see comments)"),
    "state": ("string", "consent|demographics|instructions|trials|post|done"),
    "abandoned": ("boolean", "lease expired before all trials were answered"),
    "answers": ("integer", "number of committed answers"),
    "age": ("integer", "age in years"),
    "gender": ("string", "self-reported gender"),
    "joined_at": ("datetime", "when the participant joined (UTC)"),
    "consented_at": ("datetime", "when consent was given (UTC)"),
    "demographics_at": ("datetime", "when demographics were given (UTC)"),
    "trials_completed_at": ("datetime", "when the last trial was answered"),
    "finished_at": ("datetime", "when the post-study questions were sent"),
    "lease_expires_at": ("datetime", "when the row lease ends (UTC)"),
    "comments": ("string",
        "free-text closing comments, UTF-8. Spreadsheet-safe: a text that starts with =, +, -, @,"
        " a tab or a carriage return is written with a ' in front (OWASP CSV-injection advice), "
        "so that a spreadsheet shows it as text instead of running it; strip that one ' to get "
        "what the participant typed"),
    "post_answers": ("string",
        'JSON list of the answers to the closing questions, each as {"question": the question as '
        'study.json post_prompts has it, "answer": what the participant wrote}, in question '
        "order, as plain UTF-8 (no \\u escapes); spreadsheet-safe like comments"),
    "simulated": ("integer",
        "1 if the participant joined with a bot credential (propcomm bots, propcomm loop), 0 for "
        "a person"),
    "progress": ("integer",
        "step reached: 0 consent, 1 demographics, 2 instructions, 3 + i trial i, 3 + trials post-"
        "study, 4 + trials done"),
    "language": ("string",
        "language code of the participant pages as the participant saw them (en, ja); empty where "
        "none was recorded (participants who joined before migration 0006)"),
    "lab": ("boolean",
        "True for a lab session (answers on a tablet, each trial released by the experimenter), "
        "False for an online session"),
}
CODEBOOK = [
    # Each trial type documents its own columns where it declares them.
    *[
        row
        for kind in TRIAL_TYPES.values()
        for row in [
            (f"{kind.export_name}.csv", "participant", "string",
             "opaque participant id (not the token)"),
            *((f"{kind.export_name}.csv", *doc) for doc in _TRIAL_DOC
              if doc[0] in kind.leading_trial_columns),
            *((f"{kind.export_name}.csv", c.name, c.type, c.description) for c in kind.columns),
            *((f"{kind.export_name}.csv", *doc) for doc in _TRIAL_DOC
              if doc[0] not in kind.leading_trial_columns),
        ]
    ],
    *(("participants.csv", column, *PARTICIPANT_DOC[column]) for column in PARTICIPANT_COLUMNS),
    ("interview.csv", "participant", "string", "opaque participant id (participants.csv)"),
    ("interview.csv", "question_index", "integer",
     "position of the interview question in study.json interview_questions, from 0"),
    ("interview.csv", "question", "string", "the interview question as the study declares it"),
    ("interview.csv", "note", "string",
     "the experimenter's notes on the participant's answer, UTF-8; spreadsheet-safe like "
     "participants.csv comments"),
    ("interview.csv", "updated_at", "datetime", "when the note was last saved (UTC)"),
    ("lab_events.csv", "participant", "string", "opaque participant id (a lab participant)"),
    ("lab_events.csv", "trial_index", "integer", "position of the trial, as in the answer file"),
    ("lab_events.csv", "clip_id", "string",
     "clip id in the study's clip manifest (the demonstration's condition)"),
    ("lab_events.csv", "released_at", "datetime",
     "when the trial was released, i.e. its question unlocked on the tablet (UTC); equals "
     "the answer's served_at; empty if never released"),
    ("lab_events.csv", "how", "string",
     "how it was released: performed (the experimenter pressed Performed on the robot) or "
     "display (the display reported the clip's end)"),
    ("lab_events.csv", "released_by", "string",
     "who released it: the experimenter's email (spreadsheet-safe like participants.csv "
     "comments), or display"),
    ("lab_events.csv", "performed_at", "datetime",
     "when Performed on the robot was pressed (UTC); empty if not"),
    ("lab_events.csv", "play_requested_at", "datetime",
     "when the console first asked the display to play the clip (UTC); empty if never"),
    ("lab_events.csv", "plays", "integer", "times the console asked the display to play it"),
    ("lab_events.csv", "clip_ended_at", "datetime",
     "when the display first reported the clip's end (UTC); empty if never"),
    ("lab_events.csv", "answered_at", "datetime",
     "when the answer was stored (UTC); empty if not answered"),
    ("stimuli.csv", "public_id", "string",
     "opaque name the participant's browser saw for the clip (URLs, trial bodies)"),
    ("stimuli.csv", "clip_id", "string", "clip id in the study's clip manifest"),
    ("stimuli.csv", "source", "string",
     "rendered (propcomm's simulation) or filmed (a lab's video, `propcomm clips import`)"),
]


def participant_label(participant: Participant) -> str:
    """Return the opaque id a participant has in exports."""
    return f"P{participant.id:04d}"


def spreadsheet_safe(value: object) -> object:
    """Return a text cell a spreadsheet will not run as a formula (others unchanged)."""
    if isinstance(value, str) and value.startswith(FORMULA_STARTS):
        return "'" + value
    return value


def export_names(study: Study) -> list[str]:
    """Return the names of the tables a study's export holds (its own answer file only)."""
    names = [trial_type(study.kind).export_name, "participants", "stimuli"]
    if study.interview_questions:
        names.append("interview")
    if any(p.lab for p in study.participants):
        names.append("lab_events")
    return [*names, "codebook"]


def _iso(value: datetime | None) -> str | None:
    """Format a timestamp for CSV."""
    return value.isoformat() if value else None


def _trial_fields(response: Response, simulated: bool) -> dict[str, object]:
    """Return the columns every answer row carries."""
    return {
        "trial_index": response.trial_index,
        "rt_ms": response.rt_ms,
        "watched_fraction": response.watched_fraction,
        "replays": response.replays,
        "clip_id": response.clip_id,
        "answered_at": _iso(response.answered_at),
        "playback_errors": response.playback_errors,
        "served_at": _iso(response.served_at),
        "catch_expected": response.catch_expected,
        "simulated": int(simulated),
    }


def _stored_value(person: Participant, column: str) -> object:
    """Return one stored participant column as participants.csv writes it."""
    value = getattr(person, column)
    kind = _PARTICIPANTS.c[column].type
    if value is None:
        return None
    if isinstance(kind, DateTime):
        return _iso(value)
    if isinstance(kind, Boolean):
        return int(value) if column in _AS_INTEGER else bool(value)
    if column == "post_answers":
        return json.dumps(post_answers(person), ensure_ascii=False) if value else None
    if isinstance(kind, JSON):
        # Readable UTF-8 like the free text beside it, not \u escapes.
        return json.dumps(value, ensure_ascii=False)
    return value


def post_answers(person: Participant) -> list[dict[str, str | None]]:
    """Return a participant's post-study answers, each with the question it answers."""
    questions = list(person.study.post_prompts or [])
    return [{"question": questions[i] if i < len(questions) else None, "answer": answer}
            for i, answer in enumerate(person.post_answers or [])]


def _participant_row(person: Participant, label: str, now: datetime) -> dict[str, object]:
    """Return one participant's row of participants.csv."""
    return {
        "participant": label,
        "token_hash": hashlib.sha256(person.token.encode()).hexdigest(),
        "state": person.state,
        "abandoned": person.trials_completed_at is None and person.lease_expires_at <= now,
        "answers": len(person.responses),
        **{column: _stored_value(person, column) for column in STORED_COLUMNS},
    }


#: participants.csv columns read back as nullable integers.
_INTEGER_COLUMNS = {"answers", *_AS_INTEGER,
                    *(c for c in STORED_COLUMNS if isinstance(_PARTICIPANTS.c[c].type, Integer))}


def _answer_frames(
    study: Study, answers: dict[str, list[dict[str, object]]],
) -> dict[str, pd.DataFrame]:
    """Return the answer tables to export, integer columns typed as nullable integers."""
    ints = {"rt_ms", "trial_index", "replays", "playback_errors", "simulated"}
    ints |= {c.name for kind in TRIAL_TYPES.values() for c in kind.columns if c.type == "integer"}
    # Only the study's own answer file: an empty file of another kind misleads readers.
    own = {trial_type(study.kind).export_name} | {name for name, got in answers.items() if got}
    frames = {}
    for name, columns in ANSWER_COLUMNS.items():
        if name in own:
            frame = pd.DataFrame(answers[name], columns=columns)
            frames[name] = frame.astype({c: "Int64" for c in columns if c in ints})
    return frames


def frames_for(session: Session, study: Study) -> dict[str, pd.DataFrame]:
    """Build the export tables of one study from an open session."""
    now = utcnow()
    people = list(
        session.scalars(
            select(Participant).where(Participant.study_id == study.id).order_by(Participant.id)
        )
    )
    answers: dict[str, list[dict[str, object]]] = {name: [] for name in ANSWER_COLUMNS}
    rows: list[dict[str, object]] = []
    for person in people:
        label = participant_label(person)
        for r in person.responses:
            kind = trial_type(r.kind)
            answers[kind.export_name].append({
                "participant": label, **kind.export_row(r), **_trial_fields(r, person.simulated),
            })
        rows.append(_participant_row(person, label, now))
    frames = _answer_frames(study, answers)
    people_frame = pd.DataFrame(rows, columns=PARTICIPANT_COLUMNS).astype(
        dict.fromkeys(_INTEGER_COLUMNS, "Int64"))
    for column in FREE_TEXT_COLUMNS:
        people_frame[column] = people_frame[column].map(spreadsheet_safe)
    names = export_names(study)
    extra: dict[str, pd.DataFrame] = {}
    if "interview" in names:
        extra["interview"] = _interview_frame(session, study, people)
    if "lab_events" in names:
        extra["lab_events"] = _lab_events_frame(session, people)
    files = {f"{name}.csv" for name in [*frames, "participants", "stimuli", *extra]}
    codebook = [row for row in CODEBOOK if row[0] in files]
    return {
        **frames,
        "participants": people_frame,
        "stimuli": _stimuli_frame(study),
        **extra,
        "codebook": pd.DataFrame(codebook, columns=["file", "column", "type", "description"]),
    }


def _interview_frame(session: Session, study: Study, people: list[Participant]) -> pd.DataFrame:
    """List every saved interview note: one row per participant and question."""
    questions = list(study.interview_questions or [])
    labels = {p.id: participant_label(p) for p in people}
    notes = session.scalars(
        select(InterviewNote).where(InterviewNote.participant_id.in_(labels))
        .order_by(InterviewNote.participant_id, InterviewNote.question_index)
    )
    rows = [{
        "participant": labels[n.participant_id],
        "question_index": n.question_index,
        "question": spreadsheet_safe(
            questions[n.question_index] if n.question_index < len(questions) else None),
        "note": spreadsheet_safe(n.text),
        "updated_at": _iso(n.updated_at),
    } for n in notes]
    return pd.DataFrame(rows, columns=INTERVIEW_COLUMNS).astype({"question_index": "Int64"})


def _lab_events_frame(session: Session, people: list[Participant]) -> pd.DataFrame:
    """Summarise each lab trial's events: its release, performance, plays and clip ends."""
    by_id = {p.id: p for p in people if p.lab}
    labs = list(session.scalars(
        select(LabSession).where(LabSession.participant_id.in_(by_id))
        .order_by(LabSession.participant_id)
    ))
    rows = []
    for lab in labs:
        person = by_id[lab.participant_id]
        answers = {r.trial_index: r for r in person.responses}
        trials: dict[int, list[LabEvent]] = {}
        for event in lab.events:
            trials.setdefault(event.trial_index, []).append(event)
        for index in sorted(trials):
            events = trials[index]

            def first(kind: str, events: list[LabEvent] = events) -> LabEvent | None:
                return next((e for e in events if e.event == kind), None)

            released, performed = first("released"), first("performed")
            asked, ended = first("play_requested"), first("clip_ended")
            answer = answers.get(index)
            rows.append({
                "participant": participant_label(person),
                "trial_index": index,
                "clip_id": answer.clip_id if answer else _trial_clip(person, index),
                "released_at": _iso(released.at if released else None),
                "how": released.how if released else None,
                # An experimenter's email may start with "=" or "+": a login, not a formula.
                "released_by": spreadsheet_safe(released.by) if released else None,
                "performed_at": _iso(performed.at if performed else None),
                "play_requested_at": _iso(asked.at if asked else None),
                "plays": sum(1 for e in events if e.event == "play_requested"),
                "clip_ended_at": _iso(ended.at if ended else None),
                "answered_at": _iso(answer.answered_at if answer else None),
            })
    return pd.DataFrame(rows, columns=LAB_EVENT_COLUMNS).astype(
        {"trial_index": "Int64", "plays": "Int64"})


def _trial_clip(person: Participant, index: int) -> str | None:
    """Return the clip id of a participant's trial (its design row's order)."""
    from study.participant.service import trials_of

    trials = trials_of(person)
    return trials[index].clip_id if 0 <= index < len(trials) else None


def _stimuli_frame(study: Study) -> pd.DataFrame:
    """List each clip's public name beside its readable id, in clip id order."""
    pairs: list[tuple[str, str]] = sorted(stimulus_map(study).items(), key=lambda kv: kv[1])
    # Studies stored before clips had a source showed rendered clips only.
    source = {c["id"]: c.get("source", "rendered")
              for c in [*(study.clips or []), *(study.familiarisation or [])]}
    rows = [(name, clip, source.get(clip, "rendered")) for name, clip in pairs]
    return pd.DataFrame(rows, columns=STIMULI_COLUMNS)


def study_settings(study: Study) -> dict[str, Any]:
    """Return the study's settings as study.json carries them (kind propcomm.study-export)."""
    return {
        "schema_version": STUDY_EXPORT_SCHEMA,
        "kind": STUDY_EXPORT_KIND,
        "slug": study.slug,
        "study_kind": study.kind,
        "viewing_tolerance_s": VIEWING_TOLERANCE_S,
        "exclusion_policy": exclusion_policy_of(study),
        "catch_trials": int(study.catch_trials or 0),
        "offer_groups": study.offer_groups,
        "language": study.language,
        "interview_questions": list(study.interview_questions or []),
        # What the participants were asked, as they saw it (the study's language).
        "consent_text": study.consent_text,
        "post_prompts": list(study.post_prompts or []),
    }


def export_frames(database_url: str, slug: str) -> dict[str, Any]:
    """Return a study's export frames: answer file, participants, stimuli, lab tables, codebook."""
    with session_factory(database_url, write=False)() as session:
        study = find_study(session, slug)
        return {**frames_for(session, study), "study": study_settings(study)}


def write_export(frames: dict[str, Any], out: str | Path) -> list[Path]:
    """Write each frame as NAME.csv and the settings as study.json; return the files written."""
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for name, frame in frames.items():
        if isinstance(frame, pd.DataFrame):
            path = folder / f"{name}.csv"
            frame.to_csv(path, index=False)
        else:
            path = write_json(folder / f"{name}.json", frame)
        written.append(path)
    return written
