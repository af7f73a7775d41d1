"""Study owners and members, session generations, bot credentials, adaptive rating fields

Revision ID: 0008
Revises: 0007
Create Date: 2026-12-23 19:50:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0008"
down_revision: str | None = "0007"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_TIME = sa.DateTime(timezone=True)


def _add_reference(table: str, column: str, target: str) -> None:
    """Add a nullable integer column referencing `target`.id, ON DELETE SET NULL."""
    if op.get_bind().dialect.name == "sqlite":
        # Alembic adds a foreign key as a separate constraint, which SQLite cannot; its own
        # ADD COLUMN takes the REFERENCES clause inline (batch mode would copy the table).
        op.execute(f"ALTER TABLE {table} ADD COLUMN {column} INTEGER "
                   f"REFERENCES {target}(id) ON DELETE SET NULL")
        return
    op.add_column(table, sa.Column(column, sa.Integer(),
                                   sa.ForeignKey(f"{target}.id", ondelete="SET NULL"),
                                   nullable=True))


def upgrade() -> None:
    """Add owners, members, session generations, bot credentials and the adaptive fields."""
    # Plain ADD COLUMN, never batch mode (see 0002: a table copy on SQLite cascades).
    _add_reference("studies", "owner_id", "users")
    op.add_column("studies", sa.Column("adaptive", sa.JSON(), nullable=True))
    op.add_column("users", sa.Column("session_generation", sa.Integer(), nullable=False,
                                     server_default="0"))
    op.create_table(
        "study_members",
        sa.Column("study_id", sa.Integer(), sa.ForeignKey("studies.id", ondelete="CASCADE"),
                  primary_key=True),
        sa.Column("user_id", sa.Integer(), sa.ForeignKey("users.id", ondelete="CASCADE"),
                  primary_key=True),
        sa.Column("added_at", _TIME, nullable=False),
    )
    op.create_table(
        "bot_credentials",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("study_id", sa.Integer(), sa.ForeignKey("studies.id", ondelete="CASCADE"),
                  nullable=False, index=True),
        sa.Column("secret_hash", sa.String(length=64), nullable=False, unique=True),
        sa.Column("issued_by", sa.String(length=254), nullable=True),
        sa.Column("created_at", _TIME, nullable=False),
        sa.Column("revoked_at", _TIME, nullable=True),
    )
    _add_reference("participants", "bot_credential_id", "bot_credentials")
    op.add_column("participants", sa.Column("clip_ids", sa.JSON(), nullable=True))
    # Existing studies go to the first experimenter (none yet: they stay unowned until
    # `propcomm study share` or the first account created claims them).
    op.execute("UPDATE studies SET owner_id = (SELECT MIN(id) FROM users)")


def downgrade() -> None:
    """Drop the columns and tables again."""
    op.execute("ALTER TABLE participants DROP COLUMN clip_ids")
    op.execute("ALTER TABLE participants DROP COLUMN bot_credential_id")
    op.drop_table("bot_credentials")
    op.drop_table("study_members")
    op.execute("ALTER TABLE users DROP COLUMN session_generation")
    op.execute("ALTER TABLE studies DROP COLUMN adaptive")
    op.execute("ALTER TABLE studies DROP COLUMN owner_id")
