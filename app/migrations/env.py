"""Alembic's environment for airloc's database. app/schema.py runs it (`init_schema` at every
start, `airloc db upgrade`) with a connection already inside its one transaction, passed as
config.attributes["connection"]: the bridge from the old schema_version table, every revision
and the version stamp then commit together or not at all. Without one (a developer's own
`alembic` call), the URL in the config's sqlalchemy.url is opened with app/db.py's engine.

Only online migrations: revisions v3-v5 look at the database (what is there already) as the
hand-written migrations they replace did, so an offline SQL script (--sql) cannot be made.
"""

from alembic import context

from app import models  # noqa: F401  (registers the tables on Base.metadata, for autogenerate)
from app.db import Base, make_engine

config = context.config


def run(connection) -> None:
    context.configure(connection=connection, target_metadata=Base.metadata, compare_type=True,
                      # SQLite alters most things only by copying the table: batch operations
                      render_as_batch=connection.dialect.name == "sqlite")
    with context.begin_transaction():
        context.run_migrations()


if context.is_offline_mode():
    raise RuntimeError("airloc's migrations run on a database only (no --sql): they look at what is there")

connection = config.attributes.get("connection")
if connection is not None:
    run(connection)
else:
    engine = make_engine(config.get_main_option("sqlalchemy.url"))
    try:
        with engine.begin() as conn:
            run(conn)
    finally:
        engine.dispose()
