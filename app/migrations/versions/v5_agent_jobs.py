"""Schema version 5 (issues 13, 14): agent jobs in the database (app/worker.py plays them), so
several web workers and `airloc worker` processes share one queue.

Revision ID: v5
Revises: v4
Create Date: 2026-12-15

It creates the table only where it is missing, as the hand-written migration it replaces did.
"""
from typing import Sequence, Union

import sqlalchemy as sa
from alembic import op

revision: str = "v5"
down_revision: Union[str, Sequence[str], None] = "v4"
branch_labels: Union[str, Sequence[str], None] = None
depends_on: Union[str, Sequence[str], None] = None


def upgrade() -> None:
    if sa.inspect(op.get_bind()).has_table("agent_jobs"):
        return
    op.create_table("agent_jobs",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("job_id", sa.Integer(), nullable=False),
        sa.Column("study_id", sa.String(length=40), nullable=False),
        sa.Column("agent", sa.String(length=128), nullable=False),
        sa.Column("game_key", sa.String(length=200), nullable=False),
        sa.Column("game", sa.JSON(), nullable=False),
        sa.Column("priority", sa.String(length=12), nullable=False),
        sa.Column("status", sa.String(length=8), nullable=False),
        sa.Column("computed", sa.Boolean(), nullable=True),
        sa.Column("error", sa.Text(), nullable=True),
        sa.Column("attempts", sa.Integer(), nullable=False),
        sa.Column("claimed_by", sa.String(length=128), nullable=True),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.Column("started_at", sa.DateTime(), nullable=True),
        sa.Column("heartbeat_at", sa.DateTime(), nullable=True),
        sa.Column("finished_at", sa.DateTime(), nullable=True),
        sa.ForeignKeyConstraint(["study_id"], ["studies.id"]),
        sa.PrimaryKeyConstraint("id")
    )
    op.create_index("ix_agent_jobs_claim", "agent_jobs", ["status", "priority", "id"], unique=False)
    op.create_index("ix_agent_jobs_study_agent", "agent_jobs", ["study_id", "agent", "job_id"], unique=False)
    op.create_index("ux_agent_jobs_open", "agent_jobs", ["study_id", "agent", "game_key"], unique=True,
                    sqlite_where=sa.text("status IN ('queued', 'running')"),
                    postgresql_where=sa.text("status IN ('queued', 'running')"))


def downgrade() -> None:
    op.drop_table("agent_jobs")
