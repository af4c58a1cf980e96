"""The database: engines (SQLite in WAL mode by default, or PostgreSQL), and `Database`, the one
way to a transaction. The tables are app/models.py; their versions (Alembic's revisions) and
migrations app/schema.py.
"""

from __future__ import annotations

import logging
import sqlite3
import threading
import time
from contextlib import contextmanager
from datetime import datetime, timezone
from pathlib import Path
from typing import Iterator

from sqlalchemy import Connection, DateTime, Engine, create_engine, event, text
from sqlalchemy.engine import make_url
from sqlalchemy.orm import DeclarativeBase, Session, sessionmaker
from sqlalchemy.types import TypeDecorator

log = logging.getLogger("airloc.db")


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


# Pages of WAL after which a commit checkpoints the log into the database file itself (SQLite's
# own rule, its default 1000). A server checkpoints in a thread of its own (`Checkpointer`) and
# keeps this only as a backstop: the committing thread holds the write slot while it copies and
# fsyncs, and those fsyncs took 35-335 ms here, stopping every other write meanwhile.
AUTOCHECKPOINT_PAGES = 1000
BACKSTOP_PAGES = 20000          # ~80 MB of log


def make_engine(url: str, mode: str = WRITE, pool_size: int = 8, busy_timeout_s: float = 5.0,
                synchronous: str = "NORMAL", autocheckpoint_pages: int = AUTOCHECKPOINT_PAGES) -> Engine:
    """An engine for one kind of transaction. On SQLite a read transaction is a plain (deferred)
    BEGIN: in WAL mode it never takes the write lock and never waits for a writer. A write
    transaction is BEGIN IMMEDIATE: it takes the write lock before its first read, so a
    read-then-write step (a move, an assignment) cannot interleave with another process's.
    Other backends use their own isolation (row locks where it matters; see assignment)."""
    u = make_url(url)
    if u.get_backend_name() != "sqlite":
        # No pre-ping: it is a round trip (SELECT 1) before every transaction, an eighth of a move's.
        # A connection that PostgreSQL dropped (a restart) fails its request instead, answered as a
        # 503 "try again" (app/storage.py), and SQLAlchemy then replaces every pooled connection.
        # Connections are renewed after 30 min (a check of their age, no round trip), before a
        # proxy or firewall between machines drops them for being idle.
        return create_engine(url, pool_size=pool_size, max_overflow=pool_size, pool_timeout=10,
                             pool_recycle=1800)
    if u.database and u.database != ":memory:" and not u.database.startswith("file:"):   # (file: URIs as given)
        Path(u.database).parent.mkdir(parents=True, exist_ok=True)
    engine = create_engine(url, connect_args={"check_same_thread": False, "timeout": busy_timeout_s},
                           pool_size=pool_size, max_overflow=pool_size, pool_timeout=10)

    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_conn, _record):
        # Let SQLAlchemy, not the sqlite3 module, say when a transaction begins (see below).
        dbapi_conn.isolation_level = None
        cur = dbapi_conn.cursor()
        cur.execute(f"PRAGMA busy_timeout={int(busy_timeout_s * 1000)}")
        _wal(cur, busy_timeout_s)
        cur.execute(f"PRAGMA synchronous={synchronous}")   # see Settings.sqlite_synchronous
        cur.execute("PRAGMA foreign_keys=ON")
        cur.execute(f"PRAGMA wal_autocheckpoint={int(autocheckpoint_pages)}")
        cur.close()

    begin = "BEGIN IMMEDIATE" if mode == WRITE else "BEGIN"

    @event.listens_for(engine, "begin")
    def _on_begin(conn: Connection):
        conn.exec_driver_sql(begin)

    return engine


def _wal(cur, wait_s: float) -> None:
    """WAL mode, the file's own setting once made. Switching a new file to it takes a lock that
    SQLite's busy handler does not wait for: several processes opening a new database at once
    got "database is locked" at once. So: nothing to do where the file is in WAL already, and
    otherwise retry for at most `wait_s` (then the error, as any other busy wait ends)."""
    deadline = time.monotonic() + wait_s
    while True:
        try:
            if cur.execute("PRAGMA journal_mode").fetchone()[0].lower() != "wal":
                cur.execute("PRAGMA journal_mode=WAL")
            return
        except sqlite3.OperationalError as e:
            if "locked" not in str(e) or time.monotonic() > deadline:
                raise
            time.sleep(0.01)


def session_factory(engine: Engine) -> sessionmaker[Session]:
    return sessionmaker(engine, expire_on_commit=False)


class Database:
    """Where every request gets its transaction: `read()` or `write()`, each opened, used and
    ended within one call in one thread, so no lock or pooled connection is ever held across a
    dependency -> handler hop or while a response is sent.

    - `read()`: on SQLite a consistent snapshot; on PostgreSQL each statement's own (as its
      default isolation gives in a transaction too). Flushing anything from it is an error (a
      write done in a read transaction would be lost silently otherwise).
    - `write()`: committed at the end of the block, rolled back on an exception. On SQLite the
      threads of one process queue for the write lock here, on a Python lock (fair and without
      polling), for at most `write_wait_s`; then `Busy` (503 Retry-After). Other processes on the
      same file wait in SQLite's busy handler (`busy_timeout_s`), then `Busy` too.
    """

    def __init__(self, url: str, pool_size: int = 40, write_wait_s: float = 10.0, busy_timeout_s: float = 5.0,
                 synchronous: str = "NORMAL", background_checkpoint: bool = False):
        self.url = url
        self.is_sqlite = make_url(url).get_backend_name() == "sqlite"
        self.write_wait_s = write_wait_s
        if self.is_sqlite:
            # With `background_checkpoint` the owner runs a `Checkpointer` (the server does).
            pages = BACKSTOP_PAGES if background_checkpoint else AUTOCHECKPOINT_PAGES
            self.write_engine = make_engine(url, WRITE, 4, busy_timeout_s, synchronous, pages)
            self.read_engine = make_engine(url, READ, pool_size, busy_timeout_s, synchronous)
        else:
            # One pool; reads in autocommit. PostgreSQL's default isolation (READ COMMITTED) gives
            # each statement its own snapshot, inside a transaction or not, so a read transaction
            # there would see nothing more consistent and costs two more round trips (BEGIN,
            # ROLLBACK): a third of a one-query read's time.
            self.write_engine = make_engine(url, WRITE, pool_size)
            self.read_engine = self.write_engine.execution_options(isolation_level="AUTOCOMMIT")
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

    @contextmanager
    def autocommit(self) -> Iterator[Connection]:
        """PostgreSQL only: a pooled connection on which each statement is a transaction of its
        own (for a use case whose writes are one statement that checks what it read itself:
        app/services/next_move.py, try_move_at_once). SQLite's writes go through `write()`."""
        if self.is_sqlite:
            raise RuntimeError("autocommit() is for PostgreSQL; on SQLite every write goes through write()")
        with self.read_engine.connect() as conn:
            yield conn

    def check_writable(self) -> None:
        """Fail now, at start-up, if the database cannot be written (rather than at the first move)."""
        with self.write() as db:
            db.execute(text("UPDATE alembic_version SET version_num = version_num"))

    def dispose(self) -> None:
        self.write_engine.dispose()
        if self.is_sqlite:                  # (on PostgreSQL the read engine shares the write pool)
            self.read_engine.dispose()


class Checkpointer:
    """Copies SQLite's write-ahead log into the database file every `every_s`, in a thread of its
    own, so that no request's commit does it (see AUTOCHECKPOINT_PAGES). PASSIVE: it never waits
    for a reader or a writer, and they never wait for it; what it cannot copy yet it copies the
    next time. Several processes on one file may each run one (a busy checkpoint is skipped).
    Nothing to do on PostgreSQL."""

    def __init__(self, database: Database, every_s: float = 1.0):
        self.database, self.every_s = database, every_s
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.runs = 0

    def start(self) -> None:
        if self.database.is_sqlite and self._thread is None:
            self._thread = threading.Thread(target=self._loop, name="sqlite-checkpoint", daemon=True)
            self._thread.start()

    def checkpoint(self) -> tuple[int, int, int]:
        """One PASSIVE checkpoint now: (busy, frames in the log, frames copied), as SQLite says."""
        raw = self.database.read_engine.raw_connection()      # autocommit: no BEGIN around it
        try:
            cur = raw.cursor()
            row = cur.execute("PRAGMA wal_checkpoint(PASSIVE)").fetchone()
            cur.close()
        finally:
            raw.close()
        self.runs += 1
        return tuple(row)

    def _loop(self) -> None:
        failing = False
        while not self._stop.wait(self.every_s):
            try:
                self.checkpoint()
                failing = False
            except Exception as e:      # noqa: BLE001 - the backstop still checkpoints; said once per spell
                if not failing:
                    log.warning("WAL checkpoint failed (%s: %s); retrying every %g s, and commits still "
                                "checkpoint past %d pages", type(e).__name__, e, self.every_s, BACKSTOP_PAGES)
                failing = True

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(10)
            self._thread = None


def _no_flush(session: Session, _ctx, _instances) -> None:
    if session.new or session.dirty or session.deleted:
        raise RuntimeError("a change was made inside a read transaction; use Database.write()")
