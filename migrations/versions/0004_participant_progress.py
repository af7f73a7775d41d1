"""participants.progress: one index into the session's steps replaces state and answered

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-16 15:00:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0004"
down_revision: str | None = "0003"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

# The session's steps: 0 consent, 1 demographics, 2 instructions, 3 + i trial i, then
# 3 + trial_count post-study and 4 + trial_count done (study.progress; literal here so
# the migration never changes with the application).
_TRIAL_COUNT = "(SELECT trial_count FROM studies WHERE studies.id = participants.study_id)"


def upgrade() -> None:
    """Derive the progress index from state and answered, then drop those two columns."""
    op.add_column(
        "participants", sa.Column("progress", sa.Integer(), nullable=False, server_default="0")
    )
    # A participant in "trials" with nothing answered may not have seen the instructions
    # (the browser kept that step); they get the instructions again, which is harmless.
    op.execute(
        "UPDATE participants SET progress = CASE state "
        "WHEN 'consent' THEN 0 WHEN 'demographics' THEN 1 "
        "WHEN 'trials' THEN CASE WHEN answered = 0 THEN 2 ELSE 3 + answered END "
        f"WHEN 'post' THEN 3 + {_TRIAL_COUNT} "
        f"ELSE 4 + {_TRIAL_COUNT} END"
    )
    # Plain DROP COLUMN (not batch mode, which copies the table on SQLite; see 0002).
    op.execute("ALTER TABLE participants DROP COLUMN state")
    op.execute("ALTER TABLE participants DROP COLUMN answered")


def downgrade() -> None:
    """Restore state and answered from the progress index, then drop it."""
    op.add_column(
        "participants",
        sa.Column("state", sa.String(length=16), nullable=False, server_default="consent"),
    )
    op.add_column(
        "participants", sa.Column("answered", sa.Integer(), nullable=False, server_default="0")
    )
    op.execute(
        "UPDATE participants SET "
        "state = CASE WHEN progress = 0 THEN 'consent' WHEN progress = 1 THEN 'demographics' "
        f"WHEN progress < 3 + {_TRIAL_COUNT} THEN 'trials' "
        f"WHEN progress = 3 + {_TRIAL_COUNT} THEN 'post' ELSE 'done' END, "
        f"answered = CASE WHEN progress <= 3 THEN 0 WHEN progress > 3 + {_TRIAL_COUNT} "
        f"THEN {_TRIAL_COUNT} ELSE progress - 3 END"
    )
    op.execute("ALTER TABLE participants DROP COLUMN progress")
