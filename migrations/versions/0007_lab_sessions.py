"""Lab sessions, their per-trial events and the interview notes

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-16 17:15:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0007"
down_revision: str | None = "0006"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_TIME = sa.DateTime(timezone=True)


def upgrade() -> None:
    """Create the lab_sessions, lab_events and interview_notes tables."""
    op.create_table(
        "lab_sessions",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("key", sa.String(length=64), nullable=False, unique=True),
        sa.Column("study_id", sa.Integer(),
                  sa.ForeignKey("studies.id", ondelete="CASCADE"), nullable=False),
        sa.Column("participant_id", sa.Integer(),
                  sa.ForeignKey("participants.id", ondelete="CASCADE"), nullable=False,
                  unique=True),
        sa.Column("created_by", sa.String(length=254), nullable=True),
        sa.Column("created_at", _TIME, nullable=False),
        sa.Column("closed_at", _TIME, nullable=True),
    )
    op.create_index("ix_lab_sessions_study_id", "lab_sessions", ["study_id"])
    op.create_table(
        "lab_events",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("lab_session_id", sa.Integer(),
                  sa.ForeignKey("lab_sessions.id", ondelete="CASCADE"), nullable=False),
        sa.Column("trial_index", sa.Integer(), nullable=False),
        sa.Column("event", sa.String(length=32), nullable=False),
        sa.Column("by", sa.String(length=254), nullable=True),
        sa.Column("how", sa.String(length=16), nullable=True),
        sa.Column("at", _TIME, nullable=False),
    )
    op.create_index("ix_lab_events_lab_session_id", "lab_events", ["lab_session_id"])
    op.create_table(
        "interview_notes",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("participant_id", sa.Integer(),
                  sa.ForeignKey("participants.id", ondelete="CASCADE"), nullable=False),
        sa.Column("question_index", sa.Integer(), nullable=False),
        sa.Column("text", sa.Text(), nullable=False),
        sa.Column("updated_by", sa.String(length=254), nullable=True),
        sa.Column("updated_at", _TIME, nullable=False),
        sa.UniqueConstraint("participant_id", "question_index", name="uq_interview_note"),
    )
    op.create_index("ix_interview_notes_participant_id", "interview_notes", ["participant_id"])


def downgrade() -> None:
    """Drop the three tables again."""
    op.drop_table("interview_notes")
    op.drop_table("lab_events")
    op.drop_table("lab_sessions")
