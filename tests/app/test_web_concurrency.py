"""Many participants at once, through real HTTP on 127.0.0.1 (a uvicorn server, not the test
client): consents arriving while others play, two server processes on one database, and a
kill -9 in the middle of play. Nothing may deadlock, answer 5xx, or lose an acknowledged move."""

from __future__ import annotations

import asyncio
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from sqlalchemy import create_engine, func, select, text

from app import models as m
from app.main import create_app
from app.settings import Settings
from helpers import build_test_dataset, free_port, running_server, study_toml
from pgtest import db_url, postgres_url

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return build_test_dataset(tmp_path_factory.mktemp("data"), sizes=((1520, 1010),) * 3)


def study_file(tmp_path: Path, dataset, **kw) -> Path:
    f = tmp_path / "study.toml"
    f.write_text(study_toml(dataset.path, **kw))
    return f


class Tally:
    def __init__(self):
        self.errors: list[str] = []
        self.acked: dict[str, int] = {}      # game token -> moves acknowledged
        self.games: dict[str, list[str]] = {}  # participant -> scored game keys (by token)


async def participant(c: httpx.AsyncClient, who: str, tally: Tally, pace: float, rng: random.Random,
                      max_games: int = 99) -> None:
    async def req(method, path, ok=(200, 204, 303), **kw):
        r = await c.request(method, path, **kw)
        if r.status_code not in ok:
            tally.errors.append(f"{method} {path}: {r.status_code} {r.text[:100]}")
            return None
        return r

    if await req("POST", "/s/t/consent", data={"decision": "accept", "participant": who}) is None:
        return
    r = await req("POST", "/api/s/t/scored", json={})
    played = 0
    while r is not None and r.json().get("current") and played < max_games:
        g = r.json()["current"]
        tally.games.setdefault(who, []).append(g["game"])
        r = await req("POST", f"/api/games/{g['game']}/start", json={})
        if r is None:
            return
        g = r.json()
        while g["status"] == "playing":
            await asyncio.sleep(pace * rng.random())
            r = await req("POST", f"/api/games/{g['game']}/moves",
                          json={"step": g["moves_made"], "action": rng.randrange(8)})
            if r is None:
                return
            g = r.json()
            tally.acked[g["game"]] = g["moves_made"]
            if await req("GET", g["current_image"]) is None:
                return
        played += 1
        r = await req("GET", "/api/s/t/session")


async def crowd(base: str, names: list[str], pace: float, start_gap: float = 0.0, max_games: int = 99) -> Tally:
    tally = Tally()

    async def one(i, who):
        await asyncio.sleep(start_gap * i)
        async with httpx.AsyncClient(base_url=base, timeout=30, follow_redirects=False) as c:
            await participant(c, who, tally, pace, random.Random(i), max_games)

    await asyncio.gather(*(one(i, w) for i, w in enumerate(names)))
    return tally


def stored_moves(url: str) -> dict[str, int]:
    eng = create_engine(url)
    with eng.connect() as conn:
        rows = conn.execute(text("SELECT plays.token, count(moves.id) FROM plays LEFT JOIN moves "
                                 "ON moves.play_id = plays.id WHERE plays.actor_kind = 'human' "
                                 "GROUP BY plays.token")).all()
    eng.dispose()
    return dict(rows)


def test_consents_arriving_while_others_play_all_succeed(dataset, tmp_path):
    """80 participants at once (the first 20 already playing when 60 more consent in a burst):
    every request answers without error and every acknowledged move is stored."""
    f = study_file(tmp_path, dataset, per_difficulty={1: 1, 2: 1})
    url = db_url(tmp_path)
    app = create_app(Settings(database_url=url, studies=[f], researcher_password="a long test password"))

    async def scenario(base):
        players = asyncio.create_task(crowd(base, [f"early{i}" for i in range(20)], pace=0.05))
        await asyncio.sleep(0.5)
        burst = await crowd(base, [f"burst{i}" for i in range(60)], pace=0.0)
        return await players, burst

    t0 = time.monotonic()
    with running_server(app) as base:
        early, burst = asyncio.run(scenario(base))
        assert httpx.get(base + "/researcher/login", timeout=10).status_code == 200   # still answering
    assert early.errors == [] and burst.errors == []
    assert time.monotonic() - t0 < 120
    stored = stored_moves(url)
    acked = {**early.acked, **burst.acked}
    assert len(acked) >= 80 and all(stored[t] == n for t, n in acked.items())


def test_a_read_never_waits_for_a_writer(dataset, tmp_path):
    """With another connection holding SQLite's write lock, read-only answers (a patch image)
    still come at once; a write waits its bounded time and answers 503 with Retry-After."""
    f = study_file(tmp_path, dataset, per_difficulty={1: 1})
    url = f"sqlite:///{tmp_path}/db.sqlite"
    app = create_app(Settings(database_url=url, studies=[f], write_wait_s=1.0))
    with running_server(app) as base:
        c = httpx.Client(base_url=base, timeout=20)
        c.post("/s/t/consent", data={"decision": "accept", "participant": "p1"})
        g = c.post("/api/s/t/scored").json()["current"]
        g = c.post(f"/api/games/{g['game']}/start").json()
        import sqlite3

        holder = sqlite3.connect(f"{tmp_path}/db.sqlite", isolation_level=None)
        holder.execute("BEGIN IMMEDIATE")
        try:
            t = time.monotonic()
            assert c.get(g["current_image"]).status_code == 200
            assert time.monotonic() - t < 1.0
            r = c.post(f"/api/games/{g['game']}/moves", json={"step": 0, "action": 1})
            assert r.status_code == 503 and r.json()["error"] == "busy" and r.headers["retry-after"]
        finally:
            holder.execute("ROLLBACK")
            holder.close()
        r = c.post(f"/api/games/{g['game']}/moves", json={"step": 0, "action": 1})
        assert r.status_code == 200 and r.json()["moves_made"] == 1


@pytest.mark.allow_loop_db
def test_the_event_loop_guard_catches_a_handler_that_blocks_the_loop(dataset, tmp_path,
                                                                       no_database_call_on_the_event_loop):
    """The guard every test runs under (tests/loop_guard.py) is what keeps issue 13's deadlock
    from coming back: the server froze when consent, login and friends did their database work in
    `async def` handlers, on the loop. An async handler written that way again is caught; the same
    work handed to the threadpool is not."""
    from fastapi.concurrency import run_in_threadpool
    from fastapi.testclient import TestClient

    f = study_file(tmp_path, dataset, per_difficulty={1: 1})
    app = create_app(Settings(database_url=db_url(tmp_path), studies=[f], researcher_password="a long test password"))

    def count_participants():
        with app.state.db.read() as db:
            return db.scalar(select(func.count()).select_from(m.Participant))

    @app.get("/blocks-the-loop")
    async def blocks_the_loop():
        return {"n": count_participants()}

    @app.get("/hands-it-off")
    async def hands_it_off():
        return {"n": await run_in_threadpool(count_participants)}

    guard = no_database_call_on_the_event_loop
    with TestClient(app, base_url="http://testserver", follow_redirects=False) as c:
        assert c.post("/s/t/consent", data={"decision": "accept", "participant": "p1"}).status_code == 303
        assert c.get("/hands-it-off").json() == {"n": 1}
        assert guard.offences == []
        assert c.get("/blocks-the-loop").json() == {"n": 1}
    assert guard.offences and "blocks_the_loop" in guard.offences[0]


def serve(study: Path, db_url: str, port: int, *extra: str) -> subprocess.Popen:
    env = {**os.environ, "AIRLOC_RESEARCHER_PASSWORD": "a long test password"}
    return subprocess.Popen([sys.executable, "-m", "app.cli", "serve", "--study", str(study), "--db", db_url,
                             "--port", str(port), "--log-level", "warning", *extra],
                            cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def wait_up(base: str, proc: subprocess.Popen) -> None:
    t = time.monotonic()
    while time.monotonic() - t < 60:
        try:
            if httpx.get(base + "/s/t", timeout=2).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        if proc.poll() is not None:
            raise RuntimeError(proc.stderr.read())
        time.sleep(0.2)
    raise RuntimeError("server did not start")


@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_two_server_processes_on_one_database_assign_without_overlap(dataset, tmp_path, backend):
    """Assignment is balanced and nothing answers 5xx with two processes on one database (on
    PostgreSQL through the study row's lock, on SQLite through its write lock)."""
    f = study_file(tmp_path, dataset, per_difficulty={1: 1, 2: 1, 3: 1})
    url = postgres_url() if backend == "postgresql" else f"sqlite:///{tmp_path}/db.sqlite"
    create_app(Settings(database_url=url, studies=[f], researcher_password="a long test password"))  # schema
    ports = [free_port(), free_port()]
    procs = [serve(f, url, p) for p in ports]
    try:
        for p, proc in zip(ports, procs):
            wait_up(f"http://127.0.0.1:{p}", proc)

        async def both():
            a = crowd(f"http://127.0.0.1:{ports[0]}", [f"a{i}" for i in range(15)], pace=0.0, max_games=1)
            b = crowd(f"http://127.0.0.1:{ports[1]}", [f"b{i}" for i in range(15)], pace=0.0, max_games=1)
            return await asyncio.gather(a, b)

        ta, tb = asyncio.run(both())
    finally:
        for proc in procs:
            proc.send_signal(signal.SIGTERM)
        for proc in procs:
            proc.wait(20)
    assert ta.errors == [] and tb.errors == []
    eng = create_engine(url)
    with eng.connect() as conn:
        # the pool holds 3 areas per difficulty: the first 3 x 3 slots go to 9 different people-games
        per_game = conn.execute(select(m.Play.game_key, func.count()).where(m.Play.actor_kind == "human")
                                .group_by(m.Play.game_key)).all()
        n_participants = conn.execute(select(func.count()).select_from(m.Participant)).scalar()
    eng.dispose()
    loads = sorted(n for _, n in per_game)
    assert n_participants == 30
    assert loads[-1] - loads[0] <= 1, f"unbalanced assignment across processes: {loads}"


def test_kill_9_mid_play_loses_no_acknowledged_move(dataset, tmp_path):
    f = study_file(tmp_path, dataset, per_difficulty={1: 2, 2: 2})
    url = f"sqlite:///{tmp_path}/db.sqlite"
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    proc = serve(f, url, port)
    wait_up(base, proc)
    tally = Tally()

    async def play_until_killed():
        async def one(i):
            async with httpx.AsyncClient(base_url=base, timeout=10) as c:
                try:
                    await participant(c, f"k{i}", tally, 0.02, random.Random(i))
                except httpx.HTTPError:
                    pass        # the server is gone

        async def killer():
            while sum(tally.acked.values()) < 60:
                await asyncio.sleep(0.01)
            proc.send_signal(signal.SIGKILL)

        await asyncio.gather(killer(), *(one(i) for i in range(10)))

    try:
        asyncio.run(play_until_killed())
    finally:
        proc.kill()
        proc.wait(10)
    stored = stored_moves(url)
    assert sum(tally.acked.values()) >= 60
    assert all(stored.get(t, 0) >= n for t, n in tally.acked.items()), "an acknowledged move was lost"
    proc = serve(f, url, port)          # and it starts again on the same file
    try:
        wait_up(base, proc)
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(20) is not None
