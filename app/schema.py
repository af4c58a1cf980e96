"""The database's layout over time, as Alembic revisions in app/migrations/versions/: `v1` is the
first layout and each later `vN` turns schema version N-1 into N; `SCHEMA_VERSION` is the number
of the newest (the head). `init_schema` runs at every start (`airloc serve`, `airloc worker`, the
`airloc study` tools) and in `airloc db upgrade`:

- a new (empty) database gets its tables by running every revision from v1, the path every
  older database took, so a new database checks the revisions themselves (tests/app/test_web_db.py
  also compares the result with app/models.py);
- a database at an older revision is upgraded to the head;
- a database from before Alembic (its version N in a one-row `schema_version` table) is stamped
  with revision vN, its `schema_version` table dropped (the version is then only in Alembic's
  `alembic_version`: one record of it, never two that could disagree), and upgraded;
- a database at a revision this code does not know (a newer airloc upgraded it) is refused, and
  so is one with tables but no version at all (it was not made by airloc).

All of it is one transaction: the bridge, every revision and the new stamp commit together or
not at all (SQLite and PostgreSQL both run DDL in a transaction), so a failed upgrade leaves the
database as it was, old `schema_version` table included. The transaction takes the write lock
first (SQLite: the write engine's BEGIN IMMEDIATE; PostgreSQL: an advisory lock), so processes
that start together upgrade once and the others find the head.

Alembic is configured in code (`alembic_config`): no alembic.ini. A new revision, after changing
app/models.py (a database at the head in var/dev.sqlite, say):

    .venv/bin/python -c "from alembic import command; from app.schema import alembic_config; \\
        command.revision(alembic_config('sqlite:///var/dev.sqlite'), 'what changed', autogenerate=True, rev_id='v6')"

then make the new file self-contained (its own column types, never app.models), raise
`SCHEMA_VERSION`, and run tests/app/test_web_db.py (the head must be v<SCHEMA_VERSION>, and the
revisions must end at exactly the models, on SQLite and PostgreSQL).
(Apart from app/db.py so that the engine module never imports Alembic or the tables.)
"""

from __future__ import annotations

import logging
import re
import threading
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Connection, Engine, inspect, text

SCHEMA_VERSION = 6
MIGRATIONS = Path(__file__).resolve().parent / "migrations"
VERSION_TABLE = "alembic_version"
LEGACY_TABLE = "schema_version"          # before Alembic: one row, the version's number
LEGACY_NEWEST = 5                        # the last version that table ever held
_PG_LOCK = 0x6169726C6F63                # pg_advisory_xact_lock key ("airloc")
# Alembic's command runs env.py through module-level proxies (alembic.context, alembic.op): one
# thread of a process at a time, whatever database each is on
_ALEMBIC = threading.Lock()

log = logging.getLogger("airloc.schema")


class SchemaError(RuntimeError):
    pass


def revision(version: int) -> str:
    """The Alembic revision of a schema version: v1, v2, ..."""
    return f"v{version}"


def version_of(rev: str) -> int | None:
    m = re.fullmatch(r"v(\d+)", rev)
    return int(m.group(1)) if m else None


def alembic_config(url: str | None = None, script_location: str | Path | None = None) -> Config:
    """Alembic's configuration, in code. With `url`, Alembic's own commands open that database
    (env.py, with app/db.py's engine); `init_schema` passes its connection instead."""
    cfg = Config()
    cfg.set_main_option("script_location", str(script_location or MIGRATIONS))
    cfg.set_main_option("path_separator", "os")
    if url:
        cfg.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    return cfg


@lru_cache(maxsize=8)
def _known(script_location: str) -> tuple[str, tuple[str, ...]]:
    """(the head, every revision) of a script folder, read once per process."""
    script = ScriptDirectory.from_config(alembic_config(script_location=script_location))
    heads = script.get_heads()
    if len(heads) != 1:
        raise SchemaError(f"the migrations in {script_location} have {len(heads)} heads {heads}: merge them")
    return heads[0], tuple(r.revision for r in script.walk_revisions())


@dataclass(frozen=True)
class Found:
    """What a database says about its schema (reading it changes nothing)."""

    revision: str | None        # its Alembic revision
    legacy: int | None          # the number in the old schema_version table (from before Alembic)
    tables: bool                # any table besides alembic_version (schema_version counts)

    @property
    def empty(self) -> bool:
        return self.revision is None and self.legacy is None and not self.tables


def inspect_version(conn: Connection) -> Found:
    names = set(inspect(conn).get_table_names())
    rev = None
    if VERSION_TABLE in names:
        heads = MigrationContext.configure(conn).get_current_heads()
        if len(heads) > 1:
            raise SchemaError(f"the database is at several schema revisions at once {heads}: not airloc's history")
        rev = heads[0] if heads else None
    legacy = None
    if LEGACY_TABLE in names:
        row = conn.execute(text(f"SELECT version FROM {LEGACY_TABLE}")).first()
        legacy = None if row is None else int(row[0])
    return Found(rev, legacy, bool(names - {VERSION_TABLE}))


def current_version(engine: Engine) -> int | None:
    """The database's schema version (its revision's number, or the old table's); None: none."""
    with engine.connect() as conn:
        found = inspect_version(conn)
    return found.legacy if found.revision is None else version_of(found.revision)


def init_schema(engine: Engine, target: int = SCHEMA_VERSION, *, script_location: str | Path | None = None) -> int:
    """Create, bridge or upgrade the schema to version `target` (revision v<target>) in one
    transaction; returns the version found before (0 = a new database). `script_location`:
    another migrations folder (tests)."""
    where = str(script_location or MIGRATIONS)
    head, known = _known(where)
    want = revision(target)
    if want not in known:
        raise SchemaError(f"no migration to schema version {target} (this code's newest is {head})")
    with engine.begin() as conn:
        if conn.dialect.name == "postgresql":
            conn.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": _PG_LOCK})
        found = inspect_version(conn)
        if found.revision is not None:
            before = version_of(found.revision) if found.revision in known else None
            if before is None:
                raise SchemaError(f"the database is at schema revision {found.revision!r}, which this code does "
                                  f"not know: it is newer than this code's {head!r}; upgrade airloc or use "
                                  f"another database")
        elif found.legacy is not None:
            before = found.legacy
            if before > LEGACY_NEWEST or revision(before) not in known:
                raise SchemaError(f"the database is at schema version {before}, newer than this code's "
                                  f"{version_of(head)}; upgrade airloc or use another database")
        elif found.tables:
            raise SchemaError("the database has tables but no schema version (alembic_version or schema_version): "
                              "it was not made by airloc; point --db at a new file")
        else:
            before = 0
        if before > target:
            raise SchemaError(f"the database is at schema version {before}, newer than this code's {target}; "
                              f"upgrade airloc or use another database")
        with _ALEMBIC:
            if found.revision is None and found.legacy is not None:
                # the bridge: the old table's number becomes Alembic's stamp, in this transaction
                _, script = _script(where)
                MigrationContext.configure(conn).stamp(script, revision(before))
                conn.execute(text(f"DROP TABLE {LEGACY_TABLE}"))
            if before < target:
                cfg, _ = _script(where)
                cfg.attributes["connection"] = conn
                command.upgrade(cfg, want)
    if before != target:
        log.info("database schema %s -> version %d (%s)", "created" if before == 0 else f"version {before}",
                 target, want)
    return before


def _script(where: str) -> tuple[Config, ScriptDirectory]:
    cfg = alembic_config(script_location=where)
    return cfg, ScriptDirectory.from_config(cfg)


def describe(found: Found, script_location: str | Path | None = None) -> str:
    """A database's schema in words, and what `init_schema` would do with it (`airloc db current`)."""
    head, known = _known(str(script_location or MIGRATIONS))
    newest = version_of(head)
    if found.revision is not None:
        n = version_of(found.revision) if found.revision in known else None
        if n is None:
            return (f"schema revision {found.revision!r}, newer than this code's {head!r}: this airloc refuses it "
                    f"(upgrade airloc)")
        if found.revision == head:
            return f"schema version {n} (revision {found.revision}, the newest this code knows)"
        return f"schema version {n} (revision {found.revision}); `airloc db upgrade` brings it to {newest} ({head})"
    if found.legacy is not None:
        if found.legacy > LEGACY_NEWEST or revision(found.legacy) not in known:
            return f"schema version {found.legacy} (before Alembic), newer than this code's {newest}: refused"
        return (f"schema version {found.legacy} (from before Alembic: a schema_version table); `airloc db upgrade` "
                f"stamps it as revision {revision(found.legacy)} and brings it to {newest} ({head})")
    if found.tables:
        return "tables but no schema version: not made by airloc (refused)"
    return f"empty: `airloc db upgrade` (or `airloc serve`) creates schema version {newest} ({head})"
