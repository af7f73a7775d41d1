"""Simulated participants, per-study stimulus keys, exclusion policy and catch trials

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-16 14:30:00
"""

import json
import secrets
from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0003"
down_revision: str | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

# The policy a study gets when it declares none (CONTRACTS C4); kept literal here so the
# migration never changes when the application's defaults do.
_DEFAULT_POLICY = {
    "min_watched_fraction": 0.95, "max_playback_errors": 0, "min_rt_ms": 200,
    "catch_trials": True, "identical_answers": True,
}


def upgrade() -> None:
    """Add the columns and give every existing study its own stimulus key and policy."""
    # Plain ADD COLUMN on both backends, never batch mode (see 0002: a table copy on
    # SQLite would cascade-delete the stored responses).
    op.add_column(
        "participants",
        sa.Column("simulated", sa.Boolean(), nullable=False, server_default=sa.false()),
    )
    op.add_column("studies", sa.Column("stimulus_key", sa.String(length=64), nullable=True))
    op.add_column("studies", sa.Column("exclusion_policy", sa.JSON(), nullable=True))
    op.add_column(
        "studies", sa.Column("catch_trials", sa.Integer(), nullable=False, server_default="0")
    )
    op.add_column("responses", sa.Column("catch_expected", sa.String(length=32), nullable=True))
    studies = sa.table(
        "studies", sa.column("id", sa.Integer()), sa.column("stimulus_key", sa.String()),
        sa.column("exclusion_policy", sa.JSON()),
    )
    bind = op.get_bind()
    for (study_id,) in bind.execute(sa.select(studies.c.id)).all():
        # A random key per study: the opaque clip names of one study say nothing about
        # another's, and nobody can derive them from the readable ids.
        bind.execute(
            studies.update().where(studies.c.id == study_id).values(
                stimulus_key=secrets.token_hex(32),
                exclusion_policy=json.loads(json.dumps(_DEFAULT_POLICY)),
            )
        )


def downgrade() -> None:
    """Drop the added columns (answers and participants stay)."""
    # Not batch mode, as in 0002: SQLite >= 3.35 drops a plain column in place.
    for table, column in (
        ("responses", "catch_expected"), ("studies", "catch_trials"),
        ("studies", "exclusion_policy"), ("studies", "stimulus_key"),
        ("participants", "simulated"),
    ):
        op.execute(f"ALTER TABLE {table} DROP COLUMN {column}")
