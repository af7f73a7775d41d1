"""Atomic assignment of arriving participants to the least-filled design row."""

from __future__ import annotations

import secrets
from datetime import datetime, timedelta

from sqlalchemy import func, or_, select
from sqlalchemy.orm import Session

from study.errors import NotFound, NotOpen
from study.models import Participant, Study, utcnow


def new_token() -> str:
    """Return a 128-bit URL-safe participant token."""
    return secrets.token_urlsafe(16)


def lock_study(session: Session, slug: str) -> Study:
    """Load a study and hold its row lock (FOR UPDATE; SQLite holds its write lock)."""
    study = session.scalars(select(Study).where(Study.slug == slug).with_for_update()).first()
    if study is None:
        raise NotFound(f"no study {slug!r}")
    return study


def row_fill(session: Session, study: Study, now: datetime) -> dict[int, int]:
    """Count, per design row, completed participants plus unexpired leases."""
    query = (
        select(Participant.row, func.count())
        .where(
            Participant.study_id == study.id,
            or_(Participant.trials_completed_at.is_not(None), Participant.lease_expires_at > now),
        )
        .group_by(Participant.row)
    )
    return {row: count for row, count in session.execute(query).all()}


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
    """Return the participant for an arrival (created or returning); caller commits."""
    study = lock_study(session, slug)
    now = utcnow()
    lease = timedelta(minutes=study.lease_minutes)
    if external_id is not None:
        known = session.scalars(
            select(Participant).where(
                Participant.study_id == study.id, Participant.external_id == external_id
            )
        ).first()
        if known is not None:
            # A returning participant keeps their row even if the lease had lapsed.
            if known.trials_completed_at is None:
                known.lease_expires_at = now + lease
            return known, False
    if study.state != "open":
        raise NotOpen(f"study {slug!r} is not open")
    row = least_filled_row(row_fill(session, study, now), study.rows)
    participant = Participant(
        study_id=study.id,
        token=new_token(),
        row=row,
        progress=0,  # the consent step
        external_id=external_id,
        recruiter_study_id=recruiter_study_id,
        recruiter_session_id=recruiter_session_id,
        simulated=simulated,
        language=language or study.language,
        lab=lab,
        completion_code=secrets.token_hex(4).upper(),
        joined_at=now,
        lease_expires_at=now + lease,
    )
    session.add(participant)
    session.flush()
    return participant, True
