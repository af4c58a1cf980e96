"""Game sessions: a human's game in the database, played by the one set of rules (GameState).

The server owns the clock: the deadline is set when the participant starts the game, and a
move arriving after it is refused and ends the game as timed out. Every move is committed
before its answer is sent. A move names its step index (0 for the first move): the same step
sent twice counts once, so a retried request cannot move twice.

What the browser gets (`view`) is what the participant may see: the grid's size, where they
started and have been, the patches of those cells and of the goal under opaque tokens,
moves and time left. Never the area, the goal's cell, or the game's key.
"""

from __future__ import annotations

import secrets
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from app import models as m
from app.errors import ApiError, conflict
from app.services import participants as pp
from model.env.grid import N_ACTIONS, PLAYING, TIMEOUT, GameState, Grid
from model.records import GameSpec

GOAL, SEEN = "goal", "seen"


def spec_of(play: m.Play) -> GameSpec:
    g = play.game
    return GameSpec(g.dataset_hash, g.area_id, (g.start_row, g.start_col), (g.goal_row, g.goal_col),
                    g.max_moves, play.time_limit_s, g.split)


def state_of(play: m.Play, grid: Grid) -> GameState:
    """Replay the stored moves through the rules: the one way a game's position is known."""
    spec = spec_of(play)
    state = GameState(grid, spec.start, spec.goal, spec.max_moves)
    for mv in play.moves:
        before = state.position
        state.step(mv.action)
        if (before, state.position) != ((mv.from_row, mv.from_col), (mv.to_row, mv.to_col)):
            raise RuntimeError(f"play {play.id} step {mv.step}: stored cells disagree with the rules")
    if play.outcome == TIMEOUT:
        state.time_out()
    return state


def _token(db: Session, play: m.Play, role: str, cell) -> str:
    row = db.scalar(select(m.PatchToken).where(m.PatchToken.play_id == play.id, m.PatchToken.role == role,
                                               m.PatchToken.row == cell[0], m.PatchToken.col == cell[1]))
    if row is None:
        row = m.PatchToken(token=secrets.token_urlsafe(18), play_id=play.id, role=role, row=cell[0], col=cell[1])
        db.add(row)
        db.flush()
    return row.token


def time_left_s(play: m.Play, now: datetime) -> float | None:
    if play.deadline_at is None:
        return None
    return max(0.0, (play.deadline_at - now).total_seconds())


def start(db: Session, play: m.Play, grid: Grid, now: datetime) -> None:
    """Start the clock (once: starting a started game changes nothing)."""
    if play.status == m.RELEASED:
        raise conflict("released", "this game was given back after a long absence; reload the page")
    if play.status != m.ASSIGNED:
        return
    play.status, play.started_at = m.STARTED, now
    if play.time_limit_s is not None:
        play.deadline_at = now + timedelta(seconds=play.time_limit_s)
    spec = spec_of(play)
    _token(db, play, GOAL, spec.goal)
    _token(db, play, SEEN, spec.start)
    if play.participant is not None:
        pp.log(db, play.participant, "game_started", now, play=play)


def _finish(db: Session, play: m.Play, state: GameState, now: datetime) -> None:
    play.status, play.outcome, play.ended_at = m.DONE, state.outcome, now
    play.n_moves, (play.final_row, play.final_col) = state.moves_made, state.position
    if play.participant is not None:
        pp.after_play(db, play.participant, now)


def expire_if_due(db: Session, play: m.Play, grid: Grid, now: datetime) -> bool:
    """End a running game whose deadline has passed; True if it did."""
    if play.status != m.STARTED or play.deadline_at is None or now < play.deadline_at:
        return False
    state = state_of(play, grid)
    state.time_out()
    _finish(db, play, state, now)
    return True


@dataclass
class MoveResult:
    repeated: bool


def move(db: Session, play: m.Play, grid: Grid, step: int, action: int, reaction_ms: float | None,
         now: datetime) -> MoveResult:
    if not 0 <= action < N_ACTIONS:     # schemas check this too; the rules are the last word
        raise ApiError(422, "unknown_action", f"action must be 0..{N_ACTIONS - 1}, got {action}")
    done = {mv.step: mv for mv in play.moves}
    if step in done:
        if done[step].action != action:
            raise conflict("step_taken", f"step {step} was already played with action {done[step].action}; "
                                         f"this request asks for action {action}")
        return MoveResult(repeated=True)
    if play.status == m.ASSIGNED:
        raise conflict("not_started", "the game has not started yet")
    if play.status == m.RELEASED:
        raise conflict("released", "this game was given back after a long absence; reload the page")
    if play.status == m.DONE:
        raise conflict("game_over", f"the game is over ({play.outcome}); no more moves")
    if expire_if_due(db, play, grid, now):
        late = (now - play.deadline_at).total_seconds()
        pp.log(db, play.participant, "move_refused_late", now, play=play,
               detail={"step": step, "action": action, "late_s": round(late, 3)})
        raise conflict("time_up", f"time is up: the move arrived {late:.2f} s after the deadline; "
                                  f"the game ended as timed out")
    state = state_of(play, grid)
    if step != state.moves_made:
        raise conflict("wrong_step", f"the next move is step {state.moves_made}, not step {step}")
    before = state.position
    state.step(action)
    play.moves.append(m.Move(step=step, action=action, from_row=before[0], from_col=before[1],
                             to_row=state.position[0], to_col=state.position[1], outcome=state.outcome,
                             server_at=now, reaction_ms=reaction_ms, time_left_s=time_left_s(play, now)))
    play.n_moves = state.moves_made
    _token(db, play, SEEN, state.position)
    if state.done:
        _finish(db, play, state, now)
    db.flush()
    return MoveResult(repeated=False)


def view(db: Session, play: m.Play, grid: Grid, now: datetime, scored_index: int | None = None,
         scored_total: int | None = None) -> dict[str, Any]:
    """What the participant's browser may know about this game, and nothing more."""
    out: dict[str, Any] = {
        "game": play.token, "practice": play.practice, "status": play.status,
        "number": scored_index, "of": scored_total,
        "grid": {"rows": grid.rows, "cols": grid.cols},
        "max_moves": play.game.max_moves, "time_limit_s": play.time_limit_s,
    }
    if play.status in (m.ASSIGNED, m.RELEASED):
        return out
    state = state_of(play, grid)
    tokens, goal = {}, None
    for t in db.scalars(select(m.PatchToken).where(m.PatchToken.play_id == play.id)):   # one query for all
        if t.role == SEEN:
            tokens[(t.row, t.col)] = t.token
        elif t.role == GOAL:
            goal = t.token
    left = time_left_s(play, now) if play.status == m.STARTED else None
    out.update({
        "moves_made": state.moves_made, "moves_left": state.moves_left,
        "time_left_ms": None if left is None else int(left * 1000),
        "position": list(state.position), "start": list(state.path[0]),
        "on_area": grid.inside(state.position),
        "path": [list(c) for c in state.path],
        "current_image": image_url(tokens[state.position]),
        "goal_image": image_url(goal),
        "seen": [{"cell": list(c), "image": image_url(t)} for c, t in tokens.items()],
        "outcome": None if state.outcome == PLAYING else state.outcome,
    })
    if play.status == m.DONE:
        used = (play.ended_at - play.started_at).total_seconds()
        out["time_used_s"] = round(min(used, play.time_limit_s or used), 1)
    return out


def image_url(token: str) -> str:
    return f"/api/img/{token}"
