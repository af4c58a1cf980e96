"""The database's layout over time: `SCHEMA_VERSION` names the current one, `MIGRATIONS[v]`
turns version v-1 into v. On start a new database gets the current tables; an older one is
migrated step by step in one transaction each; a newer one (written by newer code) is refused.
(Apart from app/db.py so that the engine module never imports the tables.)
"""

from __future__ import annotations

from typing import Callable

from sqlalchemy import Connection, Engine, inspect, text

from app import models as m
from app.db import Base

SCHEMA_VERSION = 5


class SchemaError(RuntimeError):
    pass


Migration = Callable[[Connection], None]


def _v2_researcher_tools(conn: Connection) -> None:
    """Version 2 (issue 5): agents, researcher logins and sessions; one stored game per agent and game."""
    for name in m.NEW_IN_V2:
        Base.metadata.tables[name].create(conn)
    next(i for i in m.Play.__table__.indexes if i.name == "ux_plays_agent_game").create(conn)


def _v3_resume_codes(conn: Connection) -> None:
    """Version 3 (issue 13): a resume code per participant (another browser must give it), failed
    logins in the database (one throttle for every worker)."""
    # (v2 creates its tables from today's models, so a column of v3 may be there already)
    for table, column, sql_type in (("participants", "resume_code", "VARCHAR(16)"),):
        if column not in {c["name"] for c in inspect(conn).get_columns(table)}:
            conn.execute(text(f"ALTER TABLE {table} ADD COLUMN {column} {sql_type}"))
    for name in m.NEW_IN_V3:
        Base.metadata.tables[name].create(conn, checkfirst=True)


def _v4_study_options(conn: Connection) -> None:
    """Version 4 (issue 12): pilot runs (a flag per participant, a pilot link per study), the
    page's device report, the comprehension check and the questionnaire's answers."""
    from sqlalchemy.schema import CreateColumn

    # (v2 creates its tables from today's models, so these columns may be there already)
    for table, columns in m.NEW_COLUMNS_IN_V4.items():
        have = {c["name"] for c in inspect(conn).get_columns(table)}
        for name in columns:
            if name not in have:
                ddl = CreateColumn(Base.metadata.tables[table].c[name]).compile(dialect=conn.dialect)
                conn.execute(text(f"ALTER TABLE {table} ADD COLUMN {ddl}"))


def _v5_agent_jobs(conn: Connection) -> None:
    """Version 5 (issues 13, 14): agent jobs in the database (app/worker.py plays them), so several
    web workers and `airloc worker` processes share one queue."""
    # (v2 creates its tables from today's models, so the table may be there already)
    for name in m.NEW_IN_V5:
        Base.metadata.tables[name].create(conn, checkfirst=True)


# MIGRATIONS[v] upgrades a version v-1 database to version v. Version 1 is the first layout.
MIGRATIONS: dict[int, Migration] = {2: _v2_researcher_tools, 3: _v3_resume_codes, 4: _v4_study_options,
                                    5: _v5_agent_jobs}


def _version(conn: Connection) -> int | None:
    if not inspect(conn).has_table("schema_version"):
        return None
    row = conn.execute(text("SELECT version FROM schema_version")).first()
    return None if row is None else int(row[0])


def init_schema(engine: Engine, migrations: dict[int, Migration] | None = None,
                target: int = SCHEMA_VERSION) -> int:
    """Create or migrate the schema to `target`; returns the version found before (0 = new)."""
    migrations = MIGRATIONS if migrations is None else migrations
    with engine.begin() as conn:
        found = _version(conn)
        if found is None:
            if inspect(conn).get_table_names():
                raise SchemaError("the database has tables but no schema_version: it was not made by "
                                  "airloc; point --db at a new file")
            Base.metadata.create_all(conn)
            conn.execute(text("CREATE TABLE schema_version (version INTEGER NOT NULL)"))
            conn.execute(text("INSERT INTO schema_version (version) VALUES (:v)"), {"v": target})
            return 0
    if found > target:
        raise SchemaError(f"the database is at schema version {found}, newer than this code's {target}; "
                          f"upgrade airloc or use another database")
    for v in range(found + 1, target + 1):
        if v not in migrations:
            raise SchemaError(f"no migration from schema version {v - 1} to {v}")
        with engine.begin() as conn:
            migrations[v](conn)
            conn.execute(text("UPDATE schema_version SET version = :v"), {"v": v})
    return found
