"""Plays in the database as `model.records.Trajectory`, the one game record, and back; and the
one query of the humans' games that results read.

Human games are stored move by move as they happen; `trajectory(play)` reads one as the same
record an agent's evaluation produces, so statistics, exports and replays read one kind of
thing: success, moves, residual distance, step ratio and time used are the record's properties,
computed nowhere else. `store_trajectory` writes an agent's (or any finished) trajectory into
the same tables.

`human_plays` is the one query of a study's human games: the comparison and the report
(app/services/statistics.py), every CSV export, the agents' work list, the dashboard and the
games page all build on it, with explicit parameters for what differs between them (whose
games, practice games or not, games still being played or not).
"""

from __future__ import annotations

import secrets
from datetime import datetime
from typing import Iterable, Literal

from sqlalchemy import Select, func, select
from sqlalchemy.orm import Session

from app import models as m
from app.services import population as pop
from app.services.games import spec_of, time_used_s
from app.services.studies import game_row
from model.records import UNFINISHED, Step, Trajectory

# practice games: left out (every result), kept beside the scored ones (exports, the games
# page, when asked for), or only they (counting what was left out)
WITHOUT, WITH, ONLY = "without", "with", "only"
Practice = Literal["without", "with", "only"]


def trajectory(play: m.Play) -> Trajectory:
    """The play as the one game record (a human's with the time on the game's clock)."""
    steps = [Step(t=mv.step, from_cell=(mv.from_row, mv.from_col), action=mv.action,
                  to_cell=(mv.to_row, mv.to_col), probs=mv.probs, reaction_ms=mv.reaction_ms,
                  time_left_s=mv.time_left_s, think_ms=mv.think_ms) for mv in play.moves]
    return Trajectory(actor=play.actor, actor_kind=play.actor_kind, game=spec_of(play), steps=steps,
                      outcome=play.outcome or UNFINISHED, practice=play.practice,
                      clock_s=time_used_s(play) if play.actor_kind == m.HUMAN else None)


def human_plays(study_id: str, who: pop.Selection | Iterable[pop.Member], *, practice: Practice = WITHOUT,
                in_play: bool = False) -> Select:
    """The query of a study's human games (plays), unordered: callers order it, narrow it or
    count it.

    `who`: the members a selection kept (`population.selected`), or a `Selection` of
    participants="all" (no status needed: pilots and withdrawn participants are left out unless
    it includes them). Finished games only; `in_play`: and those being played (exports).
    Abandoned games are in it (results leave them out by their record, `Trajectory.result`)."""
    q = select(m.Play).where(m.Play.study_id == study_id, m.Play.actor_kind == m.HUMAN,
                             m.Play.status.in_((m.STARTED, m.DONE)) if in_play else m.Play.status == m.DONE)
    if isinstance(who, pop.Selection):
        if who.participants != "all":
            raise ValueError("a selection of completed participants needs their statuses: pass "
                             "population.selected()'s members")
        q = q.join(m.Participant, m.Play.participant_id == m.Participant.id)
        if not who.include_pilot:
            q = q.where(m.Participant.pilot.is_(False))
        if not who.include_withdrawn:
            q = q.where(m.Participant.state != m.WITHDRAWN)
    else:
        q = q.where(m.Play.participant_id.in_([x.participant.id for x in who]))
    if practice == WITHOUT:
        q = q.where(m.Play.practice.is_(False))
    elif practice == ONLY:
        q = q.where(m.Play.practice.is_(True))
    elif practice != WITH:
        raise ValueError(f"practice must be {WITHOUT!r}, {WITH!r} or {ONLY!r}, not {practice!r}")
    return q


def count(db: Session, q: Select) -> int:
    return db.scalar(select(func.count()).select_from(q.subquery()))


def store_trajectory(db: Session, traj: Trajectory, now: datetime, study_id: str | None = None,
                     meta: dict | None = None) -> m.Play:
    """Record a finished trajectory (e.g. an agent's) beside the human plays of the same game."""
    if traj.outcome not in ("success", "out_of_moves", "timeout"):
        raise ValueError(f"only finished trajectories are stored, this one is {traj.outcome!r}")
    if db.get(m.Game, traj.game.key) is None:
        db.add(game_row(traj.game))
    ordinal = db.scalar(select(func.count()).select_from(m.Play).where(m.Play.actor == traj.actor,
                                                                       m.Play.actor_kind == traj.actor_kind))
    play = m.Play(token=secrets.token_urlsafe(18), study_id=study_id, game_key=traj.game.key, actor=traj.actor,
                  actor_kind=traj.actor_kind, participant_id=None, practice=traj.practice, ordinal=ordinal,
                  status=m.DONE, time_limit_s=traj.game.time_limit_s, created_at=now, started_at=now,
                  ended_at=now, outcome=traj.outcome, n_moves=traj.n_steps,
                  final_row=traj.final_cell[0], final_col=traj.final_cell[1], meta=meta)
    for s in traj.steps:
        play.moves.append(m.Move(step=s.t, action=s.action, from_row=s.from_cell[0], from_col=s.from_cell[1],
                                 to_row=s.to_cell[0], to_col=s.to_cell[1],
                                 outcome=traj.outcome if s is traj.steps[-1] else "playing", server_at=now,
                                 reaction_ms=s.reaction_ms, time_left_s=s.time_left_s, probs=s.probs,
                                 think_ms=s.think_ms))
    db.add(play)
    db.flush()
    return play
