"""Schema version 1: the first layout (studies, participants, refusals, games, plays, moves,
patch_tokens, events), as airloc's first web study created it.

Revision ID: v1
Revises:
Create Date: 2026-12-12

A revision names its tables and columns itself (never app.models, which moves on): what it does
must stay what it did for every database that ran it. (app/db.py's UTCDateTime is a DATETIME
in the database: sa.DateTime here.)
"""
from typing import Sequence, Union

import sqlalchemy as sa
from alembic import op

revision: str = "v1"
down_revision: Union[str, Sequence[str], None] = None
branch_labels: Union[str, Sequence[str], None] = None
depends_on: Union[str, Sequence[str], None] = None


def upgrade() -> None:
    op.create_table("games",
        sa.Column("key", sa.String(length=200), nullable=False),
        sa.Column("dataset_hash", sa.String(length=64), nullable=False),
        sa.Column("area_id", sa.String(length=200), nullable=False),
        sa.Column("split", sa.String(length=8), nullable=False),
        sa.Column("start_row", sa.Integer(), nullable=False),
        sa.Column("start_col", sa.Integer(), nullable=False),
        sa.Column("goal_row", sa.Integer(), nullable=False),
        sa.Column("goal_col", sa.Integer(), nullable=False),
        sa.Column("max_moves", sa.Integer(), nullable=False),
        sa.Column("difficulty", sa.Integer(), nullable=False),
        sa.PrimaryKeyConstraint("key")
    )
    op.create_table("studies",
        sa.Column("id", sa.String(length=40), nullable=False),
        sa.Column("title", sa.String(length=200), nullable=False),
        sa.Column("definition", sa.JSON(), nullable=False),
        sa.Column("definition_sha256", sa.String(length=64), nullable=False),
        sa.Column("dataset_hash", sa.String(length=64), nullable=False),
        sa.Column("is_open", sa.Boolean(), nullable=False),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.Column("updated_at", sa.DateTime(), nullable=False),
        sa.PrimaryKeyConstraint("id")
    )
    op.create_table("participants",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("study_id", sa.String(length=40), nullable=False),
        sa.Column("external_id", sa.String(length=128), nullable=False),
        sa.Column("id_source", sa.String(length=16), nullable=False),
        sa.Column("prolific_study_id", sa.String(length=128), nullable=True),
        sa.Column("prolific_session_id", sa.String(length=128), nullable=True),
        sa.Column("cookie_hash", sa.String(length=64), nullable=False),
        sa.Column("state", sa.String(length=16), nullable=False),
        sa.Column("completion_code", sa.String(length=64), nullable=False),
        sa.Column("consented_at", sa.DateTime(), nullable=False),
        sa.Column("last_seen_at", sa.DateTime(), nullable=False),
        sa.Column("scored_started_at", sa.DateTime(), nullable=True),
        sa.Column("finished_at", sa.DateTime(), nullable=True),
        sa.Column("user_agent", sa.String(length=400), nullable=True),
        sa.ForeignKeyConstraint(["study_id"], ["studies.id"]),
        sa.PrimaryKeyConstraint("id"),
        sa.UniqueConstraint("cookie_hash"),
        sa.UniqueConstraint("study_id", "external_id")
    )
    op.create_table("refusals",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("study_id", sa.String(length=40), nullable=False),
        sa.Column("at", sa.DateTime(), nullable=False),
        sa.ForeignKeyConstraint(["study_id"], ["studies.id"]),
        sa.PrimaryKeyConstraint("id")
    )
    op.create_table("plays",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("token", sa.String(length=64), nullable=False),
        sa.Column("study_id", sa.String(length=40), nullable=True),
        sa.Column("game_key", sa.String(length=200), nullable=False),
        sa.Column("actor", sa.String(length=128), nullable=False),
        sa.Column("actor_kind", sa.String(length=8), nullable=False),
        sa.Column("participant_id", sa.Integer(), nullable=True),
        sa.Column("practice", sa.Boolean(), nullable=False),
        sa.Column("ordinal", sa.Integer(), nullable=False),
        sa.Column("status", sa.String(length=10), nullable=False),
        sa.Column("time_limit_s", sa.Float(), nullable=True),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.Column("started_at", sa.DateTime(), nullable=True),
        sa.Column("deadline_at", sa.DateTime(), nullable=True),
        sa.Column("ended_at", sa.DateTime(), nullable=True),
        sa.Column("outcome", sa.String(length=16), nullable=True),
        sa.Column("n_moves", sa.Integer(), nullable=False),
        sa.Column("final_row", sa.Integer(), nullable=True),
        sa.Column("final_col", sa.Integer(), nullable=True),
        sa.Column("meta", sa.JSON(), nullable=True),
        sa.ForeignKeyConstraint(["game_key"], ["games.key"]),
        sa.ForeignKeyConstraint(["participant_id"], ["participants.id"]),
        sa.ForeignKeyConstraint(["study_id"], ["studies.id"]),
        sa.PrimaryKeyConstraint("id"),
        sa.UniqueConstraint("token")
    )
    op.create_index("ix_plays_participant", "plays", ["participant_id"], unique=False)
    op.create_index("ix_plays_study_game", "plays", ["study_id", "game_key"], unique=False)
    op.create_table("events",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("study_id", sa.String(length=40), nullable=False),
        sa.Column("participant_id", sa.Integer(), nullable=True),
        sa.Column("play_id", sa.Integer(), nullable=True),
        sa.Column("kind", sa.String(length=32), nullable=False),
        sa.Column("at", sa.DateTime(), nullable=False),
        sa.Column("client_ms", sa.Float(), nullable=True),
        sa.Column("detail", sa.JSON(), nullable=True),
        sa.ForeignKeyConstraint(["participant_id"], ["participants.id"]),
        sa.ForeignKeyConstraint(["play_id"], ["plays.id"]),
        sa.ForeignKeyConstraint(["study_id"], ["studies.id"]),
        sa.PrimaryKeyConstraint("id")
    )
    op.create_index("ix_events_participant", "events", ["participant_id"], unique=False)
    op.create_table("moves",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("play_id", sa.Integer(), nullable=False),
        sa.Column("step", sa.Integer(), nullable=False),
        sa.Column("action", sa.Integer(), nullable=False),
        sa.Column("from_row", sa.Integer(), nullable=False),
        sa.Column("from_col", sa.Integer(), nullable=False),
        sa.Column("to_row", sa.Integer(), nullable=False),
        sa.Column("to_col", sa.Integer(), nullable=False),
        sa.Column("outcome", sa.String(length=16), nullable=False),
        sa.Column("server_at", sa.DateTime(), nullable=False),
        sa.Column("reaction_ms", sa.Float(), nullable=True),
        sa.Column("time_left_s", sa.Float(), nullable=True),
        sa.Column("probs", sa.JSON(), nullable=True),
        sa.Column("think_ms", sa.Float(), nullable=True),
        sa.ForeignKeyConstraint(["play_id"], ["plays.id"]),
        sa.PrimaryKeyConstraint("id"),
        sa.UniqueConstraint("play_id", "step")
    )
    op.create_table("patch_tokens",
        sa.Column("token", sa.String(length=64), nullable=False),
        sa.Column("play_id", sa.Integer(), nullable=False),
        sa.Column("role", sa.String(length=8), nullable=False),
        sa.Column("row", sa.Integer(), nullable=False),
        sa.Column("col", sa.Integer(), nullable=False),
        sa.ForeignKeyConstraint(["play_id"], ["plays.id"]),
        sa.PrimaryKeyConstraint("token"),
        sa.UniqueConstraint("play_id", "role", "row", "col")
    )


def downgrade() -> None:
    for name in ("patch_tokens", "moves", "events", "plays", "refusals", "participants", "studies", "games"):
        op.drop_table(name)
