"""Schema version 2 (issue 5): agents, researcher logins and sessions; one stored game per agent
and game (a partial unique index on plays).

Revision ID: v2
Revises: v1
Create Date: 2026-12-12
"""
from typing import Sequence, Union

import sqlalchemy as sa
from alembic import op

revision: str = "v2"
down_revision: Union[str, Sequence[str], None] = "v1"
branch_labels: Union[str, Sequence[str], None] = None
depends_on: Union[str, Sequence[str], None] = None


def upgrade() -> None:
    op.create_table("agents",
        sa.Column("name", sa.String(length=128), nullable=False),
        sa.Column("spec", sa.String(length=1000), nullable=False),
        sa.Column("kind", sa.String(length=40), nullable=False),
        sa.Column("checkpoint_path", sa.String(length=1000), nullable=True),
        sa.Column("checkpoint_sha256", sa.String(length=64), nullable=True),
        sa.Column("origin", sa.String(length=12), nullable=False),
        sa.Column("study_id", sa.String(length=40), nullable=True),
        sa.Column("meta", sa.JSON(), nullable=True),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.ForeignKeyConstraint(["study_id"], ["studies.id"]),
        sa.PrimaryKeyConstraint("name")
    )
    op.create_table("researcher_credentials",
        sa.Column("username", sa.String(length=64), nullable=False),
        sa.Column("password_hash", sa.String(length=300), nullable=False),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.PrimaryKeyConstraint("username")
    )
    op.create_table("researcher_sessions",
        sa.Column("token_hash", sa.String(length=64), nullable=False),
        sa.Column("username", sa.String(length=64), nullable=False),
        sa.Column("csrf_token", sa.String(length=64), nullable=False),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.Column("last_seen_at", sa.DateTime(), nullable=False),
        sa.Column("expires_at", sa.DateTime(), nullable=False),
        sa.PrimaryKeyConstraint("token_hash")
    )
    op.create_index("ux_plays_agent_game", "plays", ["actor", "game_key"], unique=True,
                    sqlite_where=sa.text("actor_kind = 'agent'"), postgresql_where=sa.text("actor_kind = 'agent'"))


def downgrade() -> None:
    op.drop_index("ux_plays_agent_game", table_name="plays")
    for name in ("researcher_sessions", "researcher_credentials", "agents"):
        op.drop_table(name)
