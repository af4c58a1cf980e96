"""The database: WAL mode, schema created on start, explicit migrations, records round trip."""

from __future__ import annotations

from datetime import datetime, timezone

import pytest
from sqlalchemy import inspect, select, text

from app import models as m
from app.db import make_engine, session_factory
from app.schema import SCHEMA_VERSION, SchemaError, init_schema
from app.services.records import store_trajectory, trajectory
from model.records import GameSpec, Step, Trajectory

NOW = datetime(2030, 1, 1, tzinfo=timezone.utc)


def version(engine) -> int:
    with engine.connect() as c:
        return c.execute(text("SELECT version FROM schema_version")).scalar_one()


def test_new_database_gets_schema_wal_and_foreign_keys(tmp_path):
    engine = make_engine(f"sqlite:///{tmp_path}/sub/db.sqlite")   # the folder is created
    assert init_schema(engine) == 0
    assert version(engine) == SCHEMA_VERSION
    names = set(inspect(engine).get_table_names())
    assert {"studies", "participants", "refusals", "games", "plays", "moves", "patch_tokens", "events"} <= names
    with engine.connect() as c:
        assert c.execute(text("PRAGMA journal_mode")).scalar_one() == "wal"
        assert c.execute(text("PRAGMA foreign_keys")).scalar_one() == 1
        assert c.execute(text("PRAGMA synchronous")).scalar_one() == 1   # NORMAL (Settings.sqlite_synchronous)
    assert init_schema(engine) == SCHEMA_VERSION                      # a second start changes nothing
    with make_engine(f"sqlite:///{tmp_path}/sub/db.sqlite", synchronous="FULL").connect() as c:
        assert c.execute(text("PRAGMA synchronous")).scalar_one() == 2   # FULL, when asked for


def test_migrations_run_in_order_and_are_recorded(tmp_path):
    engine = make_engine(f"sqlite:///{tmp_path}/db.sqlite")
    init_schema(engine, target=1)
    ran = []

    def v2(conn):
        ran.append(2)
        conn.execute(text("ALTER TABLE plays ADD COLUMN note VARCHAR(20)"))

    def v3(conn):
        ran.append(3)
        conn.execute(text("UPDATE plays SET note = 'x'"))

    newer = SCHEMA_VERSION + 1
    steps = {v: (lambda conn, v=v: ran.append(v)) for v in range(4, newer + 1)}
    assert init_schema(engine, {2: v2, 3: v3, **steps}, target=newer) == 1
    assert ran == list(range(2, newer + 1)) and version(engine) == newer
    assert "note" in {c["name"] for c in inspect(engine).get_columns("plays")}
    with pytest.raises(SchemaError, match="newer than this code"):
        init_schema(engine)                     # today's code refuses a database of a newer version


def test_failed_migration_leaves_the_old_version(tmp_path):
    engine = make_engine(f"sqlite:///{tmp_path}/db.sqlite")
    init_schema(engine, target=1)

    def broken(conn):
        conn.execute(text("ALTER TABLE plays ADD COLUMN half VARCHAR(5)"))
        raise RuntimeError("boom")

    with pytest.raises(RuntimeError):
        init_schema(engine, {2: broken}, target=2)
    assert version(engine) == 1
    assert "half" not in {c["name"] for c in inspect(engine).get_columns("plays")}
    with pytest.raises(SchemaError, match="no migration from schema version 1 to 2"):
        init_schema(engine, {}, target=2)


def test_foreign_database_is_refused(tmp_path):
    engine = make_engine(f"sqlite:///{tmp_path}/db.sqlite")
    with engine.begin() as c:
        c.execute(text("CREATE TABLE other (x INTEGER)"))
    with pytest.raises(SchemaError, match="not made by airloc"):
        init_schema(engine)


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
