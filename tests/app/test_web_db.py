"""The database: WAL mode, the schema as Alembic revisions (created on start, a database from
before Alembic bridged, newer ones refused, the revisions ending at exactly the models), records
round trip. The tests that take `url` run on SQLite, or on PostgreSQL with
AIRLOC_TEST_DATABASE=postgresql (tests/pgtest.py)."""

from __future__ import annotations

import shutil
import sqlite3
import threading
import time
import tomllib
from concurrent.futures import ThreadPoolExecutor
from datetime import datetime, timezone
from pathlib import Path

import pytest
from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import inspect, select, text

from app import models as m
from app.cli import main as airloc
from app.db import Base, Database, make_engine, session_factory
from app.schema import (LEGACY_NEWEST, MIGRATIONS, SCHEMA_VERSION, SchemaError, alembic_config, current_version, init_schema,
                        revision)
from app.services.records import store_trajectory, trajectory
from model.records import GameSpec, Step, Trajectory
from pgtest import db_url, postgres_url

NOW = datetime(2030, 1, 1, tzinfo=timezone.utc)
DATA = Path(__file__).resolve().parents[1] / "data"
T = "2030-01-01 00:00:00"


@pytest.fixture
def url(tmp_path):
    return db_url(tmp_path)


@pytest.fixture
def engine(url):
    e = make_engine(url)
    yield e
    e.dispose()


def tables(engine) -> set[str]:
    return set(inspect(engine).get_table_names())


def columns(engine, table: str) -> set[str]:
    return {c["name"] for c in inspect(engine).get_columns(table)}


def drift(engine) -> list:
    """What Alembic's autogenerate would change to make the database the models (empty: none)."""
    with engine.connect() as conn:
        ctx = MigrationContext.configure(conn, opts={"compare_type": True, "compare_server_default": True})
        return compare_metadata(ctx, Base.metadata)


def make_legacy(engine, version: int) -> None:
    """A database as airloc made it before Alembic: the layout of `version`, its number in a
    one-row schema_version table, and a study with a participant in it."""
    init_schema(engine, target=version)
    with engine.begin() as c:
        c.execute(text("DROP TABLE alembic_version"))
        c.execute(text("CREATE TABLE schema_version (version INTEGER NOT NULL)"))
        c.execute(text("INSERT INTO schema_version (version) VALUES (:v)"), {"v": version})
        c.execute(text("INSERT INTO studies (id, title, definition, definition_sha256, dataset_hash, is_open, "
                       "created_at, updated_at) VALUES ('old', 'Old', '{}', 'h', 'h', true, :t, :t)"), {"t": T})
        c.execute(text("INSERT INTO participants (id, study_id, external_id, id_source, cookie_hash, state, "
                       "completion_code, consented_at, last_seen_at) VALUES (1, 'old', 'p1', 'param', 'c', "
                       "'finished', 'CODE1', :t, :t)"), {"t": T})


def legacy_version(engine) -> int | None:
    if "schema_version" not in tables(engine):
        return None
    with engine.connect() as c:
        return c.execute(text("SELECT version FROM schema_version")).scalar_one()


def migrations_with(tmp_path, **revisions: str) -> Path:
    """A copy of the migrations folder with more revisions (name -> the body of upgrade())."""
    folder = tmp_path / "migrations"
    shutil.copytree(MIGRATIONS, folder, ignore=shutil.ignore_patterns("__pycache__"))
    for rev, body in revisions.items():
        n = int(rev[1:])
        (folder / "versions" / f"{rev}_test.py").write_text(
            f"from alembic import op\nimport sqlalchemy as sa\n\nrevision = {rev!r}\ndown_revision = 'v{n - 1}'\n"
            f"branch_labels = depends_on = None\n\n\ndef upgrade():\n" + "".join(
                f"    {line}\n" for line in body.splitlines()) + "\n\ndef downgrade():\n    pass\n")
    return folder


def test_new_database_gets_schema_wal_and_foreign_keys(tmp_path):
    engine = make_engine(f"sqlite:///{tmp_path}/sub/db.sqlite")   # the folder is created
    assert init_schema(engine) == 0
    assert current_version(engine) == SCHEMA_VERSION
    names = tables(engine)
    assert {"studies", "participants", "refusals", "games", "plays", "moves", "patch_tokens", "events",
            "alembic_version"} <= names and "schema_version" not in names
    with engine.connect() as c:
        assert c.execute(text("PRAGMA journal_mode")).scalar_one() == "wal"
        assert c.execute(text("PRAGMA foreign_keys")).scalar_one() == 1
        assert c.execute(text("PRAGMA synchronous")).scalar_one() == 1   # NORMAL (Settings.sqlite_synchronous)
    assert init_schema(engine) == SCHEMA_VERSION                      # a second start changes nothing
    with make_engine(f"sqlite:///{tmp_path}/sub/db.sqlite", synchronous="FULL").connect() as c:
        assert c.execute(text("PRAGMA synchronous")).scalar_one() == 2   # FULL, when asked for


def test_new_database_on_the_test_backend(url, engine):
    assert init_schema(engine) == 0
    assert current_version(engine) == SCHEMA_VERSION and "schema_version" not in tables(engine)
    assert init_schema(engine) == SCHEMA_VERSION
    database = Database(url, pool_size=2)
    try:
        database.check_writable()           # writes the version row back (app start-up's check)
    finally:
        database.dispose()
    assert drift(engine) == []


def test_revisions_are_the_schema_versions():
    script = ScriptDirectory.from_config(alembic_config())
    assert script.get_heads() == [revision(SCHEMA_VERSION)]
    chain = [r.revision for r in reversed(list(script.walk_revisions()))]
    assert chain == [revision(v) for v in range(1, SCHEMA_VERSION + 1)]
    assert all(r.down_revision == (revision(int(r.revision[1:]) - 1) if r.revision != "v1" else None)
               for r in script.walk_revisions())


@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_migrations_end_at_exactly_the_models(tmp_path, backend):
    """Upgrade from empty, then autogenerate's comparison with app/models.py: nothing to change."""
    url = f"sqlite:///{tmp_path}/db.sqlite" if backend == "sqlite" else postgres_url()
    engine = make_engine(url)
    try:
        assert init_schema(engine) == 0
        assert drift(engine) == []
    finally:
        engine.dispose()


@pytest.mark.parametrize("version", [1, 5])
def test_real_legacy_database_is_bridged_with_its_data(tmp_path, version):
    """A SQLite file as airloc made it before Alembic (tests/data: dumps of databases made by the
    code of that time): stamped, its schema_version dropped, upgraded; every row kept."""
    path = tmp_path / "old.sqlite"
    with sqlite3.connect(path) as con:
        con.executescript((DATA / f"legacy-schema-v{version}.sql").read_text())
    engine = make_engine(f"sqlite:///{path}")
    with engine.connect() as c:
        before = {t: c.execute(text(f"SELECT COUNT(*) FROM {t}")).scalar_one() for t in tables(engine) - {"schema_version"}}
    assert init_schema(engine) == version
    assert current_version(engine) == SCHEMA_VERSION and legacy_version(engine) is None
    assert drift(engine) == []
    with engine.connect() as c:
        for t, n in before.items():
            assert c.execute(text(f"SELECT COUNT(*) FROM {t}")).scalar_one() == n, t
    with session_factory(engine)() as db:
        p = db.scalar(select(m.Participant))
        assert (p.external_id, p.completion_code, p.pilot, p.study_id) == ("p1", "CODE1", False, "old")
        assert p.resume_code == (None if version == 1 else "RC1")
        play = db.scalar(select(m.Play))
        assert (play.token, play.outcome, [mv.reaction_ms for mv in play.moves]) == ("tok1", "success", [812.5])
        assert play.started_at == NOW
    assert init_schema(engine) == SCHEMA_VERSION
    engine.dispose()


@pytest.mark.parametrize("version", range(1, LEGACY_NEWEST + 1))     # (the legacy table never held more)
def test_legacy_database_at_each_version_is_bridged(engine, version):
    make_legacy(engine, version)
    assert "alembic_version" not in tables(engine)
    assert init_schema(engine) == version
    assert current_version(engine) == SCHEMA_VERSION and legacy_version(engine) is None
    assert drift(engine) == []
    with engine.connect() as c:
        assert c.execute(text("SELECT external_id, completion_code, pilot FROM participants")).one() == (
            "p1", "CODE1", False)
    assert init_schema(engine) == SCHEMA_VERSION


def test_an_older_revision_is_upgraded(engine):
    init_schema(engine, target=3)
    assert current_version(engine) == 3
    assert "pilot" not in columns(engine, "participants") and "agent_jobs" not in tables(engine)
    assert init_schema(engine) == 3
    assert current_version(engine) == SCHEMA_VERSION and drift(engine) == []


def test_version_6_counts_the_existing_plays_into_game_loads(engine):
    """An existing study's loads, from its plays by assignment's rule: withdrawn participants',
    pilot runs', practice and released plays do not count."""
    init_schema(engine, target=5)
    people = [(1, "playing", False), (2, "withdrawn", False), (3, "playing", True), (4, "timed_out", False)]
    plays = [(1, "g1", False, "finished"), (1, "g2", False, "assigned"), (1, "g3", True, "finished"),
             (2, "g1", False, "finished"), (3, "g1", False, "finished"), (4, "g1", False, "playing"),
             (4, "g2", False, "released")]
    with engine.begin() as c:
        c.execute(text("INSERT INTO studies (id, title, definition, definition_sha256, dataset_hash, is_open, "
                       "created_at, updated_at) VALUES ('s', 'S', '{}', 'h', 'h', true, :t, :t)"), {"t": T})
        for key in ("g1", "g2", "g3"):
            c.execute(text("INSERT INTO games (key, dataset_hash, area_id, split, start_row, start_col, goal_row, "
                           "goal_col, max_moves, difficulty) VALUES (:k, 'h', 'a', 'test', 0, 0, 1, 1, 10, 1)"),
                      {"k": key})
        for pid, state, pilot in people:
            c.execute(text("INSERT INTO participants (id, study_id, external_id, id_source, cookie_hash, state, "
                           "completion_code, consented_at, last_seen_at, pilot) VALUES (:i, 's', :e, 'param', :e, "
                           ":st, 'C', :t, :t, :pilot)"), {"i": pid, "e": f"p{pid}", "st": state, "t": T, "pilot": pilot})
        for i, (pid, key, practice, status) in enumerate(plays):
            c.execute(text("INSERT INTO plays (token, study_id, game_key, actor, actor_kind, participant_id, "
                           "practice, ordinal, status, created_at, n_moves) VALUES (:tok, 's', :k, :a, 'human', "
                           ":pid, :pr, :o, :st, :t, 0)"),
                      {"tok": f"t{i}", "k": key, "a": f"p{pid}", "pid": pid, "pr": practice, "o": i, "st": status,
                       "t": T})
    init_schema(engine)
    with engine.connect() as c:
        assert dict(c.execute(text("SELECT game_key, holders FROM game_loads WHERE study_id = 's'")).all()) == \
            {"g1": 2, "g2": 1}
    assert drift(engine) == []


def test_migrations_run_in_order_and_newer_databases_are_refused(tmp_path, engine):
    init_schema(engine, target=1)
    nxt = SCHEMA_VERSION + 1
    folder = migrations_with(tmp_path, **{
        revision(nxt): 'op.add_column("plays", sa.Column("note", sa.String(20)))',
        revision(nxt + 1): 'op.execute("UPDATE plays SET note = \'x\'")\n'
                           'op.create_index("ix_plays_note", "plays", ["note"])'})
    assert init_schema(engine, target=nxt + 1, script_location=folder) == 1
    assert current_version(engine) == nxt + 1
    assert "note" in columns(engine, "plays")
    with pytest.raises(SchemaError, match="newer than this code.*upgrade airloc"):
        init_schema(engine)                     # today's code refuses a database of a newer version
    with pytest.raises(SchemaError, match="newer than this code's 3"):
        init_schema(engine, target=3, script_location=folder)


def test_a_legacy_database_newer_than_the_code_is_refused(engine):
    make_legacy(engine, SCHEMA_VERSION)
    with engine.begin() as c:
        c.execute(text("UPDATE schema_version SET version = :v"), {"v": SCHEMA_VERSION + 1})
    with pytest.raises(SchemaError, match="newer than this code.*upgrade airloc"):
        init_schema(engine)
    assert legacy_version(engine) == SCHEMA_VERSION + 1 and "alembic_version" not in tables(engine)


@pytest.mark.parametrize("legacy", [False, True])
def test_failed_migration_leaves_the_database_as_it_was(tmp_path, engine, legacy):
    """One transaction: the bridge from schema_version, each revision and the stamp, or none."""
    make_legacy(engine, LEGACY_NEWEST) if legacy else init_schema(engine)
    nxt = SCHEMA_VERSION + 1
    folder = migrations_with(tmp_path, **{revision(nxt): 'op.add_column("plays", sa.Column("half", sa.String(5)))\n'
                                                         'raise RuntimeError("boom")'})
    with pytest.raises(RuntimeError, match="boom"):
        init_schema(engine, target=nxt, script_location=folder)
    assert "half" not in columns(engine, "plays")
    if legacy:
        assert legacy_version(engine) == LEGACY_NEWEST and "alembic_version" not in tables(engine)
    else:
        assert current_version(engine) == SCHEMA_VERSION
    with pytest.raises(SchemaError, match=f"no migration to schema version {nxt + 1}"):
        init_schema(engine, target=nxt + 1)
    assert init_schema(engine) == (LEGACY_NEWEST if legacy else SCHEMA_VERSION)   # the real code still starts on it
    assert current_version(engine) == SCHEMA_VERSION


def test_processes_starting_together_create_the_schema_once(tmp_path, url):
    """Several workers start on one new database at once: one creates it, the others find it.
    (Threads on other databases at the same moment do not get in the way either.)"""
    urls = [url] * 3 + [db_url(tmp_path, "other1.sqlite"), db_url(tmp_path, "other2.sqlite")]
    barrier = threading.Barrier(len(urls))
    engines = [make_engine(u, pool_size=1) for u in urls]

    def start(e):
        barrier.wait()
        return init_schema(e)

    try:
        with ThreadPoolExecutor(len(urls)) as pool:
            found = list(pool.map(start, engines))
    finally:
        for e in engines:
            e.dispose()
    assert sorted(found[:3]) == [0, SCHEMA_VERSION, SCHEMA_VERSION] and found[3:] == [0, 0]


def test_foreign_database_is_refused(engine):
    with engine.begin() as c:
        c.execute(text("CREATE TABLE other (x INTEGER)"))
    with pytest.raises(SchemaError, match="not made by airloc"):
        init_schema(engine)


def test_downgrades_undo_the_revisions(engine):
    """Every revision's downgrade: to v1 (the first layout), to nothing, and up again."""
    init_schema(engine)
    with engine.begin() as conn:
        cfg = alembic_config()
        cfg.attributes["connection"] = conn
        command.downgrade(cfg, "v1")
    assert tables(engine) - {"alembic_version"} == {
        "studies", "participants", "refusals", "games", "plays", "moves", "patch_tokens", "events"}
    assert "resume_code" not in columns(engine, "participants") and "pilot_token" not in columns(engine, "studies")
    assert "ux_plays_agent_game" not in {i["name"] for i in inspect(engine).get_indexes("plays")}
    with engine.begin() as conn:
        cfg.attributes["connection"] = conn
        command.downgrade(cfg, "base")
    assert tables(engine) == {"alembic_version"}
    assert init_schema(engine) == 0 and drift(engine) == []


def test_db_commands(tmp_path, url, engine, capsys):
    missing = tmp_path / "nothing.sqlite"
    assert airloc(["db", "current", "--db", f"sqlite:///{missing}"]) == 2
    assert "no database at" in capsys.readouterr().err and not missing.exists()
    make_legacy(engine, 2)
    assert airloc(["db", "current", "--db", url]) == 0
    out = capsys.readouterr().out
    assert "schema version 2 (from before Alembic" in out and "`airloc db upgrade`" in out
    assert legacy_version(engine) == 2                      # `current` changes nothing
    assert airloc(["db", "upgrade", "--db", url]) == 0
    assert f"upgraded schema version 2 (from before Alembic; its schema_version table is dropped) to schema " \
           f"version {SCHEMA_VERSION}" in capsys.readouterr().out
    assert airloc(["db", "upgrade", "--db", url]) == 0
    assert "nothing to do" in capsys.readouterr().out
    assert airloc(["db", "current", "--db", url]) == 0
    assert f"schema version {SCHEMA_VERSION} (revision {revision(SCHEMA_VERSION)}, the newest this code knows)" \
        in capsys.readouterr().out
    with engine.begin() as c:
        c.execute(text("UPDATE alembic_version SET version_num = 'v99'"))
    assert airloc(["db", "current", "--db", url]) == 0
    assert "newer than this code's" in capsys.readouterr().out
    assert airloc(["db", "upgrade", "--db", url]) == 2      # one line, no traceback
    assert "upgrade airloc" in capsys.readouterr().err


def test_the_migrations_ship_in_the_package():
    """A non-editable install carries env.py, the template and every revision (package data)."""
    conf = tomllib.loads((Path(__file__).resolve().parents[2] / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert conf["packages"]["find"].get("namespaces", True)      # app.migrations.versions: no __init__.py
    assert "script.py.mako" in conf["package-data"]["app.migrations"]
    assert (MIGRATIONS / "env.py").is_file() and (MIGRATIONS / "script.py.mako").is_file()


def test_agent_trajectory_shares_the_tables_and_round_trips(tmp_path):
    engine = make_engine(f"sqlite:///{tmp_path}/db.sqlite")
    init_schema(engine)
    game = GameSpec("ab" * 32, "area-1", (0, 0), (2, 2), 10, None, "test")
    traj = Trajectory("airloc-rgb", "agent", game, [
        Step(0, (0, 0), 3, (1, 1), probs=[0.1] * 8, think_ms=2.5),
        Step(1, (1, 1), 3, (2, 2), probs=[0.2] * 8, think_ms=1.5)], outcome="success")
    with session_factory(engine)() as db:
        play = store_trajectory(db, traj, NOW, meta={"checkpoint": "agent-rgb"})
        db.commit()
        back = trajectory(db.get(m.Play, play.id))
        assert back.to_dict() == traj.to_dict()
        assert back.success and back.step_ratio == 1.0
        row = db.scalar(select(m.Play))
        assert (row.actor, row.actor_kind, row.participant_id, row.meta) == ("airloc-rgb", "agent", None,
                                                                            {"checkpoint": "agent-rgb"})
        with pytest.raises(ValueError, match="only finished"):
            store_trajectory(db, Trajectory("x", "agent", game, outcome="unfinished"), NOW)


def test_a_server_database_checkpoints_in_its_own_thread_not_in_commits(tmp_path):
    """The server's commits leave the write-ahead log to the Checkpointer (a commit that
    checkpoints holds the write slot through its fsyncs), which copies all of it, PASSIVE."""
    from app.db import AUTOCHECKPOINT_PAGES, Checkpointer

    def pages_after_writes(background: bool, name: str) -> tuple[Database, int]:
        database = Database(f"sqlite:///{tmp_path / name}", pool_size=2, background_checkpoint=background)
        with database.write() as db:
            db.execute(text("CREATE TABLE t (x BLOB)"))
        for _ in range(3 * AUTOCHECKPOINT_PAGES // 8):    # ~8 pages of log per commit
            with database.write() as db:
                db.execute(text("INSERT INTO t VALUES (randomblob(30000))"))
        return database, (tmp_path / f"{name}-wal").stat().st_size // 4096

    own, own_pages = pages_after_writes(False, "own.sqlite")
    server, server_pages = pages_after_writes(True, "server.sqlite")
    assert own_pages < 1.2 * AUTOCHECKPOINT_PAGES          # SQLite's rule restarted the log
    assert server_pages > 2 * AUTOCHECKPOINT_PAGES         # nobody did: the commits left it
    checkpointer = Checkpointer(server, every_s=0.05)
    checkpointer.start()
    try:
        deadline = time.monotonic() + 10
        while checkpointer.runs < 2 and time.monotonic() < deadline:
            time.sleep(0.02)
        busy, frames, copied = checkpointer.checkpoint()
        assert (busy, copied) == (0, frames) and frames > 2 * AUTOCHECKPOINT_PAGES   # all of it copied
    finally:
        checkpointer.stop()
    assert not any(t.name == "sqlite-checkpoint" for t in threading.enumerate())
    with server.read() as db:
        assert db.execute(text("SELECT count(*) FROM t")).scalar() == 3 * AUTOCHECKPOINT_PAGES // 8
    own.dispose(), server.dispose()
