"""The common move in SQL Core: the next step of a running game, in time, by its own participant.

A study's most frequent request. Through the ORM (games.move) it loads a play, its game, moves,
image tokens, the participant and all their plays as objects and flushes them back: most of a
move's server time. Here the same move is one joined read of the play, one of its moves and
tokens, one of the participant's plays, and at most five writes (the move, a new image token, the
play, the participant's last-seen time, a finish), with the same rules (`GameState`) and the
same answer (`games.render`).

Only the ordinary case comes here; anything else - no or someone else's cookie, a repeated or
wrong step, a game not running, a deadline passed, a participant back after a timeout - returns
None before writing anything, and the caller plays the move through games.move, which owns
every such rule. tests/app/test_web_move_paths.py plays random games both ways and compares the
answers and the stored rows.
"""

from __future__ import annotations

import hmac
import secrets
from datetime import datetime
from typing import Any, Mapping

from sqlalchemy import insert, select, update
from sqlalchemy.orm import Session

from app import models as m
from app.services import games
from app.services import participants as pp
from app.services.studies import LoadedStudy
from model.env.grid import N_ACTIONS, GameState

P, G, U = m.Play.__table__.c, m.Game.__table__.c, m.Participant.__table__.c

_PLAY = (select(P.id, P.token, P.study_id, P.participant_id, P.practice, P.status, P.time_limit_s,
                P.started_at, P.deadline_at, G.area_id, G.start_row, G.start_col, G.goal_row, G.goal_col,
                G.max_moves, U.state, U.cookie_hash, U.last_seen_at)
         .select_from(m.Play.__table__.join(m.Game.__table__, G.key == P.game_key)
                      .join(m.Participant.__table__, U.id == P.participant_id))
         .with_for_update(of=m.Play.__table__))      # PostgreSQL: one move of a game at a time
_MOVES = select(m.Move.__table__.c.step, m.Move.__table__.c.action, m.Move.__table__.c.from_row,
                m.Move.__table__.c.from_col, m.Move.__table__.c.to_row, m.Move.__table__.c.to_col)
_TOKENS = select(m.PatchToken.__table__.c.role, m.PatchToken.__table__.c.row, m.PatchToken.__table__.c.col,
                 m.PatchToken.__table__.c.token)
_PLAYS = select(P.id, P.practice, P.status, P.ordinal)


def try_move(db: Session, study_of: Mapping[str, LoadedStudy], token: str, cookies: Mapping[str, str],
             step: int, action: int, reaction_ms: float | None, now: datetime) -> dict[str, Any] | None:
    """Play the move and return the game view, or None (nothing written) if it is not the
    ordinary case."""
    if not 0 <= action < N_ACTIONS:
        return None
    g = db.execute(_PLAY.where(P.token == token)).first()
    if g is None or g.study_id not in study_of or g.status != m.STARTED or g.state == m.TIMED_OUT:
        return None
    if g.deadline_at is not None and now >= g.deadline_at:
        return None
    secret = cookies.get(pp.cookie_name(g.study_id))
    if not secret or len(secret) > 100 or not hmac.compare_digest(pp.hash_secret(secret), g.cookie_hash):
        return None
    s = study_of[g.study_id]
    moves = db.execute(_MOVES.where(m.Move.__table__.c.play_id == g.id).order_by(m.Move.__table__.c.step)).all()
    if step != len(moves):
        return None

    state = GameState(s.grid, (g.start_row, g.start_col), (g.goal_row, g.goal_col), g.max_moves)
    for mv in moves:                        # (as games.state_of: the stored cells must agree)
        before = state.position
        state.step(mv.action)
        if (before, state.position) != ((mv.from_row, mv.from_col), (mv.to_row, mv.to_col)):
            raise RuntimeError(f"play {g.id} step {mv.step}: stored cells disagree with the rules")
    before = state.position
    state.step(action)

    tokens = [tuple(t) for t in db.execute(_TOKENS.where(m.PatchToken.__table__.c.play_id == g.id))]
    time_left = None if g.deadline_at is None else max(0.0, (g.deadline_at - now).total_seconds())
    db.execute(insert(m.Move.__table__).values(
        play_id=g.id, step=step, action=action, from_row=before[0], from_col=before[1],
        to_row=state.position[0], to_col=state.position[1], outcome=state.outcome, server_at=now,
        reaction_ms=reaction_ms, time_left_s=time_left))
    if not any(t[0] == games.SEEN and (t[1], t[2]) == state.position for t in tokens):
        t = (games.SEEN, state.position[0], state.position[1], secrets.token_urlsafe(18))
        db.execute(insert(m.PatchToken.__table__).values(play_id=g.id, role=t[0], row=t[1], col=t[2], token=t[3]))
        tokens.append(t)
    changes: dict[str, Any] = {"n_moves": state.moves_made}
    if state.done:
        changes.update(status=m.DONE, outcome=state.outcome, ended_at=now,
                       final_row=state.position[0], final_col=state.position[1])
    db.execute(update(m.Play.__table__).where(P.id == g.id).values(**changes))
    if now - g.last_seen_at >= pp.TOUCH_EVERY:           # (presence.touch, for a participant not timed out)
        db.execute(update(m.Participant.__table__).where(U.id == g.participant_id).values(last_seen_at=now))

    number = of = None
    if not g.practice or (state.done and g.state == m.PLAYING):
        plays = db.execute(_PLAYS.where(P.participant_id == g.participant_id)).all()   # (after the update)
        scored = pp.scored_of(plays)
        if not g.practice:
            number, of = [x.id for x in scored].index(g.id) + 1, len(scored)
        if state.done and g.state == m.PLAYING and scored and all(x.status == m.DONE for x in scored):
            # (pp.after_play: the last scored game finishes the participant)
            db.execute(update(m.Participant.__table__).where(U.id == g.participant_id)
                       .values(state=m.FINISHED, finished_at=now))
            db.execute(insert(m.Event.__table__).values(study_id=g.study_id, participant_id=g.participant_id,
                                                        play_id=None, kind="finished", at=now))

    return games.render(
        s.grid, token=g.token, practice=g.practice, status=changes.get("status", g.status),
        max_moves=g.max_moves, time_limit_s=g.time_limit_s, state=state, tokens=tokens,
        time_left=None if state.done else time_left,
        time_used=games.clock_used_s(g.started_at, now, g.time_limit_s) if state.done else None,
        number=number, of=of, png=lambda cell: s.images.png(g.area_id, cell))
