"""Database tables (SQLAlchemy 2). Human and agent play share `plays` and `moves`.

    studies        one row per study definition served (its definition as JSON, open or closed)
    participants   one per person per study: external id, state, last seen, completion code;
                   pilot flag, device report, comprehension check, questionnaire answers (v4)
    refusals       a declined consent: the study and the time, nothing about the person
    games          a game (model.records.GameSpec): dataset hash, area, start, goal, T; key = GameSpec.key
    plays          one actor playing one game: actor / actor_kind (human | agent), practice flag,
                   the opaque token the browser knows it by, status, clock, outcome
    moves          one row per move: step index, from/to cell, outcome after it, timings;
                   agents fill probs/think_ms (issue 5), humans reaction_ms/time_left_s
    patch_tokens   opaque names of the images a player has been shown (goal, visited cells)
    events         page events (load, refresh, focus lost...), refused moves, state changes
    agents         what each agent name stands for (spec, checkpoint and its sha256): an agent's
                   stored games (plays with actor_kind 'agent', one per game) belong to that name
    researcher_credentials   the researcher's login (a scrypt hash, never the password)
    researcher_sessions      logged-in researcher browsers (sha256 of the cookie, CSRF token, expiry)
    agent_jobs     an agent's game of a study for a worker to play (v5): queued, claimed, done or failed
    game_loads     per study and scored game, how many participants hold it (v6; kept by
                   app/services/assignment.py, so an assignment reads one row per game)
"""

from __future__ import annotations

from datetime import datetime

from sqlalchemy import (JSON, Boolean, Float, ForeignKey, Index, Integer, String, Text, UniqueConstraint, text)
from sqlalchemy.orm import Mapped, mapped_column, relationship

from app.db import Base, UTCDateTime

# Participant states (issue 4): the study's own life cycle of one person.
CONSENTED, PRACTISING, PLAYING, FINISHED, WITHDRAWN, TIMED_OUT = (
    "consented", "practising", "playing", "finished", "withdrawn", "timed_out")
PARTICIPANT_STATES = (CONSENTED, PRACTISING, PLAYING, FINISHED, WITHDRAWN, TIMED_OUT)

# Play statuses: assigned (not started), playing (clock running), finished (outcome set),
# released (an abandoned scored slot given back to the pool, never started).
ASSIGNED, STARTED, DONE, RELEASED = "assigned", "playing", "finished", "released"

HUMAN, AGENT = "human", "agent"


class Study(Base):
    __tablename__ = "studies"

    id: Mapped[str] = mapped_column(String(40), primary_key=True)
    title: Mapped[str] = mapped_column(String(200))
    definition: Mapped[dict] = mapped_column(JSON)
    definition_sha256: Mapped[str] = mapped_column(String(64))
    dataset_hash: Mapped[str] = mapped_column(String(64))
    is_open: Mapped[bool] = mapped_column(Boolean, default=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime)
    updated_at: Mapped[datetime] = mapped_column(UTCDateTime)
    # the secret of the study's pilot link (/s/<id>?pilot=<token>), shown to the researcher (v4)
    pilot_token: Mapped[str | None] = mapped_column(String(64))


class Participant(Base):
    __tablename__ = "participants"
    __table_args__ = (UniqueConstraint("study_id", "external_id"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    study_id: Mapped[str] = mapped_column(ForeignKey("studies.id"))
    external_id: Mapped[str] = mapped_column(String(128))      # PROLIFIC_PID, participant=..., or anon-...
    id_source: Mapped[str] = mapped_column(String(16))          # prolific | param | anonymous
    prolific_study_id: Mapped[str | None] = mapped_column(String(128))
    prolific_session_id: Mapped[str | None] = mapped_column(String(128))
    # sha256 of the secret in the participant's cookie (the secret itself is never stored)
    cookie_hash: Mapped[str] = mapped_column(String(64), unique=True)
    state: Mapped[str] = mapped_column(String(16))
    completion_code: Mapped[str] = mapped_column(String(64))
    consented_at: Mapped[datetime] = mapped_column(UTCDateTime)
    last_seen_at: Mapped[datetime] = mapped_column(UTCDateTime)
    scored_started_at: Mapped[datetime | None] = mapped_column(UTCDateTime)
    finished_at: Mapped[datetime | None] = mapped_column(UTCDateTime)
    user_agent: Mapped[str | None] = mapped_column(String(400))
    # what another browser must give to continue this participant's session (v3)
    resume_code: Mapped[str | None] = mapped_column(String(16))
    # v4 (issue 12): a researcher's pilot run (left out of every result unless asked for)
    pilot: Mapped[bool] = mapped_column(Boolean, default=False, server_default=text("false"))
    # the latest device report of the page (viewport, screen, pixel ratio, pointer...) and the
    # server's verdict against the study's device rules ({"ok": bool, "problems": [...]})
    device: Mapped[dict | None] = mapped_column(JSON)
    comprehension_at: Mapped[datetime | None] = mapped_column(UTCDateTime)     # comprehension check passed
    questionnaire: Mapped[dict | None] = mapped_column(JSON)                   # question id -> answer
    questionnaire_at: Mapped[datetime | None] = mapped_column(UTCDateTime)

    plays: Mapped[list["Play"]] = relationship(back_populates="participant", order_by="Play.id")


class Refusal(Base):
    __tablename__ = "refusals"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    study_id: Mapped[str] = mapped_column(ForeignKey("studies.id"))
    at: Mapped[datetime] = mapped_column(UTCDateTime)


class Game(Base):
    __tablename__ = "games"

    key: Mapped[str] = mapped_column(String(200), primary_key=True)   # model.records.GameSpec.key
    dataset_hash: Mapped[str] = mapped_column(String(64))
    area_id: Mapped[str] = mapped_column(String(200))
    split: Mapped[str] = mapped_column(String(8))
    start_row: Mapped[int] = mapped_column(Integer)
    start_col: Mapped[int] = mapped_column(Integer)
    goal_row: Mapped[int] = mapped_column(Integer)
    goal_col: Mapped[int] = mapped_column(Integer)
    max_moves: Mapped[int] = mapped_column(Integer)
    difficulty: Mapped[int] = mapped_column(Integer)


class Play(Base):
    __tablename__ = "plays"
    __table_args__ = (Index("ix_plays_study_game", "study_id", "game_key"),
                      Index("ix_plays_participant", "participant_id"),
                      # an agent plays a game once: its stored game is the cache (issue 5)
                      Index("ux_plays_agent_game", "actor", "game_key", unique=True,
                            sqlite_where=text("actor_kind = 'agent'"),
                            postgresql_where=text("actor_kind = 'agent'")))

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    token: Mapped[str] = mapped_column(String(64), unique=True)     # the only name the browser knows
    study_id: Mapped[str | None] = mapped_column(ForeignKey("studies.id"))
    game_key: Mapped[str] = mapped_column(ForeignKey("games.key"))
    actor: Mapped[str] = mapped_column(String(128))                # participant external id or agent name
    actor_kind: Mapped[str] = mapped_column(String(8))             # human | agent
    participant_id: Mapped[int | None] = mapped_column(ForeignKey("participants.id"))
    practice: Mapped[bool] = mapped_column(Boolean, default=False)
    ordinal: Mapped[int] = mapped_column(Integer)                  # position in the actor's sequence
    status: Mapped[str] = mapped_column(String(10))
    time_limit_s: Mapped[float | None] = mapped_column(Float)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime)
    started_at: Mapped[datetime | None] = mapped_column(UTCDateTime)
    deadline_at: Mapped[datetime | None] = mapped_column(UTCDateTime)
    ended_at: Mapped[datetime | None] = mapped_column(UTCDateTime)
    outcome: Mapped[str | None] = mapped_column(String(16))        # success | out_of_moves | timeout | abandoned
    n_moves: Mapped[int] = mapped_column(Integer, default=0)
    final_row: Mapped[int | None] = mapped_column(Integer)
    final_col: Mapped[int | None] = mapped_column(Integer)
    meta: Mapped[dict | None] = mapped_column(JSON)                 # agents: checkpoint, seed... (issue 5)

    game: Mapped[Game] = relationship()
    participant: Mapped[Participant | None] = relationship(back_populates="plays")
    moves: Mapped[list["Move"]] = relationship(back_populates="play", order_by="Move.step")
    # the opaque names of the images this play has shown (a move reads and extends them)
    tokens: Mapped[list["PatchToken"]] = relationship(order_by="PatchToken.token")


class GameLoad(Base):
    """How many participants hold a scored game of a study: what `assignment.counted` counts over
    the plays, kept so that an assignment under the study's lock reads a row per game instead of
    every scored play of the study. Written only under that lock (app/services/assignment.py)."""
    __tablename__ = "game_loads"

    study_id: Mapped[str] = mapped_column(ForeignKey("studies.id"), primary_key=True)
    game_key: Mapped[str] = mapped_column(ForeignKey("games.key"), primary_key=True)
    holders: Mapped[int] = mapped_column(Integer)


class Move(Base):
    __tablename__ = "moves"
    __table_args__ = (UniqueConstraint("play_id", "step"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    play_id: Mapped[int] = mapped_column(ForeignKey("plays.id"))
    step: Mapped[int] = mapped_column(Integer)                      # 0-based move index in the game
    action: Mapped[int] = mapped_column(Integer)                    # 0 = up, then clockwise
    from_row: Mapped[int] = mapped_column(Integer)
    from_col: Mapped[int] = mapped_column(Integer)
    to_row: Mapped[int] = mapped_column(Integer)
    to_col: Mapped[int] = mapped_column(Integer)
    outcome: Mapped[str] = mapped_column(String(16))               # the game's outcome after this move
    server_at: Mapped[datetime] = mapped_column(UTCDateTime)
    reaction_ms: Mapped[float | None] = mapped_column(Float)        # humans: client performance.now() delta
    time_left_s: Mapped[float | None] = mapped_column(Float)        # humans: server clock at the move
    probs: Mapped[list | None] = mapped_column(JSON)                # agents: policy distribution
    think_ms: Mapped[float | None] = mapped_column(Float)           # agents: time to choose

    play: Mapped[Play] = relationship(back_populates="moves")


class PatchToken(Base):
    __tablename__ = "patch_tokens"
    __table_args__ = (UniqueConstraint("play_id", "role", "row", "col"),)

    token: Mapped[str] = mapped_column(String(64), primary_key=True)
    play_id: Mapped[int] = mapped_column(ForeignKey("plays.id"))
    role: Mapped[str] = mapped_column(String(8))                    # goal | seen
    row: Mapped[int] = mapped_column(Integer)
    col: Mapped[int] = mapped_column(Integer)


class Event(Base):
    __tablename__ = "events"
    __table_args__ = (Index("ix_events_participant", "participant_id"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    study_id: Mapped[str] = mapped_column(ForeignKey("studies.id"))
    participant_id: Mapped[int | None] = mapped_column(ForeignKey("participants.id"))
    play_id: Mapped[int | None] = mapped_column(ForeignKey("plays.id"))
    kind: Mapped[str] = mapped_column(String(32))
    at: Mapped[datetime] = mapped_column(UTCDateTime)
    client_ms: Mapped[float | None] = mapped_column(Float)         # performance.now() when sent
    detail: Mapped[dict | None] = mapped_column(JSON)


class AgentRecord(Base):
    __tablename__ = "agents"

    name: Mapped[str] = mapped_column(String(128), primary_key=True)   # = plays.actor of its games
    spec: Mapped[str] = mapped_column(String(1000))                     # model.agents.registry spec
    kind: Mapped[str] = mapped_column(String(40))
    checkpoint_path: Mapped[str | None] = mapped_column(String(1000))
    checkpoint_sha256: Mapped[str | None] = mapped_column(String(64))
    origin: Mapped[str] = mapped_column(String(12))                     # study | upload
    study_id: Mapped[str | None] = mapped_column(ForeignKey("studies.id"))   # uploads: the study it was added to
    meta: Mapped[dict | None] = mapped_column(JSON)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime)


class ResearcherCredential(Base):
    __tablename__ = "researcher_credentials"

    username: Mapped[str] = mapped_column(String(64), primary_key=True)
    password_hash: Mapped[str] = mapped_column(String(300))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime)


class ResearcherSession(Base):
    __tablename__ = "researcher_sessions"

    token_hash: Mapped[str] = mapped_column(String(64), primary_key=True)   # sha256 of the cookie
    username: Mapped[str] = mapped_column(String(64))
    csrf_token: Mapped[str] = mapped_column(String(64))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime)
    last_seen_at: Mapped[datetime] = mapped_column(UTCDateTime)
    expires_at: Mapped[datetime] = mapped_column(UTCDateTime)


class LoginAttempt(Base):
    """Researcher logins (v3): recent failures, and the last success per account (its client is
    exempt from the account-wide limit). In the database, so every worker's throttle sees them."""

    __tablename__ = "login_attempts"
    __table_args__ = (Index("ix_login_attempts_at", "at"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    username: Mapped[str] = mapped_column(String(64))
    client: Mapped[str] = mapped_column(String(64))
    ok: Mapped[bool] = mapped_column(Boolean, default=False)
    at: Mapped[datetime] = mapped_column(UTCDateTime)


NEW_IN_V2 = ("agents", "researcher_credentials", "researcher_sessions")
NEW_IN_V3 = ("login_attempts",)
# v4 (issue 12): columns added to existing tables
NEW_COLUMNS_IN_V4 = {"participants": ("pilot", "device", "comprehension_at", "questionnaire", "questionnaire_at"),
                     "studies": ("pilot_token",)}


# Agent jobs (v5): statuses and priorities.
JOB_QUEUED, JOB_RUNNING, JOB_DONE, JOB_FAILED = "queued", "running", "done", "failed"
JOB_STATUSES = (JOB_QUEUED, JOB_RUNNING, JOB_DONE, JOB_FAILED)
INTERACTIVE, BATCH = "interactive", "batch"


class AgentJob(Base):
    """One agent on one game of one study, for a worker to play (app/worker.py). Queued by the
    researcher's "run agents" (or at start), claimed by a worker, done once the agent's game is
    stored in plays (the cache: a game stored already is done without playing). In the database,
    so every web worker sees the same queue and progress, and several workers share it.

    Rows queued together for an agent share `job_id`: the pages show each agent's latest job.
    At most one open (queued or running) row per (study, agent, game). A `running` row whose
    `heartbeat_at` is too old belongs to a worker that died: it goes back to queued."""

    __tablename__ = "agent_jobs"
    __table_args__ = (Index("ix_agent_jobs_claim", "status", "priority", "id"),
                      Index("ix_agent_jobs_study_agent", "study_id", "agent", "job_id"),
                      Index("ux_agent_jobs_open", "study_id", "agent", "game_key", unique=True,
                            sqlite_where=text("status IN ('queued', 'running')"),
                            postgresql_where=text("status IN ('queued', 'running')")))

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    job_id: Mapped[int] = mapped_column(Integer)                    # the rows queued together for an agent
    study_id: Mapped[str] = mapped_column(ForeignKey("studies.id"))
    agent: Mapped[str] = mapped_column(String(128))                 # = agents.name, plays.actor
    game_key: Mapped[str] = mapped_column(String(200))              # GameSpec.key (not always in `games` yet)
    game: Mapped[dict] = mapped_column(JSON)                        # the GameSpec itself
    priority: Mapped[str] = mapped_column(String(12))               # interactive | batch (claimed first: interactive)
    status: Mapped[str] = mapped_column(String(8))                  # queued | running | done | failed
    computed: Mapped[bool | None] = mapped_column(Boolean)          # done: played now (else found stored)
    error: Mapped[str | None] = mapped_column(Text)
    attempts: Mapped[int] = mapped_column(Integer, default=0)       # claims; a game that kills workers fails
    claimed_by: Mapped[str | None] = mapped_column(String(128))     # host:pid:id of the worker playing it
    created_at: Mapped[datetime] = mapped_column(UTCDateTime)
    started_at: Mapped[datetime | None] = mapped_column(UTCDateTime)
    heartbeat_at: Mapped[datetime | None] = mapped_column(UTCDateTime)
    finished_at: Mapped[datetime | None] = mapped_column(UTCDateTime)


NEW_IN_V5 = ("agent_jobs",)
