"""Schema version 4 (issue 12): pilot runs (a flag per participant, a pilot link per study), the
page's device report, the comprehension check and the questionnaire's answers.

Revision ID: v4
Revises: v3
Create Date: 2026-12-15

It adds only the columns that are missing, as the hand-written migration it replaces did.
"""
from typing import Sequence, Union

import sqlalchemy as sa
from alembic import op

revision: str = "v4"
down_revision: Union[str, Sequence[str], None] = "v3"
branch_labels: Union[str, Sequence[str], None] = None
depends_on: Union[str, Sequence[str], None] = None


def columns() -> dict[str, list[sa.Column]]:
    return {"participants": [sa.Column("pilot", sa.Boolean(), server_default=sa.text("false"), nullable=False),
                             sa.Column("device", sa.JSON(), nullable=True),
                             sa.Column("comprehension_at", sa.DateTime(), nullable=True),
                             sa.Column("questionnaire", sa.JSON(), nullable=True),
                             sa.Column("questionnaire_at", sa.DateTime(), nullable=True)],
            "studies": [sa.Column("pilot_token", sa.String(length=64), nullable=True)]}


def upgrade() -> None:
    inspector = sa.inspect(op.get_bind())
    for table, cols in columns().items():
        have = {c["name"] for c in inspector.get_columns(table)}
        for col in cols:
            if col.name not in have:
                op.add_column(table, col)


def downgrade() -> None:
    for table, cols in columns().items():
        for col in reversed(cols):
            op.drop_column(table, col.name)
