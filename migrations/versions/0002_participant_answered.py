"""participants.answered: the count of stored answers, kept under the participant's row lock

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-13 22:00:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0002"
down_revision: str | None = "0001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    """Add the answered count and fill it from the responses already stored."""
    # A plain ADD COLUMN on both backends (batch mode could copy the table, see downgrade).
    op.add_column(
        "participants", sa.Column("answered", sa.Integer(), nullable=False, server_default="0")
    )
    # Answers are always a prefix of the trial list, so the count is also the next index.
    op.execute(
        "UPDATE participants SET answered = "
        "(SELECT count(*) FROM responses WHERE responses.participant_id = participants.id)"
    )


def downgrade() -> None:
    """Drop the answered count (the responses table still holds every answer)."""
    # Not batch mode: on SQLite that copies the table and drops the old one, and with
    # foreign keys on the drop cascades to every stored response. SQLite >= 3.35 drops a
    # plain column in place, as PostgreSQL does.
    op.execute("ALTER TABLE participants DROP COLUMN answered")
