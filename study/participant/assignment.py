"""Atomic assignment of arriving participants to the least-filled design row."""

from __future__ import annotations

import secrets
from dataclasses import dataclass
from datetime import timedelta
from typing import Any

from sqlalchemy import Table, bindparam, func, insert, or_, select, update
from sqlalchemy.orm import Session

from study.errors import NotFound, NotOpen
from study.models import Participant, Study, utcnow


def new_token() -> str:
    """Return a 128-bit URL-safe participant token."""
    return secrets.token_urlsafe(16)


def least_filled_row(fill: dict[int, int], rows: int) -> int:
    """Return the row with the fewest participants, lowest index on ties."""
    return min(range(rows), key=lambda r: (fill.get(r, 0), r))


def join(
    session: Session,
    slug: str,
    external_id: str | None,
    recruiter_study_id: str | None = None,
    recruiter_session_id: str | None = None,
    simulated: bool = False,
    language: str | None = None,
    lab: bool = False,
) -> tuple[Participant, bool]:
    """Return the participant for an arrival (created or returning) as an ORM object."""
    # The one assignment rule is join_row's; this runs it in the session's transaction
    # and loads the participant for callers that work with models (the lab sessions).
    joined = join_row(session.connection(), slug, external_id, recruiter_study_id,
                      recruiter_session_id, simulated=simulated, language=language, lab=lab)
    participant = session.scalars(
        # Afresh: join_row may have just extended the lease of one loaded before.
        select(Participant).where(Participant.token == joined.token)
        .execution_options(populate_existing=True)
    ).one()
    return participant, joined.created


# The join on SQLAlchemy Core (study row lock, returning participant, row fill, insert),
# without loading ORM objects, whose unit of work cost most of a join's CPU.
_STUDIES: Table = Study.__table__  # type: ignore[assignment]
_PARTICIPANTS: Table = Participant.__table__  # type: ignore[assignment]
_LOCK_STUDY = (
    select(_STUDIES.c.id, _STUDIES.c.state, _STUDIES.c.rows, _STUDIES.c.trial_count,
           _STUDIES.c.lease_minutes, _STUDIES.c.language)
    .where(_STUDIES.c.slug == bindparam("slug"))
    .with_for_update()
)
_KNOWN = select(_PARTICIPANTS.c.id, _PARTICIPANTS.c.token, _PARTICIPANTS.c.row,
                _PARTICIPANTS.c.trials_completed_at).where(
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


def join_row(
    connection: Any,
    slug: str,
    external_id: str | None,
    recruiter_study_id: str | None = None,
    recruiter_session_id: str | None = None,
    simulated: bool = False,
    language: str | None = None,
    lab: bool = False,
) -> Joined:
    """Admit an arrival as `join` does, with Core statements on one connection (caller commits)."""
    study = connection.execute(_LOCK_STUDY, {"slug": slug}).first()
    if study is None:
        raise NotFound(f"no study {slug!r}")
    now = utcnow()
    lease = timedelta(minutes=study.lease_minutes)
    if external_id is not None:
        known = connection.execute(_KNOWN, {"sid": study.id, "eid": external_id}).first()
        if known is not None:
            # A returning participant keeps their row even if the lease had lapsed.
            if known.trials_completed_at is None:
                connection.execute(_EXTEND_LEASE, {"pid": known.id, "until": now + lease})
            return Joined(known.token, known.row, study.trial_count, created=False)
    if study.state != "open":
        raise NotOpen(f"study {slug!r} is not open")
    fill = {row: count for row, count in connection.execute(_FILL, {"sid": study.id, "now": now})}
    row = least_filled_row(fill, study.rows)
    token = new_token()
    connection.execute(_INSERT_PARTICIPANT, {
        "study_id": study.id, "token": token, "row": row, "progress": 0,
        "external_id": external_id, "recruiter_study_id": recruiter_study_id,
        "recruiter_session_id": recruiter_session_id, "simulated": simulated,
        "language": language or study.language, "lab": lab,
        "completion_code": secrets.token_hex(4).upper(), "joined_at": now,
        "lease_expires_at": now + lease,
    })
    return Joined(token, row, study.trial_count, created=True)
