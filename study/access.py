"""Who may see a study: its owner and its members, nobody else (a 404 for anyone else)."""

from __future__ import annotations

from typing import Any

from sqlalchemy import Select, false, or_, select
from sqlalchemy.orm import Session
from werkzeug.exceptions import NotFound

from study.models import Study, StudyMember


def _user_id(user: Any) -> int | None:
    """Return the id of a logged-in experimenter, or None for anyone else."""
    if user is None or not getattr(user, "is_authenticated", False):
        return None
    uid = getattr(user, "id", None)
    return uid if isinstance(uid, int) else None


def visible_studies(user: Any) -> Select[Any]:
    """Return a select of the studies the user owns or is a member of."""
    uid = _user_id(user)
    if uid is None:
        return select(Study).where(false())
    members = select(StudyMember.study_id).where(StudyMember.user_id == uid)
    return select(Study).where(or_(Study.owner_id == uid, Study.id.in_(members)))


def may_see(session: Session, study: Study, user: Any) -> bool:
    """Tell whether the user owns the study or is one of its members."""
    uid = _user_id(user)
    if uid is None:
        return False
    if study.owner_id == uid:
        return True
    return session.get(StudyMember, (study.id, uid)) is not None


def owned_study(session: Session, slug: str, user: Any) -> Study:
    """Return the study the user owns or shares; raise NotFound (404) for anyone else."""
    study = session.scalars(select(Study).where(Study.slug == slug)).first()
    # The same 404 whether the study is missing or someone else's, so slugs stay private.
    if study is None or not may_see(session, study, user):
        raise NotFound()
    return study
