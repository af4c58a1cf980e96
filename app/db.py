"""The database: engine (SQLite in WAL mode by default), sessions, and schema versioning.

Schema changes are explicit: `SCHEMA_VERSION` names the current layout, `MIGRATIONS[v]` turns
version v-1 into v. On start a new database gets the current tables; an older one is migrated
step by step in one transaction each; a newer one (written by newer code) is refused.
"""

from __future__ import annotations

from datetime import datetime, timezone
from pathlib import Path
from typing import Callable

from sqlalchemy import Connection, DateTime, Engine, create_engine, event, inspect, text
from sqlalchemy.engine import make_url
from sqlalchemy.orm import DeclarativeBase, Session, sessionmaker
from sqlalchemy.types import TypeDecorator

SCHEMA_VERSION = 2


class SchemaError(RuntimeError):
    pass


class UTCDateTime(TypeDecorator):
    """Timezone-aware UTC datetimes on every backend (SQLite keeps no zone: store naive UTC)."""

    impl = DateTime
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect):
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("naive datetime given to a UTC column")
        return value.astimezone(timezone.utc).replace(tzinfo=None)

    def process_result_value(self, value: datetime | None, dialect):
        return None if value is None else value.replace(tzinfo=timezone.utc)


class Base(DeclarativeBase):
    pass


def make_engine(url: str) -> Engine:
    u = make_url(url)
    if u.get_backend_name() != "sqlite":
        return create_engine(url, pool_pre_ping=True)
    if u.database and u.database != ":memory:":
        Path(u.database).parent.mkdir(parents=True, exist_ok=True)
    engine = create_engine(url, connect_args={"check_same_thread": False, "timeout": 15})

    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_conn, _record):
        # Let SQLAlchemy, not the sqlite3 module, say when a transaction begins (see below).
        dbapi_conn.isolation_level = None
        cur = dbapi_conn.cursor()
        cur.execute("PRAGMA journal_mode=WAL")
        cur.execute("PRAGMA synchronous=FULL")      # a committed move survives a power cut
        cur.execute("PRAGMA foreign_keys=ON")
        cur.execute("PRAGMA busy_timeout=15000")
        cur.close()

    @event.listens_for(engine, "begin")
    def _on_begin(conn: Connection):
        # Take the write lock at the start: read-then-write steps (a move, an assignment) then
        # cannot interleave with another request's, even across server processes.
        conn.exec_driver_sql("BEGIN IMMEDIATE")

    return engine


def session_factory(engine: Engine) -> sessionmaker[Session]:
    return sessionmaker(engine, expire_on_commit=False)


Migration = Callable[[Connection], None]


def _v2_researcher_tools(conn: Connection) -> None:
    """Version 2 (issue 5): agents, researcher logins and sessions; one stored game per agent and game."""
    from app import models as m

    for name in m.NEW_IN_V2:
        Base.metadata.tables[name].create(conn)
    next(i for i in m.Play.__table__.indexes if i.name == "ux_plays_agent_game").create(conn)


# MIGRATIONS[v] upgrades a version v-1 database to version v. Version 1 is the first layout.
MIGRATIONS: dict[int, Migration] = {2: _v2_researcher_tools}


def _version(conn: Connection) -> int | None:
    if not inspect(conn).has_table("schema_version"):
        return None
    row = conn.execute(text("SELECT version FROM schema_version")).first()
    return None if row is None else int(row[0])


def init_schema(engine: Engine, migrations: dict[int, Migration] | None = None,
                target: int = SCHEMA_VERSION) -> int:
    """Create or migrate the schema to `target`; returns the version found before (0 = new)."""
    from app import models  # noqa: F401  (registers the tables on Base.metadata)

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
