"""Plays in the database as `model.records.Trajectory`, the one game record, and back.

Human games are stored move by move as they happen; `trajectory(play)` reads one as the same
record an agent's evaluation produces, so statistics and exports read one kind of thing.
`store_trajectory` writes an agent's (or any finished) trajectory into the same tables.
"""

from __future__ import annotations

import secrets
from datetime import datetime

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app import models as m
from app.services.games import spec_of
from app.services.studies import game_row
from model.records import Step, Trajectory


def trajectory(play: m.Play) -> Trajectory:
    steps = [Step(t=mv.step, from_cell=(mv.from_row, mv.from_col), action=mv.action,
                  to_cell=(mv.to_row, mv.to_col), probs=mv.probs, reaction_ms=mv.reaction_ms,
                  time_left_s=mv.time_left_s, think_ms=mv.think_ms) for mv in play.moves]
    return Trajectory(actor=play.actor, actor_kind=play.actor_kind, game=spec_of(play), steps=steps,
                      outcome=play.outcome or "unfinished", practice=play.practice)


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
