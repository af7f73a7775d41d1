"""Element-recognition studies and property groups as answers: wider kind and choice columns

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-16 15:30:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0005"
down_revision: str | None = "0004"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

# "element-recognition" (19 characters) does not fit the 16 the kind columns had, nor
# does a long property-group name fit the chosen column.
_WIDENED = (("studies", "kind"), ("responses", "kind"), ("responses", "chosen"))


def upgrade() -> None:
    """Widen the kind and chosen columns and add the groups a recognition study offers."""
    # Plain ADD COLUMN, never batch mode (see 0002: a table copy on SQLite cascades).
    op.add_column("studies", sa.Column("offer_groups", sa.JSON(), nullable=True))
    # SQLite never enforces a VARCHAR length, and altering a type there needs the table
    # copy batch mode makes; only a server that enforces lengths needs the change.
    if op.get_bind().dialect.name != "sqlite":
        for table, column in _WIDENED:
            op.alter_column(table, column, type_=sa.String(length=32),
                            existing_type=sa.String(length=16))


def downgrade() -> None:
    """Drop the offered groups and narrow the columns again (refused if a value is longer)."""
    if op.get_bind().dialect.name != "sqlite":
        for table, column in _WIDENED:
            op.alter_column(table, column, type_=sa.String(length=16),
                            existing_type=sa.String(length=32))
    op.execute("ALTER TABLE studies DROP COLUMN offer_groups")
