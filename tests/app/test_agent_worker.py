"""Agent jobs in the database (app/services/agent_games.py) and the worker that plays them
(app/worker.py): a job queued by the web app is played by an `airloc worker` process and shows on
the progress API; a worker stopped by SIGTERM gives its game back and a killed one's game is
requeued and finished by another; on PostgreSQL two workers claim disjoint jobs (SKIP LOCKED)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from datetime import timedelta
from pathlib import Path

import pytest
from sqlalchemy import func, select, text, update

import agent_worker_boot
from app import models as m
from app.main import create_app
from app.services import agent_games as ag
from app.settings import Settings
from helpers import TEST_PASSWORD, agents_toml, build_test_dataset, researcher_client, study_toml, wait_for_agents
from app.worker import Worker, claim, requeue_stale
from model.agents import registry
from model.paths import PROJECT_ROOT
from pgtest import db_url, postgres_url

BOOT = Path(agent_worker_boot.__file__)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return build_test_dataset(tmp_path_factory.mktemp("data"))


@pytest.fixture(autouse=True)
def test_kinds(monkeypatch):
    """The test agents, here as in the worker processes (tests/app/agent_worker_boot.py)."""
    for name, kind in agent_worker_boot.KINDS.items():
        monkeypatch.setitem(registry.KINDS, name, kind)


def make_app(tmp_path: Path, dataset, specs: list[str], url: str | None = None, **settings):
    f = tmp_path / "study.toml"
    tmp_path.mkdir(parents=True, exist_ok=True)
    f.write_text(study_toml(dataset.path) + agents_toml(specs))
    return create_app(Settings(database_url=url or db_url(tmp_path), studies=[f], researcher_password=TEST_PASSWORD,
                               uploads_dir=tmp_path / "uploads", **settings))


def rows(app) -> list[m.AgentJob]:
    with app.state.db.read() as db:
        return list(db.scalars(select(m.AgentJob).order_by(m.AgentJob.id)))


def until(what, timeout: float = 60.0, every: float = 0.1, proc: subprocess.Popen | None = None):
    deadline = time.monotonic() + timeout
    while True:
        got = what()
        if got:
            return got
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"the worker exited ({proc.returncode}): {proc.stdout.read()}")
        if time.monotonic() > deadline:
            raise TimeoutError(f"still not so after {timeout} s")
        time.sleep(every)


def worker(url: str, *args: str, boot: bool = False, **env) -> subprocess.Popen:
    cmd = [sys.executable, str(BOOT)] if boot else [sys.executable, "-m", "app.cli"]
    return subprocess.Popen([*cmd, "worker", "--db", url, "--log-level", "warning", *args], cwd=PROJECT_ROOT,
                            env={**os.environ, **env}, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def stopped(proc: subprocess.Popen, sig: int = signal.SIGTERM, timeout: float = 20) -> tuple[int, str]:
    proc.send_signal(sig)
    out, _ = proc.communicate(timeout=timeout)
    return proc.returncode, out


def agent_job(c) -> dict:
    return c.get("/researcher/api/studies/t/progress").json()["agents"][0]["job"]


# -- in one process ------------------------------------------------------------------------------

def test_jobs_are_rows_every_process_sees(dataset, tmp_path):
    a = make_app(tmp_path, dataset, ["privileged-random", "broken-test=broken"], agent_thread=False)
    b = make_app(tmp_path, dataset, ["privileged-random", "broken-test=broken"], agent_thread=False)
    st = a.state.studies["t"]
    jobs = a.state.runner.ensure_study(st)
    assert [(j.agent, j.total, j.status) for j in jobs] == [("privileged-random", 4, "queued"), ("broken", 4, "queued")]
    # another process sees the same jobs, and asking again queues nothing twice
    assert b.state.runner.jobs_for("t") == jobs
    again = b.state.runner.ensure_study(b.state.studies["t"])
    assert again == jobs and [j.total for j in again] == [4, 4] and len(rows(a)) == 8
    c, _ = researcher_client(b)
    assert agent_job(c) == jobs[0].to_dict()
    # a worker plays them; the broken agent fails its job (its other games with it), saying why
    w = Worker(a.state.db, a.state.clock, studies=a.state.studies)
    while w.run_once():
        pass
    done = {j.agent: j for j in b.state.runner.jobs_for("t")}
    assert (done["privileged-random"].status, done["privileged-random"].done, done["privileged-random"].computed) == (
        "done", 4, 4)
    assert done["broken"].status == "failed" and done["broken"].done == 0
    assert done["broken"].error == "RuntimeError: this agent is broken"
    assert {r.error for r in rows(a) if r.agent == "broken"} == {"RuntimeError: this agent is broken",
                                                                  f"not played: broken failed on {rows(a)[4].game_key}"}
    # asked again: a new job for what is missing; what is stored is not played again
    jobs = b.state.runner.ensure_study(b.state.studies["t"])
    assert [(j.agent, j.total, j.status) for j in jobs] == [("broken", 4, "queued")] and jobs[0].id > done["broken"].id
    assert b.state.runner.jobs_for("t")[0] == done["privileged-random"]


def test_claims_interactive_first_and_requeues_a_dead_workers_games(dataset, tmp_path):
    app = make_app(tmp_path, dataset, ["privileged-random"], agent_thread=False)
    st = app.state.studies["t"]
    games = st.eval_list()
    with app.state.db.write() as db:
        ag.queue_games(db, "t", "privileged-random", games[:3], ag.utcnow())
        ag.queue_games(db, "t", "privileged-random", games[:3], ag.utcnow(), priority=ag.INTERACTIVE)  # queued: once
        ag.queue_games(db, "t", "privileged-random", [games[3]], ag.utcnow(), priority=ag.INTERACTIVE)
    assert len(rows(app)) == 4 and len({r.job_id for r in rows(app)}) == 1      # one job: it was still open
    now = ag.utcnow()
    with app.state.db.write() as db:
        first, second = claim(db, "w1", now), claim(db, "w1", now)
    assert first.game == games[3] and second.game == games[0]           # interactive first, then the oldest
    # w1 dies: its games have no heartbeat; after `stale_after_s` they are queued again, then fail
    later = now + timedelta(seconds=61)
    with app.state.db.write() as db:
        db.execute(update(m.AgentJob).where(m.AgentJob.id == second.id).values(attempts=3))
        assert requeue_stale(db, now + timedelta(seconds=30), 60) == 0
        assert requeue_stale(db, later, 60) == 1
    by_id = {r.id: r for r in rows(app)}
    assert (by_id[first.id].status, by_id[first.id].claimed_by, by_id[first.id].attempts) == ("queued", None, 1)
    assert by_id[second.id].status == "failed" and "stopped 3 times" in by_id[second.id].error
    assert app.state.runner.jobs_for("t")[0].status == "failed"


def test_the_web_apps_thread_plays_and_stops(dataset, tmp_path):
    app = make_app(tmp_path, dataset, ["privileged-random"])
    assert not app.state.worker.alive              # started by the server, or by the first job queued
    app.state.runner.ensure_study(app.state.studies["t"])
    wait_for_agents(app.state.runner, "t")
    until(lambda: app.state.worker.played == 4)
    assert app.state.worker.alive
    t0 = time.monotonic()
    app.state.worker.stop()
    assert not app.state.worker.alive and time.monotonic() - t0 < 5
    off = make_app(tmp_path / "off", dataset, ["privileged-random"], agent_thread=False)
    assert off.state.worker is None
    assert off.state.runner.ensure_study(off.state.studies["t"])[0].status == "queued"


def test_interactive_requests_wait_for_a_busy_agent_at_most_so_long(dataset, tmp_path, monkeypatch):
    app = make_app(tmp_path, dataset, ["slow-test=slow"], agent_thread=False)
    cache = app.state.runner.cache
    cache.wait_s = 0.3
    c, _ = researcher_client(app)
    other, _ = researcher_client(app)
    gate = tmp_path / "gate"
    monkeypatch.setenv("AIRLOC_TEST_GATE", str(gate))
    game = app.state.studies["t"].eval_list()[0]
    held = threading.Thread(target=other.get, args=("/researcher/api/studies/t/agents/slow/policy",),
                            kwargs={"params": {"game": game.key}})
    held.start()
    until(lambda: "slow" in cache._slots and cache._slots["slow"].lock.locked())     # inside the agent now
    try:
        r = c.get("/researcher/api/studies/t/agents/slow/trajectory", params={"game": game.key})
        assert r.status_code == 503 and r.json()["error"] == "busy" and r.headers["retry-after"]
    finally:
        gate.touch()
        held.join(10)
    r = c.get("/researcher/api/studies/t/agents/slow/trajectory", params={"game": game.key})
    assert r.status_code == 200 and r.json()["agent"] == "slow"


# -- worker processes ----------------------------------------------------------------------------

def test_a_worker_process_plays_what_the_web_app_queued(dataset, tmp_path):
    app = make_app(tmp_path, dataset, ["privileged-random"], agent_thread=False)
    c, csrf = researcher_client(app)
    r = c.post("/researcher/api/studies/t/agents/run", headers={"x-csrf-token": csrf})
    assert [(j["total"], j["status"]) for j in r.json()["jobs"]] == [(4, "queued")]
    time.sleep(0.3)
    assert agent_job(c)["status"] == "queued"          # nothing plays them in the web process
    proc = worker(app.state.settings.database_url)
    try:
        job = until(lambda: (j := agent_job(c))["status"] == "done" and j, proc=proc)
    finally:
        rc, out = stopped(proc)
    assert (job["done"], job["total"], job["computed"], job["error"]) == (4, 4, 4, None)
    assert rc == 0 and "stopped (4 games played)" in out, out
    with app.state.db.read() as db:
        assert db.scalar(select(func.count()).select_from(m.Play).where(m.Play.actor == "privileged-random")) == 4
    assert {r.claimed_by.split(":")[1] for r in rows(app)} == {str(proc.pid)}


def test_stopped_and_killed_workers_games_are_finished_by_another(dataset, tmp_path):
    app = make_app(tmp_path, dataset, ["slow-test=slow"], agent_thread=False)
    url = app.state.settings.database_url
    c, _ = researcher_client(app)
    app.state.runner.ensure_study(app.state.studies["t"])
    gate = tmp_path / "gate"

    def running():
        return [r for r in rows(app) if r.status == "running"]

    # SIGTERM while the agent cannot finish its game: it waits --grace, gives the game back, exits 0
    a = worker(url, "--grace", "1", boot=True, AIRLOC_TEST_GATE=str(gate))
    until(running, proc=a)
    rc, out = stopped(a)
    assert rc == 0 and "stopped (0 games played)" in out, out
    assert [(r.status, r.attempts) for r in rows(app)] == [("queued", 0)] * 4
    # kill -9 in the middle of a game: its row stays running, claimed by the dead worker
    k = worker(url, boot=True, AIRLOC_TEST_GATE=str(gate))
    (held,) = until(running, proc=k)
    assert held.claimed_by.split(":")[1] == str(k.pid)
    k.kill()
    k.wait(10)
    assert agent_job(c)["status"] == "running"
    # another worker takes it over once its heartbeat is stale, and plays everything
    gate.touch()
    b = worker(url, "--stale-after", "2", "--heartbeat", "0.5", boot=True)
    try:
        job = until(lambda: (j := agent_job(c))["status"] == "done" and j, proc=b)
    finally:
        rc, out = stopped(b)
    assert rc == 0 and "stopped (4 games played)" in out, out
    assert (job["done"], job["computed"]) == (4, 4)              # each game played once
    again = {r.id: r for r in rows(app)}[held.id]
    assert again.status == "done" and again.attempts == 2 and again.claimed_by.split(":")[1] == str(b.pid)


def test_two_workers_claim_disjoint_jobs_on_postgresql(dataset, tmp_path):
    url = postgres_url()
    app = make_app(tmp_path, dataset, ["slow-test=slow", "slow-test=slow2"], url=url, agent_thread=False)
    jobs = app.state.runner.ensure_study(app.state.studies["t"])
    assert [j.total for j in jobs] == [4, 4]
    # two transactions claim at once: the second skips the row the first holds (it does not wait)
    s1, s2 = app.state.db.session(), app.state.db.session()
    try:
        s2.execute(text("SET LOCAL lock_timeout = '2s'"))
        one, two = claim(s1, "w1", ag.utcnow()), claim(s2, "w2", ag.utcnow())
        assert one.id != two.id
        s1.rollback()
        s2.rollback()
    finally:
        s1.close()
        s2.close()
    # two worker processes share the queue: every game played once, by one of them
    procs = [worker(url, boot=True, AIRLOC_TEST_THINK_S="0.1") for _ in range(2)]
    try:
        until(lambda: all(j.status == "done" for j in app.state.runner.jobs_for("t")), timeout=120, proc=procs[0])
    finally:
        outs = [stopped(p) for p in procs]
    assert [rc for rc, _ in outs] == [0, 0], outs
    done = rows(app)
    by = {str(p.pid): sum(r.claimed_by.split(":")[1] == str(p.pid) for r in done) for p in procs}
    assert len(done) == 8 and sum(by.values()) == 8 and all(by.values()), by
    assert all(r.computed for r in done)                        # no game was played by both
    with app.state.db.read() as db:
        assert db.scalar(select(func.count()).select_from(m.Play).where(m.Play.actor_kind == m.AGENT)) == 8


def test_migration_adds_the_agent_jobs_to_a_version_4_database(tmp_path):
    from sqlalchemy import inspect

    from app.db import make_engine
    from app.schema import SCHEMA_VERSION, init_schema

    engine = make_engine(f"sqlite:///{tmp_path}/db.sqlite")
    init_schema(engine, target=4)         # a version 4 database (its Alembic revision, v4)
    assert "agent_jobs" not in inspect(engine).get_table_names()
    assert init_schema(engine) == 4 and SCHEMA_VERSION >= 5
    assert "agent_jobs" in inspect(engine).get_table_names()
    assert "ux_agent_jobs_open" in {i["name"] for i in inspect(engine).get_indexes("agent_jobs")}
    with engine.begin() as conn:          # a v4 database that has the table already (the hand-written
        conn.execute(text("DROP TABLE game_loads"))     # migration before Alembic made it; v6's table is newer)
        conn.execute(text("UPDATE alembic_version SET version_num = 'v4'"))
    assert init_schema(engine) == 4
    engine.dispose()
