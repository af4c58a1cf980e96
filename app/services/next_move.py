"""A study's common requests in SQL Core: a game's next move, in time, by its own participant (a
study's most frequent request), its start, and the session view between games.

The move. Through the ORM (games.move) it loads a play, its game, moves,
image tokens, the participant and all their plays as objects and flushes them back: most of a
move's server time. Here the same move is one joined read of the play, one of its moves and
tokens, one of the participant's plays, and at most five writes (the move, a new image token, the
play, the participant's last-seen time, a finish), with the same rules (`GameState`) and the
same answer (`games.render`).

A play's moves and image tokens change only with its move count (both are appended by the move
that raises it, under the play's lock), so this process keeps them for the plays it has moved
lately (`Recent`), keyed by the play's token and move count: the next move of the same game
reads them from there instead of two more queries, whenever the count read under the lock
still matches. Another worker's move raises the count, so a stale entry never matches.

Only the ordinary case comes here; anything else - no or someone else's cookie, a repeated or
wrong step, a game not running, a deadline passed, a participant back after a timeout - returns
None before writing anything, and the caller plays the move through games.move, which owns
every such rule. tests/app/test_web_move_paths.py plays random games both ways and compares the
answers and the stored rows.

The start (`try_start`) is the same idea for `POST /games/{token}/start` in the ordinary case:
the participant's next game, not started, no other game running, the participant active. One
joined read of the play and its participant, one of the participant's plays, and the writes of
games.start (the clock, the goal's and the start's image tokens, the `game_started` event, the
last-seen time). The same test plays every start both ways.

The session view between games (`try_session`, `GET /api/s/{id}/session` when no game is
running: what the page asks after each game) reads the participant and their plays with their
games in two queries and writes at most the last-seen time; with a game running it leaves the
view to progress.session_view, which may have to end that game first.
"""

from __future__ import annotations

import secrets
import threading
from collections import OrderedDict, namedtuple
from datetime import datetime, timedelta
from functools import partial
from typing import Any, Callable, Mapping

from sqlalchemy import bindparam, insert, select, update
from sqlalchemy.orm import Session

from app import models as m
from app.services import games, progress
from app.services import participants as pp
from app.services.studies import LoadedStudy
from model.env.grid import N_ACTIONS, GameState

PLAYS, GAMES, PEOPLE = m.Play.__table__, m.Game.__table__, m.Participant.__table__
MOVES, TOKENS, EVENTS = m.Move.__table__, m.PatchToken.__table__, m.Event.__table__
P, G, U, MV, TK = PLAYS.c, GAMES.c, PEOPLE.c, MOVES.c, TOKENS.c

# Built once, with bound parameters: building a statement per call (and its cache key) cost more
# than running it. Executed on the session's connection, past the ORM's execute machinery.
_PLAY = (select(P.id, P.token, P.study_id, P.participant_id, P.practice, P.status, P.n_moves, P.time_limit_s,
                P.started_at, P.deadline_at, G.area_id, G.start_row, G.start_col, G.goal_row, G.goal_col,
                G.max_moves, U.state, U.cookie_hash, U.last_seen_at)
         .select_from(PLAYS.join(GAMES, G.key == P.game_key).join(PEOPLE, U.id == P.participant_id))
         .where(P.token == bindparam("token"))
         .with_for_update(of=PLAYS, key_share=True))   # PostgreSQL: one move of a game at a time
# (NO KEY UPDATE: it excludes another move or start of the play, not an insert naming the play)
_MOVES = (select(MV.step, MV.action, MV.from_row, MV.from_col, MV.to_row, MV.to_col)
          .where(MV.play_id == bindparam("play")).order_by(MV.step))
_TOKENS = select(TK.role, TK.row, TK.col, TK.token).where(TK.play_id == bindparam("play"))
_PLAYS = (select(P.id, P.practice, P.status, P.ordinal).where(P.participant_id == bindparam("person"))
          .order_by(P.id))                    # (Participant.plays's order)
_TO_START = (select(P.id, P.token, P.study_id, P.participant_id, P.practice, P.status, P.time_limit_s,
                    G.area_id, G.start_row, G.start_col, G.goal_row, G.goal_col, G.max_moves,
                    U.state, U.cookie_hash, U.last_seen_at)
             .select_from(PLAYS.join(GAMES, G.key == P.game_key).join(PEOPLE, U.id == P.participant_id))
             .where(P.token == bindparam("token"))
             .with_for_update(of=PLAYS, key_share=True))
_PERSON = select(U.id, U.state, U.last_seen_at).where(U.cookie_hash == bindparam("hash"),
                                                    U.study_id == bindparam("study"))
_PLAYS_GAMES = (select(P.id, P.token, P.practice, P.status, P.ordinal, P.time_limit_s, G.max_moves)
                .select_from(PLAYS.join(GAMES, G.key == P.game_key))
                .where(P.participant_id == bindparam("person")).order_by(P.id))
_ADD_MOVE, _ADD_TOKEN, _ADD_EVENT = insert(MOVES), insert(TOKENS), insert(EVENTS)
# (SET columns come from the parameters' names; the b_ names are the WHERE's)
_SET_PLAY = update(PLAYS).where(P.id == bindparam("b_play"))
_SET_PERSON = update(PEOPLE).where(U.id == bindparam("b_person"))


# A game view still to be made (games.render with its values bound): the caller renders it after
# the commit, outside the write lock that every other write waits for. It needs no database, and
# the patch image it inlines (cut and PNG-encoded on a cache miss) cost as much as the statements.
View = Callable[[], dict[str, Any]]

StoredMove = namedtuple("StoredMove", "step action from_row from_col to_row to_col")   # (as _MOVES's rows)


class Recent:
    """The moves and tokens of the plays this process moved lately, as they were after their
    n-th move (bounded; the least recently used go first). Filled only once a move's
    transaction has committed, so it never holds a move the database does not."""

    def __init__(self, size: int = 20_000):
        self.size = size
        self._by_token: OrderedDict[str, tuple[int, tuple, tuple]] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, token: str, n_moves: int) -> tuple[tuple, tuple] | None:
        with self._lock:
            hit = self._by_token.get(token)
            if hit is None or hit[0] != n_moves:
                return None
            self._by_token.move_to_end(token)
            return hit[1], hit[2]

    def put(self, token: str, n_moves: int, moves: tuple, tokens: tuple) -> None:
        with self._lock:
            self._by_token[token] = (n_moves, moves, tokens)
            self._by_token.move_to_end(token)
            while len(self._by_token) > self.size:
                self._by_token.popitem(last=False)

    def clear(self) -> None:
        with self._lock:
            self._by_token.clear()


RECENT = Recent()


def try_move(db: Session, study_of: Mapping[str, LoadedStudy], token: str, cookies: Mapping[str, str],
             step: int, action: int, reaction_ms: float | None, now: datetime) -> tuple[View, tuple] | None:
    """Play the move and return its game view (to render once committed) and what to
    `RECENT.put` then, or None (nothing written) if it is not the ordinary case."""
    if not 0 <= action < N_ACTIONS:
        return None
    conn = db.connection()
    g = conn.execute(_PLAY, {"token": token}).first()
    if g is None or g.study_id not in study_of or g.status != m.STARTED or g.state == m.TIMED_OUT:
        return None
    if g.deadline_at is not None and now >= g.deadline_at:
        return None
    if not pp.holds(cookies, g.study_id, g.cookie_hash):
        return None
    s = study_of[g.study_id]
    known = RECENT.get(g.token, g.n_moves)
    if known is not None:
        moves, tokens = known
    else:
        moves = tuple(conn.execute(_MOVES, {"play": g.id}))
        tokens = tuple(tuple(t) for t in conn.execute(_TOKENS, {"play": g.id}))
    if step != len(moves):
        return None

    state = games.replay(GameState(s.grid, (g.start_row, g.start_col), (g.goal_row, g.goal_col), g.max_moves),
                         moves, g.id)
    before = state.position
    state.step(action)

    time_left = None if g.deadline_at is None else max(0.0, (g.deadline_at - now).total_seconds())
    conn.execute(_ADD_MOVE, {
        "play_id": g.id, "step": step, "action": action, "from_row": before[0], "from_col": before[1],
        "to_row": state.position[0], "to_col": state.position[1], "outcome": state.outcome, "server_at": now,
        "reaction_ms": reaction_ms, "time_left_s": time_left, "probs": None, "think_ms": None})
    if not any(t[0] == games.SEEN and (t[1], t[2]) == state.position for t in tokens):
        t = (games.SEEN, state.position[0], state.position[1], secrets.token_urlsafe(18))
        conn.execute(_ADD_TOKEN, {"play_id": g.id, "role": t[0], "row": t[1], "col": t[2], "token": t[3]})
        tokens = (*tokens, t)
    moves = (*moves, StoredMove(step, action, *before, *state.position))
    changes: dict[str, Any] = {"n_moves": state.moves_made}
    if state.done:
        changes.update(status=m.DONE, outcome=state.outcome, ended_at=now,
                       final_row=state.position[0], final_col=state.position[1])
    conn.execute(_SET_PLAY, {"b_play": g.id, **changes})
    if now - g.last_seen_at >= pp.TOUCH_EVERY:           # (presence.touch, for a participant not timed out)
        conn.execute(_SET_PERSON, {"b_person": g.participant_id, "last_seen_at": now})

    number = of = None
    if not g.practice or (state.done and g.state == m.PLAYING):
        plays = conn.execute(_PLAYS, {"person": g.participant_id}).all()   # (after the update)
        scored = pp.scored_of(plays)
        if not g.practice:
            number, of = [x.id for x in scored].index(g.id) + 1, len(scored)
        if state.done and g.state == m.PLAYING and scored and all(x.status == m.DONE for x in scored):
            # (pp.after_play: the last scored game finishes the participant)
            conn.execute(_SET_PERSON, {"b_person": g.participant_id, "state": m.FINISHED, "finished_at": now})
            conn.execute(_ADD_EVENT, {"study_id": g.study_id, "participant_id": g.participant_id, "play_id": None,
                                      "kind": "finished", "at": now, "client_ms": None, "detail": None})

    view = partial(
        games.render, s.grid, token=g.token, practice=g.practice, status=changes.get("status", g.status),
        max_moves=g.max_moves, time_limit_s=g.time_limit_s, state=state, tokens=tokens,
        time_left=None if state.done else time_left,
        time_used=games.clock_used_s(g.started_at, now, g.time_limit_s) if state.done else None,
        number=number, of=of, png=lambda cell: s.images.png(g.area_id, cell))
    return view, (g.token, state.moves_made, moves, tokens)


def try_start(db: Session, study_of: Mapping[str, LoadedStudy], token: str, cookies: Mapping[str, str],
              now: datetime) -> View | None:
    """Start the game and return its view (to render once committed), or None (nothing written)
    if it is not the ordinary case: that is games.start's, through game_api.start, with every
    rule and refusal."""
    if len(token) > games.MAX_TOKEN:
        return None
    conn = db.connection()
    g = conn.execute(_TO_START, {"token": token}).first()
    if g is None or g.study_id not in study_of or g.status != m.ASSIGNED or g.state not in pp.ACTIVE:
        return None       # (a participant back after a timeout is restored by presence.touch)
    if not pp.holds(cookies, g.study_id, g.cookie_hash):
        return None
    plays = conn.execute(_PLAYS, {"person": g.participant_id}).all()
    if any(x.status == m.STARTED for x in plays):
        return None       # another game running (perhaps past its deadline): progress.current's case
    nxt = _next_game(plays, g.state)
    if nxt is None or nxt.id != g.id:
        return None
    s = study_of[g.study_id]

    deadline = None if g.time_limit_s is None else now + timedelta(seconds=g.time_limit_s)
    conn.execute(_SET_PLAY, {"b_play": g.id, "status": m.STARTED, "started_at": now, "deadline_at": deadline})
    # an assigned play has no image tokens yet: games.start makes them, and a play never goes back
    tokens = ((games.GOAL, g.goal_row, g.goal_col, secrets.token_urlsafe(18)),
              (games.SEEN, g.start_row, g.start_col, secrets.token_urlsafe(18)))
    conn.execute(_ADD_TOKEN, [{"play_id": g.id, "role": t[0], "row": t[1], "col": t[2], "token": t[3]}
                              for t in tokens])
    conn.execute(_ADD_EVENT, {"study_id": g.study_id, "participant_id": g.participant_id, "play_id": g.id,
                              "kind": "game_started", "at": now, "client_ms": None, "detail": None})
    if now - g.last_seen_at >= pp.TOUCH_EVERY:           # (presence.touch)
        conn.execute(_SET_PERSON, {"b_person": g.participant_id, "last_seen_at": now})

    number = of = None
    if not g.practice:
        scored = pp.scored_of(plays)
        number, of = [x.id for x in scored].index(g.id) + 1, len(scored)
    state = GameState(s.grid, (g.start_row, g.start_col), (g.goal_row, g.goal_col), g.max_moves)
    return partial(
        games.render, s.grid, token=g.token, practice=g.practice, status=m.STARTED, max_moves=g.max_moves,
        time_limit_s=g.time_limit_s, state=state, tokens=tokens,
        time_left=None if deadline is None else (deadline - now).total_seconds(), time_used=None,
        number=number, of=of, png=lambda cell: s.images.png(g.area_id, cell))


def _next_game(plays, state: str):
    """progress.current when no game is running: the next scored game by ordinal once the scored
    games have begun, else the first practice game (rows in Participant.plays's order)."""
    if state not in pp.ACTIVE:
        return None
    if state == m.PLAYING:
        return min((x for x in plays if x.status == m.ASSIGNED and not x.practice), key=lambda x: x.ordinal,
                   default=None)
    return next((x for x in plays if x.status == m.ASSIGNED and x.practice), None)


def try_session(db: Session, study: LoadedStudy, cookies: Mapping[str, str], now: datetime) -> dict[str, Any] | None:
    """progress.session_view while no game of the participant is running, or None (nothing
    written): no or an unknown cookie, a game running, a participant back after a timeout."""
    secret = pp.secret_in(cookies, study.id)
    if secret is None:
        return None
    conn = db.connection()
    p = conn.execute(_PERSON, {"hash": pp.hash_secret(secret), "study": study.id}).first()
    if p is None or p.state == m.TIMED_OUT:
        return None
    plays = conn.execute(_PLAYS_GAMES, {"person": p.id}).all()
    if any(x.status == m.STARTED for x in plays):
        return None
    if now - p.last_seen_at >= pp.TOUCH_EVERY:           # (presence.touch)
        conn.execute(_SET_PERSON, {"b_person": p.id, "last_seen_at": now})
    scored = pp.scored_of(plays)
    nxt = _next_game(plays, p.state)
    current = None
    if nxt is not None:                 # (games.view of a game not started: no position, no images)
        number, of = (None, None) if nxt.practice else ([x.id for x in scored].index(nxt.id) + 1, len(scored))
        current = games.render(study.grid, token=nxt.token, practice=nxt.practice, status=nxt.status,
                               max_moves=nxt.max_moves, time_limit_s=nxt.time_limit_s, state=None, tokens=(),
                               time_left=None, time_used=None, number=number, of=of, png=None)
    return {
        "state": p.state, "phase": progress.PHASE[p.state],
        "practice_played": sum(1 for x in plays if x.practice and x.status == m.DONE),
        "scored_total": len(scored) if scored else study.n_scored,
        "scored_done": sum(1 for x in scored if x.status == m.DONE),
        "current": current,
    }
