"""Atomic assignment of arriving participants to the least-filled design row."""

from __future__ import annotations

import hmac
import secrets
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import TYPE_CHECKING, Any

from sqlalchemy import Table, bindparam, func, insert, or_, select, update
from sqlalchemy.orm import Session

from study.errors import AlreadyStarted, NotFound, NotOpen
from study.models import Participant, Response, Study, utcnow
from study.participant import credentials
from study.snapshot import load_snapshot

if TYPE_CHECKING:
    from planner.adaptive import Answer


def new_token() -> str:
    """Return a 128-bit URL-safe participant token."""
    return secrets.token_urlsafe(16)


def least_filled_row(fill: dict[int, int], rows: int) -> int:
    """Return the row with the fewest participants, lowest index on ties."""
    return min(range(rows), key=lambda r: (fill.get(r, 0), r))


def join(session: Session, slug: str, external_id: str | None, *,
         language: str | None = None, lab: bool = False) -> tuple[Participant, bool]:
    """Return the participant for an arrival (created or returning) as an ORM object."""
    # The one assignment rule is join_row's; this runs it in the session's transaction
    # and loads the participant for callers that work with models (the lab sessions).
    joined = join_row(session.connection(), slug, external_id, language=language, lab=lab)
    participant = session.scalars(
        # Afresh: join_row may have just extended the lease of one loaded before.
        select(Participant).where(Participant.token == joined.token)
        .execution_options(populate_existing=True)
    ).one()
    return participant, joined.created


# The join on SQLAlchemy Core (study row lock, returning participant, row fill, insert),
# without loading ORM objects: their unit of work is where a join's CPU went
# (bench/profile_server.py shows it).
_STUDIES: Table = Study.__table__  # type: ignore[assignment]
_PARTICIPANTS: Table = Participant.__table__  # type: ignore[assignment]
_RESPONSES: Table = Response.__table__  # type: ignore[assignment]
_LOCK_STUDY = (
    select(_STUDIES.c.id, _STUDIES.c.state, _STUDIES.c.rows, _STUDIES.c.trial_count,
           _STUDIES.c.lease_minutes, _STUDIES.c.language, _STUDIES.c.adaptive,
           _STUDIES.c.created_at)
    .where(_STUDIES.c.slug == bindparam("slug"))
    .with_for_update()
)
_KNOWN = select(_PARTICIPANTS.c.id, _PARTICIPANTS.c.token, _PARTICIPANTS.c.row,
                _PARTICIPANTS.c.trials_completed_at, _PARTICIPANTS.c.lab,
                _PARTICIPANTS.c.recruiter_session_id).where(
    _PARTICIPANTS.c.study_id == bindparam("sid"),
    _PARTICIPANTS.c.external_id == bindparam("eid"),
)
_FILL = (
    select(_PARTICIPANTS.c.row, func.count())
    .where(
        _PARTICIPANTS.c.study_id == bindparam("sid"),
        or_(_PARTICIPANTS.c.trials_completed_at.is_not(None),
            _PARTICIPANTS.c.lease_expires_at > bindparam("now")),
    )
    .group_by(_PARTICIPANTS.c.row)
)
# An adaptive study's answers so far: every committed rating (catch trials aside), and
# the clips of participants still holding a lease, answered or not.
_RATINGS = (
    select(_RESPONSES.c.participant_id, _RESPONSES.c.clip_id, _RESPONSES.c.rating)
    .join(_PARTICIPANTS, _PARTICIPANTS.c.id == _RESPONSES.c.participant_id)
    .where(_PARTICIPANTS.c.study_id == bindparam("sid"), _RESPONSES.c.catch_expected.is_(None),
           _RESPONSES.c.rating.is_not(None))
)
_IN_FLIGHT = select(_PARTICIPANTS.c.id, _PARTICIPANTS.c.clip_ids).where(
    _PARTICIPANTS.c.study_id == bindparam("sid"), _PARTICIPANTS.c.clip_ids.is_not(None),
    _PARTICIPANTS.c.trials_completed_at.is_(None),
    _PARTICIPANTS.c.lease_expires_at > bindparam("now"),
)
_EXTEND_LEASE = (update(_PARTICIPANTS).where(_PARTICIPANTS.c.id == bindparam("pid"))
                 .values(lease_expires_at=bindparam("until")))
_INSERT_PARTICIPANT = insert(_PARTICIPANTS)


@dataclass(frozen=True)
class Joined:
    """What a join reports: the participant's token and design row, and the study's size."""

    token: str
    row: int
    trial_count: int
    created: bool


#: What a known external id without proof is told (nothing of the participant is handed out).
ALREADY_STARTED = "this participant has already started; contact the researcher"


def proves(known: Any, proof: str | None, recruiter_session_id: str | None) -> bool:
    """Tell whether an arrival proves it is the known participant of its external id.

    Proof is the participant's token (the browser stored it at the first join) or the
    recruiter session id the participant first arrived with (Prolific's SESSION_ID is
    new for every person taking the study, and only that person's link carries it).
    """
    if proof is not None and hmac.compare_digest(proof.encode(), known.token.encode()):
        return True
    stored = known.recruiter_session_id
    return (stored is not None and recruiter_session_id is not None
            and hmac.compare_digest(stored.encode(), recruiter_session_id.encode()))


def _returning(connection: Any, study: Any, known: Any, lab: bool, proof: str | None,
               recruiter_session_id: str | None) -> Joined:
    """Return a known participant to an arrival that proves to be them; refuse any other."""
    if lab:
        # The experimenter's console (study.lab.sessions) resumes its own labels and
        # refuses an online participant's id itself.
        return Joined(known.token, known.row, study.trial_count, created=False)
    if known.lab or not proves(known, proof, recruiter_session_id):
        # A lab participant is never reachable online; anyone else without proof is told
        # the same, so the reply does not say which of the two the id belongs to.
        raise AlreadyStarted(ALREADY_STARTED, field="external_id")
    if known.trials_completed_at is None:
        # A returning participant keeps their row even if the lease had lapsed.
        lease = timedelta(minutes=study.lease_minutes)
        connection.execute(_EXTEND_LEASE, {"pid": known.id, "until": utcnow() + lease})
    return Joined(known.token, known.row, study.trial_count, created=False)


def join_row(
    connection: Any,
    slug: str,
    external_id: str | None,
    recruiter_study_id: str | None = None,
    recruiter_session_id: str | None = None,
    language: str | None = None,
    lab: bool = False,
    proof: str | None = None,
    bot_secret: str | None = None,
) -> Joined:
    """Admit an arrival as `join` does, with Core statements on one connection (caller commits).

    Online (`lab` False) a closed study refuses before anything is looked up; a known
    external id resumes only with `proof` (see `proves`); `bot_secret` makes the new
    participant simulated if it is a valid credential of the study, and refuses otherwise.
    """
    study = connection.execute(_LOCK_STUDY, {"slug": slug}).first()
    if study is None:
        raise NotFound(f"no study {slug!r}")
    if study.state != "open" and not lab:
        raise NotOpen(f"study {slug!r} is not open")
    credential = None if bot_secret is None else credentials.verify(connection, study.id,
                                                                    bot_secret)
    if external_id is not None:
        known = connection.execute(_KNOWN, {"sid": study.id, "eid": external_id}).first()
        if known is not None:
            return _returning(connection, study, known, lab, proof, recruiter_session_id)
    if study.state != "open":
        raise NotOpen(f"study {slug!r} is not open")
    now = utcnow()
    fill = {row: count for row, count in connection.execute(_FILL, {"sid": study.id, "now": now})}
    row = least_filled_row(fill, study.rows)
    clip_ids = None if study.adaptive is None else adaptive_clips(connection, study, row, now)
    token = new_token()
    connection.execute(_INSERT_PARTICIPANT, {
        "study_id": study.id, "token": token, "row": row, "progress": 0,
        "external_id": external_id, "recruiter_study_id": recruiter_study_id,
        "recruiter_session_id": recruiter_session_id, "simulated": credential is not None,
        "bot_credential_id": credential, "clip_ids": clip_ids,
        "language": language or study.language, "lab": lab,
        "completion_code": secrets.token_hex(4).upper(), "joined_at": now,
        "lease_expires_at": now + timedelta(minutes=study.lease_minutes),
    })
    return Joined(token, row, study.trial_count, created=True)


def adaptive_answers(connection: Any, study_id: int, now: datetime) -> list[Answer]:
    """Return an adaptive study's answers: committed ratings, and leased clips not yet rated."""
    from planner.adaptive import Answer  # numpy and scipy: only adaptive studies load them

    answers = [Answer(str(pid), clip, float(rating))
               for pid, clip, rating in connection.execute(_RATINGS, {"sid": study_id})]
    rated = {(a.participant, a.clip) for a in answers}
    for pid, clip_ids in connection.execute(_IN_FLIGHT, {"sid": study_id, "now": now}):
        answers += [Answer(str(pid), clip) for clip in clip_ids or ()
                    if (str(pid), clip) not in rated]
    return answers


def adaptive_clips(connection: Any, study: Any, row: int, now: datetime) -> list[str]:
    """Return a new participant's clips: the K most valuable given the answers so far.

    Runs under the study's row lock (PostgreSQL) or the write transaction (SQLite), so
    arrivals are allocated one at a time and each sees the clips of those before it.
    """
    from planner.adaptive import next_clips
    from study.trial_types import trial_type

    snapshot = load_snapshot(connection, study.id, study.created_at)
    chosen = next_clips(snapshot.clips, adaptive_answers(connection, study.id, now),
                        int(study.adaptive["clips_per_participant"]))
    # Stored in the order the participant's design row shows them.
    ordered = trial_type(snapshot.kind).design_module.trials(
        snapshot.clips, row, 0, snapshot.stimulus_key or "", chosen=chosen)
    return [t.clip_id for t in ordered]


def join_request(connection: Any, slug: str, body: dict[str, Any],
                 bot_secret: str | None) -> Joined:
    """Admit the arrival a public join request describes (its checked body and headers)."""
    return join_row(connection, slug, body.get("external_id"), body.get("study_id"),
                    body.get("session_id"), language=body.get("language"),
                    proof=body.get("token"), bot_secret=bot_secret)
