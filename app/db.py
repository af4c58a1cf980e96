"""The database: engine (SQLite in WAL mode by default), sessions, and schema versioning.

Schema changes are explicit: `SCHEMA_VERSION` names the current layout, `MIGRATIONS[v]` turns
version v-1 into v. On start a new database gets the current tables; an older one is migrated
step by step in one transaction each; a newer one (written by newer code) is refused.
"""

from __future__ import annotations

import threading
from contextlib import contextmanager
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable, Iterator

from sqlalchemy import Connection, DateTime, Engine, create_engine, event, inspect, text
from sqlalchemy.engine import make_url
from sqlalchemy.orm import DeclarativeBase, Session, sessionmaker
from sqlalchemy.types import TypeDecorator

SCHEMA_VERSION = 5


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


class Busy(RuntimeError):
    """The database did not become free for a write in time: answered as 503 with Retry-After."""


READ, WRITE = "read", "write"


def make_engine(url: str, mode: str = WRITE, pool_size: int = 8, busy_timeout_s: float = 5.0,
                synchronous: str = "NORMAL") -> Engine:
    """An engine for one kind of transaction. On SQLite a read transaction is a plain (deferred)
    BEGIN: in WAL mode it never takes the write lock and never waits for a writer. A write
    transaction is BEGIN IMMEDIATE: it takes the write lock before its first read, so a
    read-then-write step (a move, an assignment) cannot interleave with another process's.
    Other backends use their own isolation (row locks where it matters; see assignment)."""
    u = make_url(url)
    if u.get_backend_name() != "sqlite":
        return create_engine(url, pool_pre_ping=True, pool_size=pool_size, max_overflow=pool_size, pool_timeout=10)
    if u.database and u.database != ":memory:" and not u.database.startswith("file:"):   # (file: URIs as given)
        Path(u.database).parent.mkdir(parents=True, exist_ok=True)
    engine = create_engine(url, connect_args={"check_same_thread": False, "timeout": busy_timeout_s},
                           pool_size=pool_size, max_overflow=pool_size, pool_timeout=10)

    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_conn, _record):
        # Let SQLAlchemy, not the sqlite3 module, say when a transaction begins (see below).
        dbapi_conn.isolation_level = None
        cur = dbapi_conn.cursor()
        cur.execute("PRAGMA journal_mode=WAL")
        cur.execute(f"PRAGMA synchronous={synchronous}")   # see Settings.sqlite_synchronous
        cur.execute("PRAGMA foreign_keys=ON")
        cur.execute(f"PRAGMA busy_timeout={int(busy_timeout_s * 1000)}")
        cur.close()

    begin = "BEGIN IMMEDIATE" if mode == WRITE else "BEGIN"

    @event.listens_for(engine, "begin")
    def _on_begin(conn: Connection):
        conn.exec_driver_sql(begin)

    return engine


def session_factory(engine: Engine) -> sessionmaker[Session]:
    return sessionmaker(engine, expire_on_commit=False)


class Database:
    """Where every request gets its transaction: `read()` or `write()`, each opened, used and
    ended within one call in one thread, so no lock or pooled connection is ever held across a
    dependency -> handler hop or while a response is sent.

    - `read()`: a consistent snapshot; flushing anything from it is an error (a write done in a
      read transaction would be lost silently otherwise).
    - `write()`: committed at the end of the block, rolled back on an exception. On SQLite the
      threads of one process queue for the write lock here, on a Python lock (fair and without
      polling), for at most `write_wait_s`; then `Busy` (503 Retry-After). Other processes on the
      same file wait in SQLite's busy handler (`busy_timeout_s`), then `Busy` too.
    """

    def __init__(self, url: str, pool_size: int = 40, write_wait_s: float = 10.0, busy_timeout_s: float = 5.0,
                 synchronous: str = "NORMAL"):
        self.url = url
        self.is_sqlite = make_url(url).get_backend_name() == "sqlite"
        self.write_wait_s = write_wait_s
        if self.is_sqlite:
            self.write_engine = make_engine(url, WRITE, 4, busy_timeout_s, synchronous)
            self.read_engine = make_engine(url, READ, pool_size, busy_timeout_s, synchronous)
        else:
            self.write_engine = self.read_engine = make_engine(url, WRITE, pool_size)
        self._writer = session_factory(self.write_engine)
        self._reader = session_factory(self.read_engine)
        event.listen(self._reader, "before_flush", _no_flush)
        self._lock = threading.Lock() if self.is_sqlite else None

    @property
    def engine(self) -> Engine:
        return self.write_engine

    def session(self) -> Session:
        """A plain session on the write engine (command-line tools, tests, start-up)."""
        return self._writer()

    __call__ = session          # a Database can stand where a sessionmaker did

    @contextmanager
    def read(self) -> Iterator[Session]:
        db = self._reader()
        try:
            yield db
        finally:
            db.close()      # ends the snapshot; loaded objects stay readable (detached, not expired)

    @contextmanager
    def write(self) -> Iterator[Session]:
        if self._lock is not None and not self._lock.acquire(timeout=self.write_wait_s):
            raise Busy(f"no write slot within {self.write_wait_s:g} s")
        try:
            db = self._writer()
            try:
                yield db
                db.commit()
            except BaseException:
                db.rollback()
                raise
            finally:
                db.close()
        finally:
            if self._lock is not None:
                self._lock.release()

    def check_writable(self) -> None:
        """Fail now, at start-up, if the database cannot be written (rather than at the first move)."""
        with self.write() as db:
            db.execute(text("UPDATE schema_version SET version = version"))

    def dispose(self) -> None:
        self.write_engine.dispose()
        if self.read_engine is not self.write_engine:
            self.read_engine.dispose()


def _no_flush(session: Session, _ctx, _instances) -> None:
    if session.new or session.dirty or session.deleted:
        raise RuntimeError("a change was made inside a read transaction; use Database.write()")


Migration = Callable[[Connection], None]


def _v2_researcher_tools(conn: Connection) -> None:
    """Version 2 (issue 5): agents, researcher logins and sessions; one stored game per agent and game."""
    from app import models as m

    for name in m.NEW_IN_V2:
        Base.metadata.tables[name].create(conn)
    next(i for i in m.Play.__table__.indexes if i.name == "ux_plays_agent_game").create(conn)


def _v3_resume_codes(conn: Connection) -> None:
    """Version 3 (issue 13): a resume code per participant (another browser must give it), failed
    logins in the database (one throttle for every worker)."""
    from app import models as m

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

    from app import models as m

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
    from app import models as m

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
