"""A hostile world: forged forwarded headers and cookies, oversized and malformed requests, a
full disk, a read-only database at start-up."""

from __future__ import annotations

import os
import subprocess
import sys
import warnings
from pathlib import Path

import httpx
import pytest
from sqlalchemy import event, func, select

warnings.filterwarnings("ignore", message=".*httpx.*", category=DeprecationWarning)
from fastapi.testclient import TestClient  # noqa: E402

from app import models as m  # noqa: E402
from app.main import create_app  # noqa: E402
from app.settings import Settings  # noqa: E402
from helpers import TEST_PASSWORD, build_test_dataset, running_server, start_and_goal, study_toml  # noqa: E402
from model.rules import move  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return build_test_dataset(tmp_path_factory.mktemp("data"))


def make_app(tmp_path, dataset, time_limit_s: float = 60, **settings):
    f = tmp_path / "study.toml"
    f.write_text(study_toml(dataset.path, time_limit_s=time_limit_s))
    return create_app(Settings(database_url=f"sqlite:///{tmp_path}/db.sqlite", studies=[f],
                               researcher_password=TEST_PASSWORD, **settings))


def login_attempt(c: httpx.Client, password: str, headers=None) -> int:
    import re

    page = c.get("/researcher/login")
    token = re.search(r'name="login_token" value="([^"]+)"', page.text).group(1)
    return c.post("/researcher/login", data={"login_token": token, "username": "researcher", "password": password},
                  headers=headers or {}, follow_redirects=False).status_code


def test_forwarded_header_does_not_bypass_the_login_throttle(dataset, tmp_path):
    app = make_app(tmp_path, dataset)
    with running_server(app) as base:
        c = httpx.Client(base_url=base, timeout=20)
        codes = [login_attempt(c, "wrong password", {"x-forwarded-for": f"10.0.0.{i}"}) for i in range(10)]
    assert codes[:8] == [401] * 8 and codes[8:] == [429, 429], codes


def test_a_flood_from_elsewhere_does_not_lock_out_the_researchers_own_browser(dataset, tmp_path):
    app = make_app(tmp_path, dataset)
    c = TestClient(app, base_url="http://testserver")
    assert login_attempt(c, TEST_PASSWORD) == 303                # the researcher's browser logs in once
    throttle, db = app.state.services.throttle, app.state.db
    with db.write() as s:                                         # then 100 failures from many addresses
        for i in range(100):
            throttle.failed(s, "researcher", f"198.51.100.{i}", app.state.clock())
        assert throttle.blocked(s, "researcher", "198.51.100.200", app.state.clock()) == "account"
        assert throttle.blocked(s, "researcher", "testclient", app.state.clock()) is None
    assert login_attempt(c, TEST_PASSWORD) == 303
    with db.read() as s:
        assert s.scalar(select(func.count()).select_from(m.LoginAttempt).where(m.LoginAttempt.ok.is_(False))) == 100


def test_a_forged_researcher_cookie_does_not_raise_the_body_limit(dataset, tmp_path):
    app = make_app(tmp_path, dataset)
    c = TestClient(app, base_url="http://testserver")
    big = b"x" * 100_000
    r = c.post("/researcher/studies/t/agents/upload", content=big, headers={"content-type": "application/octet-stream"},
               cookies={"airloc_researcher": "forged-secret"})
    assert r.status_code == 413 and r.json()["error"] == "too_large"


@pytest.mark.parametrize("body, expect", [
    (b'{"kind": "hidden", "client_ms": Infinity}', 422),
    (b'{"kind": "hidden", "detail": {"a": "' + b"x" * 5000 + b'"}}', 422),
    (b"[" * 4000 + b"]" * 4000, 422),
])
def test_event_payloads_are_bounded(dataset, tmp_path, body, expect):
    app = make_app(tmp_path, dataset)
    c = TestClient(app, base_url="http://testserver")
    c.post("/s/t/consent", data={"decision": "accept", "participant": "p1"})
    r = c.post("/api/s/t/events", content=body, headers={"content-type": "application/json"})
    assert r.status_code == expect and r.json()["error"] == "invalid_request"
    with app.state.db.read() as s:
        assert s.scalar(select(func.count()).select_from(m.Event).where(m.Event.kind == "hidden")) == 0


def test_long_query_strings_and_headers_are_refused(dataset, tmp_path):
    c = TestClient(make_app(tmp_path, dataset), base_url="http://testserver")
    assert c.get("/s/t?x=" + "a" * 60_000).status_code == 414
    r = c.get("/api/s/t/session", headers={"x-big": "a" * 100_000})
    assert r.status_code == 431 and r.json()["error"] == "headers_too_large"


def test_a_full_disk_answers_503_json_and_keeps_what_was_stored(dataset, tmp_path, caplog):
    app = make_app(tmp_path, dataset, time_limit_s=3600)
    c = TestClient(app, base_url="http://testserver", raise_server_exceptions=False)
    c.post("/s/t/consent", data={"decision": "accept", "participant": "p1"})
    g = c.post("/api/s/t/scored").json()["current"]
    g = c.post(f"/api/games/{g['game']}/start").json()
    start, goal = start_and_goal(app, g["game"])
    a = next(a for a in range(8) if goal not in (move(start, a), move(move(start, a), a)))   # the game goes on
    assert c.post(f"/api/games/{g['game']}/moves", json={"step": 0, "action": a}).status_code == 200

    engine = app.state.db.write_engine

    @event.listens_for(engine, "begin")
    def full(conn):      # the file may not grow by a single page: SQLite's "database or disk is full"
        pages = conn.exec_driver_sql("PRAGMA page_count").scalar()
        conn.exec_driver_sql(f"PRAGMA max_page_count = {pages}")

    engine.pool.dispose()
    pad = {f"k{i}": "x" * 190 for i in range(12)}
    for n in range(500):      # writes go on in the pages there are, until one needs a new page
        r = c.post("/api/s/t/events", json={"kind": "hidden", "detail": {"n": n, **pad}})
        if r.status_code != 204:
            break
    assert r.status_code == 503 and r.json()["error"] == "storage_full" and r.headers["retry-after"]
    assert any("disk holding the database is full" in rec.getMessage() for rec in caplog.records)
    event.remove(engine, "begin", full)
    engine.pool.dispose()
    with app.state.db.read() as s:
        assert s.scalar(select(func.count()).select_from(m.Move)) == 1          # nothing lost, nothing half-written
        assert s.scalar(select(func.count()).select_from(m.Event).where(m.Event.kind == "hidden")) == n
    assert c.post(f"/api/games/{g['game']}/moves", json={"step": 1, "action": a}).status_code == 200


def test_a_dropped_postgresql_connection_is_one_503_then_the_pool_reconnects(dataset, tmp_path, caplog):
    """No pre-ping on PostgreSQL (app/db.py): a connection the server dropped fails the request
    that meets it, as a JSON 503 with Retry-After and a log line; the pool is replaced, and the
    participant's retry goes through with nothing lost."""
    from sqlalchemy import create_engine, text

    from pgtest import postgres_url

    url = postgres_url()
    f = tmp_path / "study.toml"
    f.write_text(study_toml(dataset.path, time_limit_s=3600))
    app = create_app(Settings(database_url=url, studies=[f], researcher_password=TEST_PASSWORD))
    c = TestClient(app, base_url="http://testserver", raise_server_exceptions=False)
    c.post("/s/t/consent", data={"decision": "accept", "participant": "p1"})
    g = c.post("/api/s/t/scored").json()["current"]
    g = c.post(f"/api/games/{g['game']}/start").json()
    start, goal = start_and_goal(app, g["game"])
    a = next(a for a in range(8) if goal not in (move(start, a), move(move(start, a), a)))
    assert c.post(f"/api/games/{g['game']}/moves", json={"step": 0, "action": a}).status_code == 200

    admin = create_engine(url, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:     # what a PostgreSQL restart does to the server's pooled connections
        dropped = conn.execute(text("SELECT count(pg_terminate_backend(pid)) FROM pg_stat_activity "
                                    "WHERE datname = current_database() AND pid <> pg_backend_pid()")).scalar()
    admin.dispose()
    assert dropped >= 1
    r = c.post(f"/api/games/{g['game']}/moves", json={"step": 1, "action": a})
    assert r.status_code == 503 and r.json()["error"] == "storage_reconnecting" and r.headers["retry-after"] == "1"
    assert any("dropped the connection" in rec.getMessage() for rec in caplog.records)
    r = c.post(f"/api/games/{g['game']}/moves", json={"step": 1, "action": a})      # the retry
    assert r.status_code == 200 and r.json()["moves_made"] == 2
    with app.state.db.read() as s:
        assert s.scalar(select(func.count()).select_from(m.Move)) == 2
    app.state.db.dispose()


def test_a_read_only_database_at_start_is_one_line(dataset, tmp_path):
    make_app(tmp_path, dataset).state.db.dispose()     # a database made and closed, then opened read-only
    f = tmp_path / "study.toml"
    env = {**os.environ, "AIRLOC_RESEARCHER_PASSWORD": TEST_PASSWORD}
    r = subprocess.run([sys.executable, "-m", "app.cli", "serve", "--study", str(f), "--db",
                        f"sqlite:///file:{tmp_path}/db.sqlite?mode=ro&uri=true", "--port", "1"],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "read-only" in r.stderr and "Traceback" not in r.stderr
