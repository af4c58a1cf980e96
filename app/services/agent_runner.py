"""The model server: agents play the study's games in a worker thread, and every game they
play is stored in the tables human games use (plays/moves, actor = the agent's name,
actor_kind 'agent', per-step probabilities and think times in moves.probs/think_ms).

- An agent plays each game once: a stored (agent, game) is the cache and is never recomputed
  (a unique index on plays enforces it). An agent name stands for one agent: its spec and
  checkpoint sha256 are kept in the `agents` table, and a different checkpoint under a name
  that already has games is refused.
- Games are played by the one play loop (`model.agents.play.play`), argmax for policies;
  sampled agents (Privileged Random) draw game g from `default_rng([seed, crc32(g.key)])`, so a
  game's result does not depend on which other games ran, or in what order.
- All inference runs in one worker thread: batch work (a study's games) is queued one game
  per task at low priority; interactive requests (a replay's trajectory, a probe of the
  policy at a given state) jump the queue. Web requests only wait on futures, so the app
  stays responsive while agents run.
"""

from __future__ import annotations

import itertools
import logging
import queue
import threading
import time
import zlib
from concurrent.futures import Future
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any, Callable

import numpy as np
from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app import models as m
from app.db import Database
from app.services.records import store_trajectory, trajectory
from app.services.studies import LoadedStudy
from app.studies import StudyError
from model.agents.base import Agent
from model.env.grid import N_ACTIONS
from model.records import GameSpec, Trajectory

log = logging.getLogger("airloc.agents")

INTERACTIVE, BATCH = 0, 1
PLAYED, EVAL = "played", "eval"


# -- which agents, which games -----------------------------------------------------------------

def register_agents(db: Session, study: LoadedStudy, now: datetime) -> None:
    """Record what each of the study's agent names stands for; refuse a name whose stored games
    were made by another agent (another kind or checkpoint)."""
    for a in study.agents:
        ident = a.identity
        row = db.get(m.AgentRecord, a.name)
        if row is None:
            db.add(m.AgentRecord(name=a.name, spec=a.spec.text, kind=ident["kind"], checkpoint_path=ident["checkpoint"],
                                 checkpoint_sha256=ident["checkpoint_sha256"], origin="study", study_id=None,
                                 meta=None, created_at=now))
            continue
        if (row.kind, row.checkpoint_sha256) != (ident["kind"], ident["checkpoint_sha256"]):
            n = n_stored(db, a.name)
            if n:
                raise StudyError(
                    f"{study.definition.source or study.id}: agents.compare: {a.spec.text!r} is named {a.name!r}, "
                    f"but this database holds {n} games of {a.name!r} made by another agent ({row.kind} "
                    f"{row.checkpoint_path or ''}, sha256 {str(row.checkpoint_sha256)[:12]}); name it with =NAME")
            row.kind, row.checkpoint_sha256 = ident["kind"], ident["checkpoint_sha256"]
        row.spec, row.checkpoint_path = a.spec.text, ident["checkpoint"]
    db.flush()


def n_stored(db: Session, name: str) -> int:
    from sqlalchemy import func

    return db.scalar(select(func.count()).select_from(m.Play).where(m.Play.actor == name,
                                                                    m.Play.actor_kind == m.AGENT))


def agent_names(db: Session, study: LoadedStudy) -> list[str]:
    """The study's agents (its definition's, then those uploaded for it), in that order."""
    names = [a.name for a in study.agents]
    up = db.scalars(select(m.AgentRecord).where(m.AgentRecord.origin == "upload", m.AgentRecord.study_id == study.id)
                    .order_by(m.AgentRecord.created_at, m.AgentRecord.name))
    return names + [r.name for r in up if r.name not in names]


def spec_from_game_row(g: m.Game, time_limit_s: float | None) -> GameSpec:
    return GameSpec(g.dataset_hash, g.area_id, (g.start_row, g.start_col), (g.goal_row, g.goal_col), g.max_moves,
                    time_limit_s, g.split)


def human_games(db: Session, study: LoadedStudy) -> list[GameSpec]:
    """The scored games the study's participants finished (withdrawn participants left out)."""
    rows = db.scalars(select(m.Game).where(m.Game.key.in_(
        select(m.Play.game_key).join(m.Participant, m.Play.participant_id == m.Participant.id)
        .where(m.Play.study_id == study.id, m.Play.actor_kind == m.HUMAN, m.Play.practice.is_(False),
               m.Play.status == m.DONE, m.Participant.state != m.WITHDRAWN))).order_by(m.Game.key))
    return [study.by_key.get(g.key) or spec_from_game_row(g, study.definition.games.time_limit_s) for g in rows]


def study_games(db: Session, study: LoadedStudy) -> list[tuple[str, GameSpec]]:
    """(scope, game) the agents should have played: the humans' games first, then the rest of
    the evaluation list when the study asks for it."""
    played = human_games(db, study)
    out = [(PLAYED, g) for g in played]
    if study.definition.agents.eval_list:
        seen = {g.key for g in played}
        out += [(EVAL, g) for g in study.eval_list() if g.key not in seen]
    return out


def stored_plays(db: Session, name: str, keys) -> dict[str, m.Play]:
    keys = list(keys)
    out: dict[str, m.Play] = {}
    for i in range(0, len(keys), 500):
        for p in db.scalars(select(m.Play).where(m.Play.actor == name, m.Play.actor_kind == m.AGENT,
                                                 m.Play.game_key.in_(keys[i:i + 500]))):
            out[p.game_key] = p
    return out


def game_rng(seed: int, game: GameSpec) -> np.random.Generator:
    return np.random.default_rng([seed, zlib.crc32(game.key.encode())])


def build_agent(row: m.AgentRecord) -> Agent:
    from model.agents import registry

    spec = registry.AgentSpec(row.kind, Path(row.checkpoint_path) if row.checkpoint_path else None, row.name, row.spec)
    return registry.build(spec)


def play_game(agent: Agent, study: LoadedStudy, game: GameSpec, forced: list[int] | None = None) -> Trajectory:
    from model.agents.play import context_for, play

    return play(agent, context_for(study.dataset, game), game, deterministic=True,
                rng=game_rng(study.definition.agents.seed, game), forced_actions=forced)


def stored_or_play(sessions: Database, clock: Callable[[], datetime], study: LoadedStudy, name: str,
                   game: GameSpec, agent_for: Callable[[str], Agent]) -> tuple[Trajectory, bool]:
    """The agent's game: from the database, else played now and stored. (trajectory, computed)"""
    with sessions.read() as db:
        p = stored_plays(db, name, [game.key]).get(game.key)
        if p is not None:
            return trajectory(p), False
    agent = agent_for(name)
    traj = play_game(agent, study, game)
    with sessions.write() as db:
        row = db.get(m.AgentRecord, name)
        meta = {"spec": row.spec, "kind": row.kind, "checkpoint_sha256": row.checkpoint_sha256,
                "seed": study.definition.agents.seed,
                "play": "sampled" if getattr(agent, "always_stochastic", False) else "argmax", "study": study.id}
        try:
            store_trajectory(db, traj, clock(), study_id=None, meta=meta)
            db.commit()
        except IntegrityError:      # stored meanwhile by another process (e.g. `airloc study report`)
            db.rollback()
            return trajectory(stored_plays(db, name, [game.key])[game.key]), False
    return traj, True


def run_missing(sessions: Database, clock: Callable[[], datetime], study: LoadedStudy,
                progress: bool = True) -> int:
    """Play every missing (agent, game) of the study here and now (the command line's way;
    the server uses the worker). Returns how many games were played."""
    from tqdm.auto import tqdm

    with sessions.read() as db:
        names = agent_names(db, study)
        wanted = [g for _, g in study_games(db, study)]
        todo = []
        for n in names:
            have = stored_plays(db, n, [g.key for g in wanted])
            todo += [(n, g) for g in wanted if g.key not in have]
    agents: dict[str, Agent] = {}

    def agent_for(name: str) -> Agent:
        if name not in agents:
            with sessions.read() as db:
                agents[name] = build_agent(db.get(m.AgentRecord, name))
        return agents[name]

    played = 0
    for name, game in tqdm(todo, desc="agent games", unit="game", disable=not progress):
        played += stored_or_play(sessions, clock, study, name, game, agent_for)[1]
    return played


# -- the worker ----------------------------------------------------------------------------------

@dataclass
class Job:
    """Batch work: one agent on a list of games of one study (progress for the researcher pages)."""

    id: int
    study_id: str
    agent: str
    total: int
    done: int = 0            # games finished (computed here or found stored)
    computed: int = 0
    status: str = "queued"   # queued | running | done | failed
    error: str | None = None
    created: float = field(default_factory=time.time)
    finished: float | None = None
    queued: set = field(default_factory=set, repr=False)    # game keys handed to the worker

    def to_dict(self) -> dict[str, Any]:
        return {"id": self.id, "study": self.study_id, "agent": self.agent, "total": self.total, "done": self.done,
                "computed": self.computed, "status": self.status, "error": self.error}


class AgentRunner:
    """One worker thread that owns every Agent object (agents keep per-game state)."""

    def __init__(self, sessions: Database, clock: Callable[[], datetime], threads: int = 0):
        self.sessions, self.clock, self.threads = sessions, clock, threads
        self._q: queue.PriorityQueue = queue.PriorityQueue()
        self._seq = itertools.count()
        self._job_ids = itertools.count(1)
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._stopping = False
        self._agents: dict[str, tuple[Agent, str | None]] = {}    # worker thread only
        self.jobs: dict[int, Job] = {}

    # ---- life cycle
    def _ensure_started(self) -> None:
        with self._lock:
            if self._thread is None or not self._thread.is_alive():
                self._stopping = False
                self._thread = threading.Thread(target=self._loop, name="airloc-agents", daemon=True)
                self._thread.start()

    def stop(self, timeout: float = 10.0) -> None:
        with self._lock:
            thread, self._stopping = self._thread, True
        if thread is not None and thread.is_alive():
            self._q.put((-1, next(self._seq), None))
            thread.join(timeout)

    @property
    def busy(self) -> bool:
        return any(j.status in ("queued", "running") for j in self.jobs.values())

    def _loop(self) -> None:
        if self.threads:
            import torch

            torch.set_num_threads(self.threads)
        while True:
            _, _, task = self._q.get()
            if task is None or self._stopping:
                return
            fn, fut = task
            if fut is not None and not fut.set_running_or_notify_cancel():
                continue
            try:
                out = fn()
            except BaseException as e:  # noqa: BLE001 - reported to whoever waits, the worker goes on
                if fut is not None:
                    fut.set_exception(e)
                else:
                    log.exception("agent task failed")
            else:
                if fut is not None:
                    fut.set_result(out)

    def submit(self, fn: Callable[[], Any], priority: int = INTERACTIVE) -> Future:
        fut: Future = Future()
        self._ensure_started()
        self._q.put((priority, next(self._seq), (fn, fut)))
        return fut

    # ---- agents (worker thread)
    def _agent(self, name: str) -> Agent:
        with self.sessions.read() as db:
            row = db.get(m.AgentRecord, name)
            if row is None:
                raise KeyError(f"no agent named {name!r}")
            sha = row.checkpoint_sha256
            cached = self._agents.get(name)
            if cached is None or cached[1] != sha:
                self._agents[name] = (build_agent(row), sha)
        return self._agents[name][0]

    def _stored_or_play(self, study: LoadedStudy, name: str, game: GameSpec) -> tuple[Trajectory, bool]:
        return stored_or_play(self.sessions, self.clock, study, name, game, self._agent)

    # ---- batch work
    def enqueue(self, study: LoadedStudy, name: str, games: list[GameSpec]) -> Job:
        """Queue `name` on `games` (those already stored are skipped when reached). An unfinished
        job of the same agent and study is reused, with the new games added."""
        with self._lock:
            job = next((j for j in self.jobs.values() if j.study_id == study.id and j.agent == name
                        and j.status in ("queued", "running")), None)
            if job is None:
                job = Job(next(self._job_ids), study.id, name, 0)
                self.jobs[job.id] = job
            games = [g for g in dict.fromkeys(games) if g.key not in job.queued]   # asked twice: queued once
            job.queued.update(g.key for g in games)
            job.total += len(games)
        for g in games:
            self.submit(lambda g=g, job=job: self._run_game(job, study, g), BATCH)
        if not games:
            self._finish(job)
        return job

    def _run_game(self, job: Job, study: LoadedStudy, game: GameSpec) -> None:
        if job.status == "failed":
            return
        job.status = "running"
        try:
            _, computed = self._stored_or_play(study, job.agent, game)
        except Exception as e:  # noqa: BLE001 - the job says what went wrong; other jobs go on
            log.exception("agent %s failed on %s", job.agent, game.key)
            job.status, job.error, job.finished = "failed", f"{type(e).__name__}: {e}", time.time()
            return
        job.done += 1
        job.computed += computed
        if job.done >= job.total:
            self._finish(job)

    def _finish(self, job: Job) -> None:
        with self._lock:
            if job.status != "failed" and job.done >= job.total:
                job.status, job.finished = "done", time.time()

    def ensure_study(self, study: LoadedStudy, agents: list[str] | None = None) -> list[Job]:
        """Queue every missing (agent, game) of the study: the humans' games, then the evaluation list."""
        jobs = []
        with self.sessions.read() as db:
            names = agents if agents is not None else agent_names(db, study)
            wanted = study_games(db, study)
            todo = {}
            for name in names:
                have = stored_plays(db, name, [g.key for _, g in wanted])
                todo[name] = [g for _, g in wanted if g.key not in have]
        for name, games in todo.items():
            if games:
                job = self.enqueue(study, name, games)
                if job not in jobs:
                    jobs.append(job)
        return jobs

    def jobs_for(self, study_id: str) -> list[Job]:
        return [j for j in self.jobs.values() if j.study_id == study_id]

    # ---- interactive requests (they wait on the worker, ahead of batch work)
    def trajectory(self, study: LoadedStudy, name: str, game: GameSpec, timeout: float = 60.0) -> Trajectory:
        return self.submit(lambda: self._stored_or_play(study, name, game)[0]).result(timeout)

    def probe(self, study: LoadedStudy, name: str, game: GameSpec, actions: list[int],
              timeout: float = 60.0) -> dict[str, Any]:
        return self.submit(lambda: probe(self._agent(name), study, game, actions)).result(timeout)


class ProbeError(ValueError):
    pass


def probe(agent: Agent, study: LoadedStudy, game: GameSpec, actions: list[int]) -> dict[str, Any]:
    """The policy's distribution at each state along a forced path of moves (before each move),
    and at the state the path reaches. Uses the play loop's forced actions, so the agent's memory
    (its LSTM state) is exactly what it would be had it made those moves itself."""
    bad = [a for a in actions if not (isinstance(a, int) and 0 <= a < N_ACTIONS)]
    if bad:
        raise ProbeError(f"actions must be 0..{N_ACTIONS - 1}, got {bad[0]!r}")
    if len(actions) > game.max_moves:
        raise ProbeError(f"{len(actions)} moves given, but the game allows {game.max_moves}")
    if agent.kind == "jump":
        if actions:
            raise ProbeError(f"{agent.name} jumps once from the start: it has no distribution along a path")
        t = play_game(agent, study, game)
        return {"agent": agent.name, "kind": "jump", "jump_to": list(t.final_cell), "along": [], "at_end": None,
                "position": list(game.start)}
    t = play_game(agent, study, game, forced=list(actions) + [0])
    if len(t.steps) < len(actions):
        raise ProbeError(f"the game ends after {len(t.steps)} of these {len(actions)} moves ({t.outcome})")
    along = [s.probs for s in t.steps[:len(actions)]]
    end = t.steps[len(actions)] if len(t.steps) > len(actions) else None
    position = end.from_cell if end else (t.steps[-1].to_cell if t.steps else game.start)
    return {"agent": agent.name, "kind": agent.kind, "along": along, "at_end": end.probs if end else None,
            "position": list(position), "game_over": end is None}
