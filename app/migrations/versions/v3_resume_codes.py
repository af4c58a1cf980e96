"""Schema version 3 (issue 13): a resume code per participant (another browser must give it),
failed logins in the database (one throttle for every worker).

Revision ID: v3
Revises: v2
Create Date: 2026-12-15

It adds only what is missing, as the hand-written migration it replaces did (a database made
while this version was in progress may have some of it already).
"""
from typing import Sequence, Union

import sqlalchemy as sa
from alembic import op

revision: str = "v3"
down_revision: Union[str, Sequence[str], None] = "v2"
branch_labels: Union[str, Sequence[str], None] = None
depends_on: Union[str, Sequence[str], None] = None


def upgrade() -> None:
    have = sa.inspect(op.get_bind())
    if "resume_code" not in {c["name"] for c in have.get_columns("participants")}:
        op.add_column("participants", sa.Column("resume_code", sa.String(length=16), nullable=True))
    if not have.has_table("login_attempts"):
        op.create_table("login_attempts",
            sa.Column("id", sa.Integer(), nullable=False),
            sa.Column("username", sa.String(length=64), nullable=False),
            sa.Column("client", sa.String(length=64), nullable=False),
            sa.Column("ok", sa.Boolean(), nullable=False),
            sa.Column("at", sa.DateTime(), nullable=False),
            sa.PrimaryKeyConstraint("id")
        )
        op.create_index("ix_login_attempts_at", "login_attempts", ["at"], unique=False)


def downgrade() -> None:
    op.drop_table("login_attempts")
    op.drop_column("participants", "resume_code")
