"""The agents' worker: claims queued agent jobs from the database, plays them with agent objects
of its own, and marks them done. (app/services/agent_games.py queues the jobs and reads their
progress; the researcher pages show it.)

One worker runs as a thread in the web process by default, so `airloc serve` alone plays the
agents' games. `airloc serve --no-agent-thread` leaves it out and `airloc worker --db URL` runs
it as a process of its own: as many as wanted, on any machine that has the studies' data and
checkpoints, so that web workers only serve.

- Claiming: one short write transaction takes the next queued row (interactive before batch,
  then the oldest) and marks it running, claimed by this worker. On PostgreSQL it is
  `SELECT ... FOR UPDATE SKIP LOCKED`: workers claim disjoint rows and never wait for each
  other; on SQLite the write transaction (BEGIN IMMEDIATE) is exclusive anyway. An idle worker
  polls with a read, which never takes SQLite's write lock.
- Playing: `agent_games.stored_or_play`, with no transaction open while the agent plays; the
  game is stored and its row marked done in one transaction. A stored game is the cache (a
  unique index), so a game played twice (a row taken over from a worker thought dead) is
  stored once and the second player finds it.
- Liveness: while a game is played the worker's heartbeat thread touches its row every
  `heartbeat_s`. A running row without a heartbeat for `stale_after_s` belongs to a worker that
  died (kill -9, a lost machine): the next worker to look puts it back in the queue, or fails
  it after MAX_ATTEMPTS claims (a game that kills every worker that plays it).
- Stopping: `stop()` (SIGTERM or Ctrl-C for `airloc worker`) lets the game being played finish
  for up to `grace_s`; a row still running then goes back to the queue, so a restarted worker
  resumes where this one stopped.
- A game that fails (the agent raised) fails its job: the job's queued games are failed too,
  with the reason. A database that is busy or unavailable fails nothing: the row goes back to
  the queue and the worker retries later.
"""

from __future__ import annotations

import logging
import os
import secrets
import socket
import threading
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Any, Callable, Iterable, Mapping

from sqlalchemy import case, or_, select, update
from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session

from app import models as m
from app.db import Busy, Database
from app.services import agent_games as ag
from app.services.studies import LoadedStudy
from model.agents.base import Agent
from model.records import GameSpec

log = logging.getLogger("airloc.worker")

HEARTBEAT_S = 10.0
STALE_AFTER_S = 60.0
MAX_ATTEMPTS = 3
J = m.AgentJob


def worker_id() -> str:
    """host:pid:random, unique per worker (claimed_by of the rows it plays)."""
    return f"{socket.gethostname()[:80]}:{os.getpid()}:{secrets.token_hex(3)}"


@dataclass(frozen=True)
class Claimed:
    id: int
    job_id: int
    study_id: str
    agent: str
    game: GameSpec
    attempt: int


# -- the rows (each function is one step of a transaction the caller holds) ---------------------

def _stale(now: datetime, stale_after_s: float):
    return (J.status == ag.RUNNING) & (J.heartbeat_at < now - timedelta(seconds=stale_after_s))


def pending(db: Session, now: datetime, stale_after_s: float,
            studies: Iterable[str] | None = None) -> tuple[bool, bool]:
    """(a row is queued [in these studies], a running row is stale): a read, for idle polling."""
    q = select(J.id).where(J.status == ag.QUEUED)
    if studies is not None:
        q = q.where(J.study_id.in_(list(studies)))
    queued = db.scalar(q.limit(1)) is not None
    stale = db.scalar(select(J.id).where(_stale(now, stale_after_s)).limit(1)) is not None
    return queued, stale


def requeue_stale(db: Session, now: datetime, stale_after_s: float) -> int:
    """Running rows whose worker stopped sending heartbeats go back to the queue; after
    MAX_ATTEMPTS claims they fail (with their job). Returns how many were requeued."""
    dead = db.scalars(select(J).where(_stale(now, stale_after_s)).order_by(J.id)
                      .with_for_update(skip_locked=True)).all()
    n = 0
    for row in dead:
        log.warning("agent job %d (%s on %s) lost its worker %s (no heartbeat since %s)", row.id, row.agent,
                    row.game_key, row.claimed_by, row.heartbeat_at)
        if row.attempts >= MAX_ATTEMPTS:
            _fail_job(db, row, f"the worker playing {row.game_key} stopped {row.attempts} times without finishing "
                               f"it (last: {row.claimed_by})", now)
        else:
            row.status, row.claimed_by, row.started_at, row.heartbeat_at = ag.QUEUED, None, None, None
            n += 1
    db.flush()
    return n


def claim(db: Session, me: str, now: datetime, studies: Iterable[str] | None = None) -> Claimed | None:
    """The next queued row, now running and claimed by `me` (None: nothing queued)."""
    q = select(J).where(J.status == ag.QUEUED)
    if studies is not None:
        q = q.where(J.study_id.in_(list(studies)))
    q = (q.order_by(case((J.priority == ag.INTERACTIVE, 0), else_=1), J.id).limit(1)
         .with_for_update(skip_locked=True))
    row = db.scalars(q).first()
    if row is None:
        return None
    row.status, row.claimed_by, row.started_at, row.heartbeat_at = ag.RUNNING, me, now, now
    row.attempts = (row.attempts or 0) + 1
    db.flush()
    return Claimed(row.id, row.job_id, row.study_id, row.agent, ag.game_from_json(row.game), row.attempts)


def _mine(c: Claimed, me: str):
    # still this worker's, or given back to the queue meanwhile (its game is stored now either way)
    return (J.id == c.id) & or_((J.status == ag.RUNNING) & (J.claimed_by == me), J.status == ag.QUEUED)


def finish(db: Session, c: Claimed, me: str, computed: bool, now: datetime) -> bool:
    n = db.execute(update(J).where(_mine(c, me)).values(status=ag.DONE, computed=computed, finished_at=now,
                                                          heartbeat_at=now)).rowcount
    if not n:
        log.warning("agent job %d was taken over by another worker; its game is stored", c.id)
    return bool(n)


def fail(db: Session, c: Claimed, me: str, error: str, now: datetime) -> None:
    row = db.scalars(select(J).where(_mine(c, me))).first()
    if row is not None:
        _fail_job(db, row, error, now)


def _fail_job(db: Session, row: m.AgentJob, error: str, now: datetime) -> None:
    """The row fails, and so do its job's games still queued (an agent that fails once would fail
    them all; the researcher runs it again once it is fixed)."""
    row.status, row.error, row.finished_at = ag.FAILED, error[:2000], now
    db.execute(update(J).where(J.study_id == row.study_id, J.agent == row.agent, J.job_id == row.job_id,
                               J.status == ag.QUEUED, J.id != row.id)
               .values(status=ag.FAILED, finished_at=now,
                       error=f"not played: {row.agent} failed on {row.game_key}"))


def heartbeat(db: Session, c: Claimed, me: str, now: datetime) -> None:
    db.execute(update(J).where(J.id == c.id, J.claimed_by == me, J.status == ag.RUNNING).values(heartbeat_at=now))


def release(db: Session, me: str) -> int:
    """This worker's running rows back to the queue (it stops before finishing them)."""
    return db.execute(update(J).where(J.claimed_by == me, J.status == ag.RUNNING)
                      .values(status=ag.QUEUED, claimed_by=None, started_at=None, heartbeat_at=None,
                              attempts=J.attempts - 1)).rowcount


# -- the studies a worker plays -----------------------------------------------------------------

class StudiesFromDatabase:
    """The studies as the database holds them (their definitions), opened on first use against
    their data on this machine, and opened again when a definition changes."""

    def __init__(self, database: Database):
        self.database = database
        self._open: dict[str, tuple[str, LoadedStudy]] = {}

    def __call__(self, study_id: str) -> LoadedStudy:
        from app.services.studies import open_study
        from app.studies import StudyDefinition, StudyError

        with self.database.read() as db:
            row = db.get(m.Study, study_id)
        if row is None:
            raise StudyError(f"no study {study_id!r} in the database")
        cached = self._open.get(study_id)
        if cached is None or cached[0] != row.definition_sha256:
            defn = StudyDefinition.model_validate({**row.definition, "source": f"study {study_id!r}"})
            self._open[study_id] = (row.definition_sha256, open_study(defn))
        return self._open[study_id][1]


# -- the worker ----------------------------------------------------------------------------------

class Worker:
    """Plays agent jobs in one thread, with its own Agent objects (an agent keeps per-game state).

    `studies`: the studies it can play, by id (the web app's), else every study in the
    database; `only`: claim jobs of these studies only (a web process plays those it serves).
    `clock` dates the stored games (the app's clock); the rows' times are wall-clock times."""

    def __init__(self, database: Database, clock: Callable[[], datetime] = ag.utcnow,
                 studies: Mapping[str, LoadedStudy] | None = None, only: Iterable[str] | None = None,
                 torch_threads: int = 0, heartbeat_s: float = HEARTBEAT_S, stale_after_s: float = STALE_AFTER_S,
                 idle_s: tuple[float, float] = (0.05, 2.0), name: str | None = None):
        if stale_after_s < 2 * heartbeat_s:
            raise ValueError(f"stale_after_s ({stale_after_s:g}) must be at least twice heartbeat_s ({heartbeat_s:g})")
        self.database, self.clock, self.torch_threads = database, clock, torch_threads
        self.heartbeat_s, self.stale_after_s, self.idle_s = heartbeat_s, stale_after_s, idle_s
        self.id = name or worker_id()
        self.only = None if only is None else sorted(only)
        self._given = dict(studies or {})
        self._from_db = StudiesFromDatabase(database)
        self._agents: dict[str, tuple[Agent, str | None]] = {}      # the loop's thread only
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._beat: threading.Thread | None = None
        self._playing: Claimed | None = None
        self._trouble = False    # the database was found busy or unavailable (said once, until it is back)
        self.played = 0          # games finished by this worker (played or found stored)

    # ---- life cycle
    def start(self) -> None:
        """Start the loop and the heartbeat threads (again after a stop); idempotent."""
        with self._lock:
            if self._thread is not None and self._thread.is_alive():
                return
            self._stop.clear()
            self._thread = threading.Thread(target=self.run, name="airloc-agents", daemon=True)
            self._beat = threading.Thread(target=self._heartbeats, name="airloc-agents-heartbeat", daemon=True)
            self._thread.start()
            self._beat.start()

    def wake(self) -> None:
        """Jobs were queued: look now (starting the worker if needed)."""
        self.start()
        self._wake.set()

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def stop(self, grace_s: float = 10.0) -> None:
        """Stop after the game being played (waiting at most `grace_s` for it); a game still
        playing then goes back to the queue."""
        with self._lock:
            thread, beat = self._thread, self._beat
            self._stop.set()
            self._wake.set()
        if thread is not None:
            thread.join(grace_s)
            if thread.is_alive():
                log.warning("agent worker %s: a game is still playing after %g s; it goes back to the queue",
                            self.id, grace_s)
                self._release()
        if beat is not None:
            beat.join(max(1.0, self.heartbeat_s))

    def _release(self) -> None:
        try:
            with self.database.write() as db:
                n = release(db, self.id)
            if n:
                log.info("agent worker %s: %d running game(s) back in the queue", self.id, n)
        except Exception:   # noqa: BLE001 - they go stale and are requeued by the next worker
            log.exception("agent worker %s: could not give its running games back", self.id)

    # ---- the loop
    def run(self) -> None:
        """Claim and play until stopped (the thread's body; a process may call it directly)."""
        if self.torch_threads:
            import torch

            torch.set_num_threads(self.torch_threads)
        idle = self.idle_s[0]
        while not self._stop.is_set():
            self._wake.clear()
            try:
                worked = self.run_once()
                if self._trouble:
                    self._trouble = False
                    log.warning("agent worker %s: the database answers again", self.id)
            except (Busy, OperationalError) as e:
                (log.debug if self._trouble else log.warning)(
                    "agent worker %s: the database is busy or unavailable (%s); retrying until it answers",
                    self.id, str(e).splitlines()[0])
                self._trouble, worked = True, False
            except Exception:   # noqa: BLE001 - the worker goes on; the next round retries
                log.exception("agent worker %s: claiming a job failed", self.id)
                worked = False
            if worked:
                idle = self.idle_s[0]
                continue
            self._wake.wait(idle)
            idle = min(idle * 2, self.idle_s[1])
        self._release()

    def run_once(self) -> bool:
        """Claim one job and play it; False when there was nothing to do."""
        now = ag.utcnow()
        with self.database.read() as db:
            queued, stale = pending(db, now, self.stale_after_s, self.only)
        if not (queued or stale):
            return False
        with self.database.write() as db:
            requeued = requeue_stale(db, now, self.stale_after_s) if stale else 0
            c = claim(db, self.id, ag.utcnow(), self.only)
        if c is None:
            return bool(requeued)
        self.play(c)
        return True

    def play(self, c: Claimed) -> None:
        self._playing = c
        try:
            study = self._study(c.study_id)
            _, computed = ag.stored_or_play(self.database, self.clock, study, c.agent, c.game, self._use_agent,
                                            finish=lambda db, computed: finish(db, c, self.id, computed, ag.utcnow()))
            self.played += 1
            log.info("agent %s %s %s (job %d)", c.agent, "played" if computed else "had stored", c.game.key, c.job_id)
        except (Busy, OperationalError) as e:
            log.warning("agent worker %s: database busy or unavailable while playing job %d (%s); it goes back "
                        "to the queue", self.id, c.id, e)
            self._release()
        except Exception as e:  # noqa: BLE001 - the job says what went wrong; other jobs go on
            log.exception("agent %s failed on %s", c.agent, c.game.key)
            try:
                with self.database.write() as db:
                    fail(db, c, self.id, f"{type(e).__name__}: {e}", ag.utcnow())
            except Exception:   # noqa: BLE001 - the row goes stale and another try comes
                log.exception("agent worker %s: could not record the failure of job %d", self.id, c.id)
        finally:
            self._playing = None

    def _study(self, study_id: str) -> LoadedStudy:
        return self._given[study_id] if study_id in self._given else self._from_db(study_id)

    def _use_agent(self, name: str, fn: Callable[[Agent], Any]) -> Any:
        with self.database.read() as db:
            row = db.get(m.AgentRecord, name)
        if row is None:
            raise KeyError(f"no agent named {name!r}")
        cached = self._agents.get(name)
        if cached is None or cached[1] != row.checkpoint_sha256:
            self._agents[name] = (ag.build_agent(row), row.checkpoint_sha256)
        return fn(self._agents[name][0])

    def _heartbeats(self) -> None:
        while not self._stop.wait(self.heartbeat_s):
            c = self._playing
            if c is None:
                continue
            try:
                with self.database.write() as db:
                    heartbeat(db, c, self.id, ag.utcnow())
            except Exception as e:  # noqa: BLE001 - the next beat retries; stale_after_s allows several
                log.warning("agent worker %s: heartbeat failed (%s)", self.id, e)
