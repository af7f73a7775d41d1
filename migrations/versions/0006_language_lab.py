"""Participant-page language per study and participant; lab participants; interview questions

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-16 17:10:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0006"
down_revision: str | None = "0005"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    """Add the study's language and interview questions, the participant's language and lab flag."""
    # Plain ADD COLUMN, never batch mode (see 0002: a table copy on SQLite cascades).
    op.add_column("studies", sa.Column("language", sa.String(length=16), nullable=False,
                                       server_default="en"))
    op.add_column("studies", sa.Column("interview_questions", sa.JSON(), nullable=False,
                                       server_default="[]"))
    op.add_column("participants", sa.Column("language", sa.String(length=16), nullable=True))
    op.add_column("participants", sa.Column("lab", sa.Boolean(), nullable=False,
                                            server_default=sa.false()))


def downgrade() -> None:
    """Drop the columns again."""
    op.execute("ALTER TABLE participants DROP COLUMN lab")
    op.execute("ALTER TABLE participants DROP COLUMN language")
    op.execute("ALTER TABLE studies DROP COLUMN interview_questions")
    op.execute("ALTER TABLE studies DROP COLUMN language")
