"""The agents' games: which agents a study compares, which games they should play, their stored
games, the job queue a worker plays from (app/worker.py), its progress, and the interactive
requests of the researcher pages (an agent's trajectory for a game, a probe of its policy).

Every game an agent plays is stored in the tables human games use (plays/moves, actor = the
agent's name, actor_kind 'agent', per-step probabilities and think times in moves.probs/think_ms).

- An agent plays each game once: a stored (agent, game) is the cache and is never recomputed
  (a unique index on plays enforces it, so two processes playing the same game is harmless).
  An agent name stands for one agent: its spec and checkpoint sha256 are kept in the `agents`
  table, and a different checkpoint under a name that already has games is refused.
- Games are played by the one play loop (`model.agents.play.play`), argmax for policies;
  sampled agents (Privileged Random) draw game g from `default_rng([seed, crc32(g.key)])`, so a
  game's result does not depend on which other games ran, where, or in what order.
- Batch work (a study's missing games) is a row per (agent, game) in `agent_jobs`, queued here
  and played by a worker: one thread in the web process by default, or `airloc worker`
  processes. Progress is read from the rows, so every web worker shows the same.
- Interactive requests (a replay's trajectory, a probe) are answered in the web process that
  gets them, with its own agent objects (`AgentCache`): a probe is a few milliseconds of
  inference and a trajectory one game, so the answer comes within the request, whether or not
  a worker runs, and never waits behind a study's batch. An agent object is used by one request
  at a time (it keeps per-game state); a request waits for it at most `wait_s`, then 503 busy.
"""

from __future__ import annotations

import logging
import threading
import zlib
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable

import numpy as np
from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app import models as m
from app.db import Busy, Database
from app.services.population import Selection
from app.services.records import human_plays, store_trajectory, trajectory
from app.services.studies import LoadedStudy
from app.studies import StudyError
from model.agents.base import Agent
from model.env.grid import N_ACTIONS
from model.records import GameSpec, Trajectory

log = logging.getLogger("airloc.agents")

PLAYED, EVAL = "played", "eval"
INTERACTIVE, BATCH = m.INTERACTIVE, m.BATCH
QUEUED, RUNNING, DONE, FAILED = m.JOB_QUEUED, m.JOB_RUNNING, m.JOB_DONE, m.JOB_FAILED
OPEN = (QUEUED, RUNNING)


def utcnow() -> datetime:
    """Job times are wall-clock times (a worker's liveness), never the study's clock."""
    return datetime.now(timezone.utc)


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


# whose games the agents play: everyone's who has not withdrawn, pilot runs too (so that a
# comparison with them, when asked for, has its agents' games)
AGENTS_PLAY_FOR = Selection("all", include_pilot=True)


def human_games(db: Session, study: LoadedStudy) -> list[GameSpec]:
    """The scored games the study's participants finished (withdrawn participants left out)."""
    keys = human_plays(study.id, AGENTS_PLAY_FOR).with_only_columns(m.Play.game_key)
    rows = db.scalars(select(m.Game).where(m.Game.key.in_(keys)).order_by(m.Game.key))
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


def missing_games(db: Session, study: LoadedStudy, names: list[str] | None = None) -> dict[str, list[GameSpec]]:
    """Per agent (all of the study's unless named), the games it should have played and has not."""
    names = agent_names(db, study) if names is None else names
    wanted = [g for _, g in study_games(db, study)]
    out = {}
    for name in names:
        have = stored_plays(db, name, [g.key for g in wanted])
        out[name] = [g for g in wanted if g.key not in have]
    return out


# -- playing one game ----------------------------------------------------------------------------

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


Finish = Callable[[Session, bool], None]
# use_agent(name, fn): fn(the agent named `name`), with whatever the caller's agent objects need
UseAgent = Callable[[str, Callable[[Agent], Any]], Any]


def stored_or_play(sessions: Database, clock: Callable[[], datetime], study: LoadedStudy, name: str,
                   game: GameSpec, use_agent: UseAgent, finish: Finish | None = None) -> tuple[Trajectory, bool]:
    """The agent's game: from the database, else played now and stored. (trajectory, computed)

    No transaction is open while the agent plays. `finish(db, computed)`, when given, runs in
    the transaction that stores the game (or in one of its own when it was stored already), so
    a job is marked done together with its game."""
    def stored() -> Trajectory | None:
        with sessions.read() as db:
            p = stored_plays(db, name, [game.key]).get(game.key)
            return None if p is None else trajectory(p)

    def found(t: Trajectory) -> tuple[Trajectory, bool]:
        if finish is not None:
            with sessions.write() as db:
                finish(db, False)
        return t, False

    t = stored()
    if t is not None:
        return found(t)
    traj, sampled = use_agent(name, lambda a: (play_game(a, study, game), getattr(a, "always_stochastic", False)))
    for attempt in range(3):
        try:
            with sessions.write() as db:
                row = db.get(m.AgentRecord, name)
                meta = {"spec": row.spec, "kind": row.kind, "checkpoint_sha256": row.checkpoint_sha256,
                        "seed": study.definition.agents.seed, "play": "sampled" if sampled else "argmax",
                        "study": study.id}
                store_trajectory(db, traj, clock(), study_id=None, meta=meta)
                if finish is not None:
                    finish(db, True)
            return traj, True
        except IntegrityError:
            # Stored meanwhile by another process (a worker, `airloc study report`): theirs is the
            # game. Or another agent's first game of this key added its `games` row: store again.
            t = stored()
            if t is not None:
                return found(t)
            if attempt == 2:
                raise
    raise AssertionError("unreachable")


def run_missing(sessions: Database, clock: Callable[[], datetime], study: LoadedStudy,
                progress: bool = True) -> int:
    """Play every missing (agent, game) of the study here and now (the command line's way;
    the server queues jobs for its worker). Returns how many games were played."""
    from tqdm.auto import tqdm

    with sessions.read() as db:
        todo = [(n, g) for n, games in missing_games(db, study).items() for g in games]
    agents: dict[str, Agent] = {}

    def use_agent(name: str, fn: Callable[[Agent], Any]) -> Any:
        if name not in agents:
            with sessions.read() as db:
                agents[name] = build_agent(db.get(m.AgentRecord, name))
        return fn(agents[name])

    played = 0
    for name, game in tqdm(todo, desc="agent games", unit="game", disable=not progress):
        played += stored_or_play(sessions, clock, study, name, game, use_agent)[1]
    return played


# -- the job queue -------------------------------------------------------------------------------

def game_json(game: GameSpec) -> dict[str, Any]:
    d = asdict(game)
    d["start"], d["goal"] = list(game.start), list(game.goal)
    return d


def game_from_json(d: dict[str, Any]) -> GameSpec:
    return GameSpec(**{**d, "start": tuple(d["start"]), "goal": tuple(d["goal"])})


@dataclass(frozen=True)
class Job:
    """One agent's games queued together for one study, as the researcher pages show it
    (computed from its `agent_jobs` rows). Two Jobs are equal when they are the same job."""

    id: int
    study_id: str
    agent: str
    total: int = field(default=0, compare=False)
    done: int = field(default=0, compare=False)         # games finished (played now or found stored)
    computed: int = field(default=0, compare=False)     # ... of which played now
    status: str = field(default=QUEUED, compare=False)  # queued | running | done | failed
    error: str | None = field(default=None, compare=False)

    def to_dict(self) -> dict[str, Any]:
        return {"id": self.id, "study": self.study_id, "agent": self.agent, "total": self.total, "done": self.done,
                "computed": self.computed, "status": self.status, "error": self.error}


def _insert(db: Session):
    if db.get_bind().dialect.name == "postgresql":
        from sqlalchemy.dialects.postgresql import insert
    else:
        from sqlalchemy.dialects.sqlite import insert
    return insert(m.AgentJob).on_conflict_do_nothing()


def queue_games(db: Session, study_id: str, name: str, games: list[GameSpec], now: datetime,
                priority: str = BATCH) -> None:
    """Queue `name` on `games` of the study. A game queued or running for it already is not
    queued again (a unique index; on PostgreSQL a concurrent queueing waits, then skips it).
    The rows join the agent's unfinished job, if it has one, else they make a new job."""
    if not games:
        return
    J = m.AgentJob
    job_id = db.scalar(select(func.max(J.job_id)).where(J.study_id == study_id, J.agent == name,
                                                        J.status.in_(OPEN)))
    if job_id is None:
        job_id = (db.scalar(select(func.max(J.job_id))) or 0) + 1
    rows = [{"job_id": job_id, "study_id": study_id, "agent": name, "game_key": g.key, "game": game_json(g),
             "priority": priority, "status": QUEUED, "attempts": 0, "created_at": now}
            for g in dict.fromkeys(games)]
    db.execute(_insert(db), rows)


def jobs_for(db: Session, study_id: str, agents: list[str] | None = None) -> list[Job]:
    """Each agent's latest job in the study (in the order of their first rows)."""
    J = m.AgentJob
    latest = (select(J.agent, func.max(J.job_id).label("job_id")).where(J.study_id == study_id)
              .group_by(J.agent).subquery())
    q = (select(J.agent, J.job_id, J.status, J.computed, J.error, J.id)
         .join(latest, (J.agent == latest.c.agent) & (J.job_id == latest.c.job_id))
         .where(J.study_id == study_id).order_by(J.id))
    if agents is not None:
        q = q.where(J.agent.in_(agents))
    rows: dict[tuple[str, int], list] = {}
    for r in db.execute(q):
        rows.setdefault((r.agent, r.job_id), []).append(r)
    return [_job(study_id, agent, job_id, rs) for (agent, job_id), rs in rows.items()]


def _job(study_id: str, agent: str, job_id: int, rows: list) -> Job:
    statuses = [r.status for r in rows]
    done = statuses.count(DONE)
    failed = [r for r in rows if r.status == FAILED]
    if failed:
        status = FAILED
    elif done == len(rows):
        status = DONE
    elif RUNNING in statuses or done:
        status = RUNNING
    else:
        status = QUEUED
    return Job(job_id, study_id, agent, total=len(rows), done=done, computed=sum(bool(r.computed) for r in rows),
               status=status, error=failed[0].error if failed else None)


# -- the web app's service ----------------------------------------------------------------------

class AgentsBusy(Busy):
    """The agent asked for is answering another request (503 busy with Retry-After)."""


class AgentCache:
    """This process's agent objects for interactive requests: built on first use, rebuilt when
    the name's checkpoint changed. An agent keeps per-game state, so each is used by one request
    at a time; a request waits for it at most `wait_s`."""

    def __init__(self, sessions: Database, wait_s: float = 20.0):
        self.sessions, self.wait_s = sessions, wait_s
        self._lock = threading.Lock()
        self._slots: dict[str, _Slot] = {}

    def use(self, name: str, fn: Callable[[Agent], Any]) -> Any:
        """fn(the agent named `name`), once no other request of this process uses it."""
        with self.sessions.read() as db:
            row = db.get(m.AgentRecord, name)
        if row is None:
            raise KeyError(f"no agent named {name!r}")
        with self._lock:
            slot = self._slots.setdefault(name, _Slot())
        if not slot.lock.acquire(timeout=self.wait_s):
            raise AgentsBusy(f"agent {name!r} is answering another request (waited {self.wait_s:g} s)")
        try:
            if slot.agent is None or slot.sha256 != row.checkpoint_sha256:
                slot.agent, slot.sha256 = build_agent(row), row.checkpoint_sha256
            return fn(slot.agent)
        finally:
            slot.lock.release()


@dataclass
class _Slot:
    agent: Agent | None = None
    sha256: str | None = None
    lock: threading.Lock = field(default_factory=threading.Lock)


class AgentGames:
    """What the web app asks of the agents: queue a study's missing games (a worker plays them,
    `wake` tells this process's worker, if it has one), read the jobs' progress, and answer
    interactive requests here and now."""

    def __init__(self, sessions: Database, clock: Callable[[], datetime], wake: Callable[[], None] | None = None,
                 wait_s: float = 20.0):
        self.sessions, self.clock, self.wake = sessions, clock, wake
        self.cache = AgentCache(sessions, wait_s)

    def ensure_study(self, study: LoadedStudy, agents: list[str] | None = None) -> list[Job]:
        """Queue every missing (agent, game) of the study: the humans' games, then the evaluation
        list. Returns the jobs of the agents that have games missing (new or already queued).
        The missing games are found in a read; the one write only inserts the rows (a game
        stored in between is found stored by the worker, and done without playing)."""
        with self.sessions.read() as db:
            todo = {n: g for n, g in missing_games(db, study, agents).items() if g}
        if not todo:
            return []
        with self.sessions.write() as db:
            for name, games in todo.items():
                queue_games(db, study.id, name, games, utcnow())
            db.flush()
            jobs = jobs_for(db, study.id, list(todo))
        if self.wake is not None:
            self.wake()
        return jobs

    def jobs_for(self, study_id: str) -> list[Job]:
        with self.sessions.read() as db:
            return jobs_for(db, study_id)

    def trajectory(self, study: LoadedStudy, name: str, game: GameSpec) -> Trajectory:
        """The agent's game: stored, else played here now (and stored)."""
        return stored_or_play(self.sessions, self.clock, study, name, game, self.cache.use)[0]

    def probe(self, study: LoadedStudy, name: str, game: GameSpec, actions: list[int]) -> dict[str, Any]:
        return self.cache.use(name, lambda agent: probe(agent, study, game, actions))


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
