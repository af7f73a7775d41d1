"""Database tables of the study platform (schema changes go through Alembic only)."""

from __future__ import annotations

import secrets
from datetime import UTC, datetime
from typing import Any

from flask_login import UserMixin
from sqlalchemy import (
    JSON,
    Boolean,
    DateTime,
    Float,
    ForeignKey,
    Integer,
    String,
    Text,
    TypeDecorator,
    UniqueConstraint,
    false,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, MappedColumn, mapped_column, relationship

from study import progress as steps


def new_stimulus_key() -> str:
    """Return a random 256-bit key naming one study's stimuli."""
    return secrets.token_hex(32)


def utcnow() -> datetime:
    """Return the current time, timezone-aware in UTC."""
    return datetime.now(UTC)


class UTCDateTime(TypeDecorator[datetime]):
    """Store timestamps as UTC and always hand them back timezone-aware."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Any) -> datetime | None:
        """Normalise to UTC before storing."""
        if value is None:
            return None
        return value.astimezone(UTC) if value.tzinfo else value.replace(tzinfo=UTC)

    def process_result_value(self, value: datetime | None, dialect: Any) -> datetime | None:
        """Attach UTC to naive values SQLite hands back."""
        if value is None:
            return None
        return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


def _key() -> MappedColumn[Any]:
    """Return an integer primary key column."""
    return mapped_column(Integer, primary_key=True)


def _part_of(table: str, **options: Any) -> MappedColumn[Any]:
    """Return a column naming a row of `table`; deleting that row deletes this one."""
    return mapped_column(ForeignKey(f"{table}.id", ondelete="CASCADE"), **options)


def _stamp() -> MappedColumn[Any]:
    """Return a UTC timestamp column set to the time the row is inserted."""
    return mapped_column(UTCDateTime, default=utcnow)


class Base(DeclarativeBase):
    """Declarative base of every table."""


class User(UserMixin, Base):
    """An experimenter who may log in to the dashboard."""

    __tablename__ = "users"

    id: Mapped[int] = _key()
    email: Mapped[str] = mapped_column(String(254), unique=True)
    password_hash: Mapped[str] = mapped_column(String(255))
    # Part of every session cookie's identity: logout, a password change or a reset bumps
    # it, which ends every session the user has open anywhere (migration 0008).
    session_generation: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    created_at: Mapped[datetime] = _stamp()


class Study(Base):
    """A study of one trial type over a fixed snapshot of a clip manifest."""

    __tablename__ = "studies"

    id: Mapped[int] = _key()
    slug: Mapped[str] = mapped_column(String(64), unique=True)
    # 32 since migration 0005: "element-recognition" needs 19.
    kind: Mapped[str] = mapped_column(String(32))
    title: Mapped[str] = mapped_column(String(200))
    state: Mapped[str] = mapped_column(String(16), default="open")
    manifest_path: Mapped[str] = mapped_column(Text)
    clips: Mapped[list[dict[str, Any]]] = mapped_column(JSON)
    familiarisation: Mapped[list[dict[str, Any]]] = mapped_column(JSON, default=list)
    rows: Mapped[int] = mapped_column(Integer)
    trial_count: Mapped[int] = mapped_column(Integer)
    planned_n: Mapped[int | None] = mapped_column(Integer, nullable=True)
    lease_minutes: Mapped[int] = mapped_column(Integer, default=60)
    plausible: Mapped[bool] = mapped_column(Boolean, default=False)
    completion_url: Mapped[str | None] = mapped_column(Text, nullable=True)
    consent_text: Mapped[str] = mapped_column(Text)
    post_prompts: Mapped[list[str]] = mapped_column(JSON, default=list)
    # Keys the opaque names the participant's browser sees (study.stimuli); nullable in
    # the schema only because migration 0003 fills it for older studies after adding it.
    stimulus_key: Mapped[str] = mapped_column(String(64), nullable=True, default=new_stimulus_key)
    # The declared exclusion policy (study.studies.EXCLUSION_DEFAULTS); analysis applies it.
    exclusion_policy: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    catch_trials: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    # The property groups a recognition study offers as answers ({name: [members]}, a
    # snapshot of the catalogue's groups at creation), or None when it offers none.
    offer_groups: Mapped[dict[str, list[str]] | None] = mapped_column(JSON, nullable=True)
    # The language of the platform's own text on participant pages (study.studies
    # LANGUAGES); a participant may override it with ?lang= (migration 0006).
    language: Mapped[str] = mapped_column(String(16), default="en", server_default="en")
    # The semi-structured interview questions a lab session's console asks afterwards.
    interview_questions: Mapped[list[str]] = mapped_column(
        JSON, default=list, server_default="[]"
    )
    # The experimenter who owns the study; members see it too (study_members). None only
    # for a study made before any account existed (migration 0008).
    owner_id: Mapped[int | None] = mapped_column(
        ForeignKey("users.id", ondelete="SET NULL"), nullable=True
    )
    # An adaptive rating study's settings ({"clips_per_participant": K}), else None.
    adaptive: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    created_at: Mapped[datetime] = _stamp()

    participants: Mapped[list[Participant]] = relationship(
        back_populates="study", cascade="all, delete-orphan", passive_deletes=True
    )


class StudyMember(Base):
    """An experimenter other than the owner who may see and run a study."""

    __tablename__ = "study_members"

    study_id: Mapped[int] = _part_of("studies", primary_key=True)
    user_id: Mapped[int] = _part_of("users", primary_key=True)
    added_at: Mapped[datetime] = _stamp()


class BotCredential(Base):
    """A secret the CLI issues so simulated participants can join as such (hash stored only)."""

    __tablename__ = "bot_credentials"

    id: Mapped[int] = _key()
    study_id: Mapped[int] = _part_of("studies", index=True)
    # SHA-256 hex of the secret; the secret itself is shown once, to the CLI that issued it.
    secret_hash: Mapped[str] = mapped_column(String(64), unique=True)
    issued_by: Mapped[str | None] = mapped_column(String(254), nullable=True)
    created_at: Mapped[datetime] = _stamp()
    revoked_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)


class Participant(Base):
    """One person's session in a study, holding a design row under a lease."""

    __tablename__ = "participants"
    __table_args__ = (UniqueConstraint("study_id", "external_id", name="uq_participant_external"),)

    id: Mapped[int] = _key()
    study_id: Mapped[int] = _part_of("studies", index=True)
    token: Mapped[str] = mapped_column(String(64), unique=True)
    row: Mapped[int] = mapped_column(Integer)
    # The one index into the session's steps (study.progress): consent, demographics,
    # instructions, each trial, post, done. State and answered count are read off it.
    progress: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    external_id: Mapped[str | None] = mapped_column(String(128), nullable=True)
    recruiter_study_id: Mapped[str | None] = mapped_column(String(128), nullable=True)
    recruiter_session_id: Mapped[str | None] = mapped_column(String(128), nullable=True)
    age: Mapped[int | None] = mapped_column(Integer, nullable=True)
    gender: Mapped[str | None] = mapped_column(String(32), nullable=True)
    completion_code: Mapped[str] = mapped_column(String(32))
    comments: Mapped[str | None] = mapped_column(Text, nullable=True)
    post_answers: Mapped[list[str] | None] = mapped_column(JSON, nullable=True)
    # Created by a bot (analysis.bots), never a person: kept apart in every export.
    simulated: Mapped[bool] = mapped_column(Boolean, default=False, server_default=false())
    # The bot credential a simulated participant joined with (the server's record of why
    # it is simulated); None for a person.
    bot_credential_id: Mapped[int | None] = mapped_column(
        ForeignKey("bot_credentials.id", ondelete="SET NULL"), nullable=True
    )
    # An adaptive rating study's clips for this participant, fixed at enrolment (ids in
    # the study's clip list, in design order); None when the study is not adaptive.
    clip_ids: Mapped[list[str] | None] = mapped_column(JSON, nullable=True)
    # The language the participant's pages were shown in (None before migration 0006).
    language: Mapped[str | None] = mapped_column(String(16), nullable=True)
    # In a lab session (study.lab.pages): a trial is served when the experimenter releases it
    # (performed on the robot, or its clip ended on the display), never by the API.
    lab: Mapped[bool] = mapped_column(Boolean, default=False, server_default=false())
    served_index: Mapped[int | None] = mapped_column(Integer, nullable=True)
    served_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    joined_at: Mapped[datetime] = _stamp()
    consented_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    demographics_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    trials_completed_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    finished_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    lease_expires_at: Mapped[datetime] = mapped_column(UTCDateTime)

    study: Mapped[Study] = relationship(back_populates="participants")

    @property
    def state(self) -> str:
        """Return the step the participant is at (consent .. done), from the progress index."""
        return steps.state_of(self.progress, self.study.trial_count)

    @property
    def answered(self) -> int:
        """Return how many trials are answered (always a prefix): the next trial's index."""
        return steps.answered_count(self.progress, self.finished_at is not None)

    responses: Mapped[list[Response]] = relationship(
        back_populates="participant",
        cascade="all, delete-orphan",
        passive_deletes=True,
        order_by="Response.trial_index",
    )


class Response(Base):
    """One committed answer to one trial."""

    __tablename__ = "responses"
    __table_args__ = (
        UniqueConstraint("participant_id", "trial_index", name="uq_response_trial"),
    )

    id: Mapped[int] = _key()
    participant_id: Mapped[int] = _part_of("participants", index=True)
    trial_index: Mapped[int] = mapped_column(Integer)
    clip_id: Mapped[str] = mapped_column(String(128))
    kind: Mapped[str] = mapped_column(String(32))
    shown_property: Mapped[str] = mapped_column(String(16))
    element: Mapped[str | None] = mapped_column(String(128), nullable=True)
    repetitions: Mapped[int | None] = mapped_column(Integer, nullable=True)
    time_ratio: Mapped[float | None] = mapped_column(Float, nullable=True)
    # The instructed answer of a catch trial (None for an ordinary trial).
    catch_expected: Mapped[str | None] = mapped_column(String(32), nullable=True)
    rating: Mapped[int | None] = mapped_column(Integer, nullable=True)
    # A property, "none" (element recognition) or an offered group's name.
    chosen: Mapped[str | None] = mapped_column(String(32), nullable=True)
    plausible: Mapped[list[str] | None] = mapped_column(JSON, nullable=True)
    rt_ms: Mapped[int | None] = mapped_column(Integer, nullable=True)
    watched_fraction: Mapped[float | None] = mapped_column(Float, nullable=True)
    replays: Mapped[int] = mapped_column(Integer, default=0)
    playback_errors: Mapped[int] = mapped_column(Integer, default=0)
    served_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    answered_at: Mapped[datetime] = _stamp()

    participant: Mapped[Participant] = relationship(back_populates="responses")


class LabSession(Base):
    """A lab session: one participant's tablet, the experimenter's console and a display."""

    __tablename__ = "lab_sessions"

    id: Mapped[int] = _key()
    # The pages' own url-safe key (study.lab.pages), never the participant's token.
    key: Mapped[str] = mapped_column(String(64), unique=True)
    study_id: Mapped[int] = _part_of("studies", index=True)
    participant_id: Mapped[int] = _part_of("participants", unique=True)
    # The experimenter who started it (their email: kept if the account is removed).
    created_by: Mapped[str | None] = mapped_column(String(254), nullable=True)
    created_at: Mapped[datetime] = _stamp()
    closed_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)

    participant: Mapped[Participant] = relationship()
    events: Mapped[list[LabEvent]] = relationship(
        back_populates="lab_session", cascade="all, delete-orphan", passive_deletes=True,
        order_by="LabEvent.id",
    )


class LabEvent(Base):
    """One thing that happened to a lab trial: a play asked for, a clip ended, a release."""

    __tablename__ = "lab_events"

    id: Mapped[int] = _key()
    lab_session_id: Mapped[int] = _part_of("lab_sessions", index=True)
    trial_index: Mapped[int] = mapped_column(Integer)
    # study.lab.sessions.EVENTS: play_requested, clip_ended, performed, released.
    event: Mapped[str] = mapped_column(String(32))
    # Who caused it: the experimenter's email, or "display" for the second screen.
    by: Mapped[str | None] = mapped_column(String(254), nullable=True)
    # For a release: how the demonstration was given ("performed" or "display").
    how: Mapped[str | None] = mapped_column(String(16), nullable=True)
    at: Mapped[datetime] = _stamp()

    lab_session: Mapped[LabSession] = relationship(back_populates="events")


class InterviewNote(Base):
    """The experimenter's notes on one interview question for one participant."""

    __tablename__ = "interview_notes"
    __table_args__ = (
        UniqueConstraint("participant_id", "question_index", name="uq_interview_note"),
    )

    id: Mapped[int] = _key()
    participant_id: Mapped[int] = _part_of("participants", index=True)
    # The position of the question in Study.interview_questions.
    question_index: Mapped[int] = mapped_column(Integer)
    text: Mapped[str] = mapped_column(Text, default="")
    updated_by: Mapped[str | None] = mapped_column(String(254), nullable=True)
    updated_at: Mapped[datetime] = _stamp()
