"""Game sessions: a human's game in the database, played by the one set of rules (GameState).

The server owns the clock: the deadline is set when the participant starts the game, and a
move arriving after it is refused and ends the game as timed out. Every move is committed
before its answer is sent.

Timed out or abandoned: a game whose deadline passes ends as `timeout` only if the participant
was there when the clock ran out, otherwise as `abandoned` (`present_at_deadline`): they had
closed the page or put it out of view (`unload`, `hidden`) without coming back before the
deadline, or nothing at all was heard from their browser within `NEAR_S` of it. The page's
own countdown asks the server at the deadline, so a participant who is there is heard; the
sweep decides only once `NEAR_S` has passed, to let that call arrive. A game running when its
participant withdraws (or is withdrawn) ends as `abandoned` at once.

A move names its step index (0 for the first move): the same step
sent twice counts once, so a retried request cannot move twice.

What the browser gets (`view`) is what the participant may see: the grid's size, where they
started and have been, the patches of those cells and of the goal under opaque tokens,
moves and time left. Never the area, the goal's cell, or the game's key.
"""

from __future__ import annotations

import base64
import secrets
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Any, Callable

from sqlalchemy import delete, select, update
from sqlalchemy.orm import Session

from app import models as m
from app.errors import ApiError, conflict
from app.services import assignment
from app.services import participants as pp
from model.env.grid import ABANDONED, N_ACTIONS, PLAYING, TIMEOUT, GameState, Grid
from app.services.studies import LoadedStudy
from model.records import GameSpec

GOAL, SEEN = "goal", "seen"
MAX_TOKEN = 64          # a game's or an image's token is 24 characters; longer ones are not looked up
# A participant heard from within this many seconds of the deadline was there when it ran out.
NEAR_S = 15.0
LEAVE_EVENTS = ("unload", "hidden")                                   # the page closed or out of view
RETURN_EVENTS = ("page_load", "reload", "visible", "focus_back", "game_shown")   # ... and back again


def spec_of(play: m.Play) -> GameSpec:
    g = play.game
    return GameSpec(g.dataset_hash, g.area_id, (g.start_row, g.start_col), (g.goal_row, g.goal_col),
                    g.max_moves, play.time_limit_s, g.split)


def state_of(play: m.Play, grid: Grid) -> GameState:
    """Replay the stored moves through the rules: the one way a game's position is known."""
    spec = spec_of(play)
    state = replay(GameState(grid, spec.start, spec.goal, spec.max_moves), play.moves, play.id)
    if play.outcome == TIMEOUT:
        state.time_out()
    elif play.outcome == ABANDONED:
        state.abandon()
    return state


def replay(state: GameState, moves, play_id: int) -> GameState:
    """Step `state` through stored moves (rows with step, action and from/to cells, ORM objects
    or Core rows), checking that the stored cells are the rules' own."""
    for mv in moves:
        before = state.position
        state.step(mv.action)
        if (before, state.position) != ((mv.from_row, mv.from_col), (mv.to_row, mv.to_col)):
            raise RuntimeError(f"play {play_id} step {mv.step}: stored cells disagree with the rules")
    return state


def _token(db: Session, play: m.Play, role: str, cell) -> str:
    """The token of `play`'s image of `cell` in `role`, made now if it has none yet."""
    for t in play.tokens:
        if (t.role, t.row, t.col) == (role, cell[0], cell[1]):
            return t.token
    t = m.PatchToken(token=secrets.token_urlsafe(18), role=role, row=cell[0], col=cell[1])
    play.tokens.append(t)
    return t.token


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


def present_at_deadline(db: Session, play: m.Play, asked_at: datetime | None = None) -> tuple[bool, str]:
    """Was the participant there when the game's clock ran out? (yes/no, and why). `asked_at`:
    the time of the participant's own request that ends the game now, if one does."""
    deadline, p = play.deadline_at, play.participant
    if p is None:
        return True, "no participant"
    lo, hi = deadline - timedelta(seconds=NEAR_S), deadline + timedelta(seconds=NEAR_S)
    events = db.execute(select(m.Event.kind, m.Event.at).where(
        m.Event.participant_id == p.id, m.Event.at >= play.started_at, m.Event.at <= hi)
        .order_by(m.Event.at, m.Event.id)).all()
    returns = [mv.server_at for mv in play.moves] + [at for kind, at in events if kind in RETURN_EVENTS]
    left = [at for kind, at in events if kind in LEAVE_EVENTS and at <= deadline]
    if left and not any(left[-1] < t <= deadline for t in returns):
        kind = next(k for k, at in reversed(events) if at == left[-1] and k in LEAVE_EVENTS)
        return False, f"page {'closed' if kind == 'unload' else 'out of view'} at the deadline"
    heard = returns + [at for kind, at in events if kind not in LEAVE_EVENTS]
    if asked_at is not None:
        heard.append(asked_at)
    # last_seen_at is written at most every TOUCH_EVERY: it may lag the last request by that much
    seen = p.last_seen_at + pp.TOUCH_EVERY
    if p.last_seen_at <= hi:
        heard.append(seen)
    if any(lo <= t <= hi for t in heard):
        return True, "heard near the deadline"
    return False, f"nothing heard within {NEAR_S:g} s of the deadline"


def expire_if_due(db: Session, play: m.Play, grid: Grid, now: datetime, by_participant: bool = True) -> bool:
    """End a running game whose deadline has passed (as timed out, or abandoned when the
    participant was not there); True if it did. `by_participant`: `now` is a request of the
    game's participant; otherwise (the sweep) the game is ended only NEAR_S after its deadline."""
    if play.status != m.STARTED or play.deadline_at is None or now < play.deadline_at:
        return False
    if not by_participant and now < play.deadline_at + timedelta(seconds=NEAR_S):
        return False
    asked = now if by_participant and now <= play.deadline_at + timedelta(seconds=NEAR_S) else None
    there, why = present_at_deadline(db, play, asked)
    state = state_of(play, grid)
    if there:
        state.time_out()
    else:
        state.abandon()
        if play.participant is not None:
            pp.log(db, play.participant, "game_abandoned", now, play=play, detail={"reason": why})
    _finish(db, play, state, now if there else play.deadline_at)
    return True


def abandon(db: Session, play: m.Play, grid: Grid, now: datetime, reason: str) -> None:
    """End a running game because its player left it (withdrew, or was withdrawn)."""
    if play.status != m.STARTED:
        return
    state = state_of(play, grid)
    state.abandon()
    if play.participant is not None:
        pp.log(db, play.participant, "game_abandoned", now, play=play, detail={"reason": reason})
    end = now if play.deadline_at is None else min(now, play.deadline_at)
    _finish(db, play, state, end)


def leave(db: Session, study: LoadedStudy | None, p: m.Participant, now: datetime, reason: str) -> None:
    """A participant leaves the study (withdraws, or is withdrawn): a running game is abandoned
    (given the study), unstarted scored games go back to the pool, practice games go if the study
    does not keep them, and none of their scored games counts towards the study's loads now."""
    for play in p.plays:
        if play.status == m.STARTED and study is not None:
            abandon(db, play, study.grid, now, reason)
        elif play.status == m.ASSIGNED and not play.practice:
            play.status = m.RELEASED
    if study is not None:
        discard_practice(db, study, p, now)
    assignment.recount(db, p.study_id, {x.game_key for x in p.plays if not x.practice})


def discard_practice(db: Session, study, p: m.Participant, now: datetime) -> int:
    """With `games.store_practice = false`: delete the participant's practice games that are not
    running (their moves, image tokens and the games; events keep no link to them). Returns how
    many; a `practice_discarded` event keeps only that number."""
    if study.definition.games.store_practice:
        return 0
    gone = [x for x in p.plays if x.practice and x.status != m.STARTED]
    if not gone:
        return 0
    ids = [x.id for x in gone]
    db.flush()
    for x in gone:
        for mv in list(x.moves):
            db.expunge(mv)
        db.expunge(x)
    quiet = {"synchronize_session": False}
    db.execute(delete(m.Move).where(m.Move.play_id.in_(ids)), execution_options=quiet)
    db.execute(delete(m.PatchToken).where(m.PatchToken.play_id.in_(ids)), execution_options=quiet)
    db.execute(update(m.Event).where(m.Event.play_id.in_(ids)).values(play_id=None), execution_options=quiet)
    db.execute(delete(m.Play).where(m.Play.id.in_(ids)), execution_options=quiet)
    db.expire(p, ["plays"])
    pp.log(db, p, "practice_discarded", now, detail={"games": len(ids)})
    return len(ids)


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
                                  f"the game ended as {'timed out' if play.outcome == TIMEOUT else play.outcome}")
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
         scored_total: int | None = None, png: Callable[[tuple[int, int]], bytes] | None = None) -> dict[str, Any]:
    """What the participant's browser may know about this game, and nothing more (`render`)."""
    running = play.status not in (m.ASSIGNED, m.RELEASED)
    return render(grid, token=play.token, practice=play.practice, status=play.status,
                  max_moves=play.game.max_moves, time_limit_s=play.time_limit_s,
                  state=state_of(play, grid) if running else None,
                  tokens=[(t.role, t.row, t.col, t.token) for t in play.tokens],
                  time_left=time_left_s(play, now) if play.status == m.STARTED else None,
                  time_used=time_used_s(play), number=scored_index, of=scored_total, png=png)


def render(grid: Grid, *, token: str, practice: bool, status: str, max_moves: int, time_limit_s: float | None,
           state: GameState | None, tokens, time_left: float | None, time_used: float | None,
           number: int | None, of: int | None, png: Callable[[tuple[int, int]], bytes] | None) -> dict[str, Any]:
    """The game view from plain values (the ORM path, `view`, and the Core move path,
    app/services/next_move.py, both end here). `tokens`: (role, row, col, token) rows.

    With `png` (a cell's patch image), the current patch also comes inline as a data URI: the
    browser shows it without a second request after every move (the most frequent request of a
    study otherwise), and keeps it for the map and the move buttons."""
    out: dict[str, Any] = {
        "game": token, "practice": practice, "status": status,
        "number": number, "of": of,
        "grid": {"rows": grid.rows, "cols": grid.cols},
        "max_moves": max_moves, "time_limit_s": time_limit_s,
    }
    if state is None:
        return out
    seen, goal = {}, None
    for role, row, col, tok in sorted(tokens, key=lambda t: t[3]):     # (the relationship's order)
        if role == SEEN:
            seen[(row, col)] = tok
        elif role == GOAL:
            goal = tok
    out.update({
        "moves_made": state.moves_made, "moves_left": state.moves_left,
        "time_left_ms": None if time_left is None else int(time_left * 1000),
        "position": list(state.position), "start": list(state.path[0]),
        "on_area": grid.inside(state.position),
        "path": [list(c) for c in state.path],
        "current_image": image_url(seen[state.position]),
        "current_image_data": None if png is None else data_uri(png(state.position)),
        "goal_image": image_url(goal),
        "seen": [{"cell": list(c), "image": image_url(t)} for c, t in seen.items()],
        "outcome": None if state.outcome == PLAYING else state.outcome,
    })
    if status == m.DONE:
        out["time_used_s"] = round(time_used, 1)
    return out


def data_uri(png: bytes) -> str:
    return "data:image/png;base64," + base64.b64encode(png).decode("ascii")


def time_used_s(play: m.Play) -> float | None:
    """A human game's time on the clock: start to end, at most the time limit. The one
    definition the game view, the statistics and the exports use."""
    return clock_used_s(play.started_at, play.ended_at, play.time_limit_s)


def clock_used_s(started_at: datetime | None, ended_at: datetime | None, time_limit_s: float | None) -> float | None:
    if started_at is None or ended_at is None:
        return None
    used = (ended_at - started_at).total_seconds()
    return min(used, time_limit_s) if time_limit_s else used


def image_url(token: str) -> str:
    return f"/api/img/{token}"


def withdraw(db: Session, p: m.Participant, now: datetime, study: LoadedStudy | None = None) -> None:
    """The participant leaves: a game they are playing ends as abandoned (given the study), their
    unstarted scored games go back to the pool."""
    if p.state in (m.WITHDRAWN, m.FINISHED):
        return
    p.state = m.WITHDRAWN           # first: the abandoned game must not finish the participant
    pp.log(db, p, "withdrew", now)
    leave(db, study, p, now, "withdrew")
