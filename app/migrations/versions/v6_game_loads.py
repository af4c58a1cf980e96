"""Schema version 6 (issue 13): `game_loads`, each scored game's number of holders per study, so
that a scored assignment (under the study's lock) reads one row per game rather than counting
every scored play of the study. Filled here from the plays, by the rule of
app/services/assignment.py (`counted`).

Revision ID: v6
Revises: v5
Create Date: 2026-12-18
"""
from typing import Sequence, Union

import sqlalchemy as sa
from alembic import op

revision: str = "v6"
down_revision: Union[str, Sequence[str], None] = "v5"
branch_labels: Union[str, Sequence[str], None] = None
depends_on: Union[str, Sequence[str], None] = None


def upgrade() -> None:
    op.create_table("game_loads",
        sa.Column("study_id", sa.String(length=40), nullable=False),
        sa.Column("game_key", sa.String(length=200), nullable=False),
        sa.Column("holders", sa.Integer(), nullable=False),
        sa.ForeignKeyConstraint(["game_key"], ["games.key"]),
        sa.ForeignKeyConstraint(["study_id"], ["studies.id"]),
        sa.PrimaryKeyConstraint("study_id", "game_key")
    )
    plays = sa.table("plays", sa.column("study_id"), sa.column("game_key"), sa.column("participant_id"),
                     sa.column("practice", sa.Boolean), sa.column("actor_kind"), sa.column("status"))
    people = sa.table("participants", sa.column("id"), sa.column("state"), sa.column("pilot", sa.Boolean))
    held = (sa.select(plays.c.study_id, plays.c.game_key, sa.func.count())
            .select_from(plays.join(people, people.c.id == plays.c.participant_id))
            .where(plays.c.study_id.is_not(None), plays.c.practice.is_(False), plays.c.actor_kind == "human",
                   plays.c.status != "released", people.c.state != "withdrawn", people.c.pilot.is_(False))
            .group_by(plays.c.study_id, plays.c.game_key))
    loads = sa.table("game_loads", sa.column("study_id"), sa.column("game_key"), sa.column("holders"))
    op.execute(sa.insert(loads).from_select(["study_id", "game_key", "holders"], held))


def downgrade() -> None:
    op.drop_table("game_loads")
