"""A study's common requests in SQL Core: a game's next move, in time, by its own participant (a
study's most frequent request), its start, and the session view between games.

The move. Through the ORM (games.move) it loads a play, its game, moves,
image tokens, the participant and all their plays as objects and flushes them back: most of a
move's server time. Here the same move is one joined read of the play, one of its moves and
tokens, one of the participant's plays, and at most five writes (the move, a new image token, the
play, the participant's last-seen time, a finish), with the same rules (`GameState`) and the
same answer (`games.render`).

A play's moves and image tokens change only with its move count (both are appended by the move
that raises it), so this process keeps them for the plays it has started or moved lately
(`Recent`), keyed by the play's token and move count: the next move of the same game reads them
from there instead of two more queries, whenever the count read with the play still matches.
Another worker's move raises the count, so a stale entry never matches.

On PostgreSQL a move that does not end its game goes further (`try_move_at_once`): the play is
read without a lock, the move worked out the same way (`plan`), and all its writes are one
statement, its own transaction, that writes only if the play's move count is still the one read
(compare and set) and the participant is still as read (state and cookie): two round trips
instead of the locked transaction's six or seven. The memo keeps the play's row too, as this
process last moved or started it, so the next move of the game skips the read: one round trip,
the statement itself checking what could have changed since. A move of the same game made in
between (a second tab, another worker), or a participant changed meanwhile, leaves it
unwritten, and the locked path then answers. A move that ends its game, and may finish the
participant, always takes the locked transaction (`try_move`).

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
from functools import cache, partial
from typing import Any, Callable, Mapping, NamedTuple

from sqlalchemy import bindparam, cast, func, insert, select, update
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
_PEEK = (select(P.id, P.token, P.study_id, P.participant_id, P.practice, P.status, P.n_moves, P.time_limit_s,
                P.started_at, P.deadline_at, G.area_id, G.start_row, G.start_col, G.goal_row, G.goal_col,
                G.max_moves, U.state, U.cookie_hash, U.last_seen_at)
         .select_from(PLAYS.join(GAMES, G.key == P.game_key).join(PEOPLE, U.id == P.participant_id))
         .where(P.token == bindparam("token")))
Peek = namedtuple("Peek", _PEEK.selected_columns.keys())      # a play as _PEEK reads it, for the memo
_PLAY = _PEEK.with_for_update(of=PLAYS, key_share=True)   # PostgreSQL: one move of a game at a time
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
    """The moves, tokens and place in the study (number, of) of the plays this process moved or
    started lately, as they were after their n-th move, and the play's row then (a `Peek`, for a
    game still running; bounded, the least recently used go first). Filled only once a
    transaction has committed, so it never holds a move the database does not."""

    def __init__(self, size: int = 20_000):
        self.size = size
        self._by_token: OrderedDict[str, tuple[int, tuple, tuple, tuple, Peek | None]] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, token: str, n_moves: int) -> tuple[tuple, tuple, tuple] | None:
        with self._lock:
            hit = self._by_token.get(token)
            if hit is None or hit[0] != n_moves:
                return None
            self._by_token.move_to_end(token)
            return hit[1], hit[2], hit[3]

    def latest(self, token: str) -> tuple[Peek, tuple, tuple, tuple] | None:
        """The play as this process last left it, with its history: what it would read now
        unless another request has changed the play or its participant since (the caller's
        statement checks)."""
        with self._lock:
            hit = self._by_token.get(token)
            if hit is None or hit[4] is None:
                return None
            self._by_token.move_to_end(token)
            return hit[4], hit[1], hit[2], hit[3]

    def put(self, token: str, n_moves: int, moves: tuple, tokens: tuple, place: tuple,
            play: Peek | None = None) -> None:
        with self._lock:
            self._by_token[token] = (n_moves, moves, tokens, place, play)
            self._by_token.move_to_end(token)
            while len(self._by_token) > self.size:
                self._by_token.popitem(last=False)

    def forget(self, token: str) -> None:
        with self._lock:
            self._by_token.pop(token, None)

    def clear(self) -> None:
        with self._lock:
            self._by_token.clear()


RECENT = Recent()


class Planned(NamedTuple):
    """An ordinary move worked out from its play's row (`_PEEK`'s columns), before any write."""
    g: Any
    study: LoadedStudy
    action: int
    state: GameState            # after the move
    before: tuple[int, int]
    moves: tuple                # the stored moves, with this one
    tokens: tuple               # the image tokens, with the new one
    new_token: tuple | None     # (role, row, col, token) to insert, if the cell was not seen before
    place: tuple | None         # (number, of) from the memo; None: not known without a query
    time_left: float | None

    def move_row(self, reaction_ms: float | None, now: datetime) -> dict[str, Any]:
        (fr, fc), (tr, tc) = self.before, self.state.position
        return {"step": len(self.moves) - 1, "action": self.action, "from_row": fr, "from_col": fc,
                "to_row": tr, "to_col": tc, "outcome": self.state.outcome, "server_at": now,
                "reaction_ms": reaction_ms, "time_left_s": self.time_left, "probs": None, "think_ms": None}

    def view(self, status: str, place: tuple, now: datetime) -> View:
        g, s, state = self.g, self.study, self.state
        return partial(
            games.render, s.grid, token=g.token, practice=g.practice, status=status, max_moves=g.max_moves,
            time_limit_s=g.time_limit_s, state=state, tokens=self.tokens,
            time_left=None if state.done else self.time_left,
            time_used=games.clock_used_s(g.started_at, now, g.time_limit_s) if state.done else None,
            number=place[0], of=place[1], png=lambda cell: s.images.png(g.area_id, cell))

    def memo(self, place: tuple) -> tuple:
        """What `RECENT.put` takes once the move is committed (the play's row after it, while
        the game runs on)."""
        play = None if self.state.done else Peek(*self.g)._replace(n_moves=self.state.moves_made)
        return self.g.token, self.state.moves_made, self.moves, self.tokens, place, play


def plan(conn, study_of: Mapping[str, LoadedStudy], g, cookies: Mapping[str, str], step: int, action: int,
         now: datetime, known: tuple | None = None) -> Planned | None:
    """The move `step`, `action` of the play row `g`, if it is the ordinary case (else None).
    `known`: the play's history (moves, tokens, place) as the memo has it with `g`."""
    if not 0 <= action < N_ACTIONS:
        return None
    if g is None or g.study_id not in study_of or g.status != m.STARTED or g.state == m.TIMED_OUT:
        return None
    if g.deadline_at is not None and now >= g.deadline_at:
        return None
    if not pp.holds(cookies, g.study_id, g.cookie_hash):
        return None
    s = study_of[g.study_id]
    if known is None:
        known = RECENT.get(g.token, g.n_moves)
    if known is not None:
        moves, tokens, place = known
    else:
        moves = tuple(conn.execute(_MOVES, {"play": g.id}))
        tokens = tuple(tuple(t) for t in conn.execute(_TOKENS, {"play": g.id}))
        place = None
    if step != len(moves):
        return None
    state = games.replay(GameState(s.grid, (g.start_row, g.start_col), (g.goal_row, g.goal_col), g.max_moves),
                         moves, g.id)
    before = state.position
    state.step(action)
    new_token = None
    if not any(t[0] == games.SEEN and (t[1], t[2]) == state.position for t in tokens):
        new_token = (games.SEEN, state.position[0], state.position[1], secrets.token_urlsafe(18))
        tokens = (*tokens, new_token)
    moves = (*moves, StoredMove(step, action, *before, *state.position))
    time_left = None if g.deadline_at is None else max(0.0, (g.deadline_at - now).total_seconds())
    return Planned(g, s, action, state, before, moves, tokens, new_token, place, time_left)


def _place(plays, play_id: int) -> tuple:
    """(number, of) of a scored play among the participant's scored plays."""
    scored = pp.scored_of(plays)
    return [x.id for x in scored].index(play_id) + 1, len(scored)


def try_move(db: Session, study_of: Mapping[str, LoadedStudy], token: str, cookies: Mapping[str, str],
             step: int, action: int, reaction_ms: float | None, now: datetime) -> tuple[View, tuple] | None:
    """Play the move in the caller's write transaction, the play's row locked; return its game
    view (to render once committed) and what to `RECENT.put` then, or None (nothing written) if
    it is not the ordinary case."""
    if not 0 <= action < N_ACTIONS:
        return None
    conn = db.connection()
    p = plan(conn, study_of, conn.execute(_PLAY, {"token": token}).first(), cookies, step, action, now)
    if p is None:
        return None
    g, state = p.g, p.state
    conn.execute(_ADD_MOVE, {"play_id": g.id, **p.move_row(reaction_ms, now)})
    if p.new_token is not None:
        role, row, col, tok = p.new_token
        conn.execute(_ADD_TOKEN, {"play_id": g.id, "role": role, "row": row, "col": col, "token": tok})
    changes: dict[str, Any] = {"n_moves": state.moves_made}
    if state.done:
        changes.update(status=m.DONE, outcome=state.outcome, ended_at=now,
                       final_row=state.position[0], final_col=state.position[1])
    conn.execute(_SET_PLAY, {"b_play": g.id, **changes})
    if now - g.last_seen_at >= pp.TOUCH_EVERY:           # (presence.touch, for a participant not timed out)
        conn.execute(_SET_PERSON, {"b_person": g.participant_id, "last_seen_at": now})

    place = (None, None) if g.practice else p.place
    if (not g.practice and place is None) or (state.done and g.state == m.PLAYING):
        plays = conn.execute(_PLAYS, {"person": g.participant_id}).all()   # (after the update)
        scored = pp.scored_of(plays)
        if not g.practice:
            place = _place(plays, g.id)
        if state.done and g.state == m.PLAYING and scored and all(x.status == m.DONE for x in scored):
            # (pp.after_play: the last scored game finishes the participant)
            conn.execute(_SET_PERSON, {"b_person": g.participant_id, "state": m.FINISHED, "finished_at": now})
            conn.execute(_ADD_EVENT, {"study_id": g.study_id, "participant_id": g.participant_id, "play_id": None,
                                      "kind": "finished", "at": now, "client_ms": None, "detail": None})
    return p.view(changes.get("status", g.status), place, now), p.memo(place)


# PostgreSQL, a move that does not end its game: all its writes in one statement, run in a
# transaction of its own, and done only if the play's move count is still the one it was worked
# out from and its participant's state and cookie are still the ones read (compare and set; the
# UPDATE's RETURNING row is what the inserts select FROM). The last-seen time is touched by the
# statement's own test of the stored value (presence.touch's rule), so a play read from the memo
# touches exactly as one read now would. The parameters are prefixed: an UPDATE adds any
# parameter named as one of its table's columns (a play's `token`, `outcome`) to its SET clause.
def _typed(col, prefix: str) -> Any:
    return cast(bindparam(prefix + col.name, type_=col.type), col.type)


_MOVE_FIELDS = (MV.step, MV.action, MV.from_row, MV.from_col, MV.to_row, MV.to_col, MV.outcome, MV.server_at,
                MV.reaction_ms, MV.time_left_s, MV.probs, MV.think_ms)
_TOKEN_FIELDS = (TK.role, TK.row, TK.col, TK.token)


@cache
def _played(new_token: bool):
    """The statement (built once per kind): the count of plays moved on, 1 or 0 (then nothing
    was written: another request moved or ended the game, or changed its participant, since the
    play was read)."""
    as_read = (select(U.id).where(U.id == bindparam("b_person"), U.state == bindparam("b_state"),
                                  U.cookie_hash == bindparam("b_hash")).exists())
    played = (update(PLAYS).where(P.id == bindparam("b_play"), P.n_moves == bindparam("b_n"), P.status == m.STARTED,
                                  as_read)
              .values(n_moves=bindparam("v_n_moves")).returning(P.id).cte("played"))
    parts = [insert(MOVES).from_select([MV.play_id, *_MOVE_FIELDS], select(played.c.id, *(_typed(c, "m_") for c in _MOVE_FIELDS)))
             .cte("moved")]
    if new_token:
        parts.append(insert(TOKENS).from_select([TK.play_id, *_TOKEN_FIELDS],
                                                select(played.c.id, *(_typed(c, "t_") for c in _TOKEN_FIELDS))).cte("shown"))
    parts.append(update(PEOPLE).where(U.id == bindparam("b_person"),
                                      U.last_seen_at <= bindparam("b_seen_before", type_=U.last_seen_at.type),
                                      select(played.c.id).exists())
                 .values(last_seen_at=bindparam("v_seen_at", type_=U.last_seen_at.type)).cte("touched"))
    stmt = select(func.count()).select_from(played)
    for part in parts:
        stmt = stmt.add_cte(part)
    return stmt


def try_move_at_once(database, study_of: Mapping[str, LoadedStudy], token: str, cookies: Mapping[str, str],
                     step: int, action: int, reaction_ms: float | None, now: datetime) -> tuple[View, tuple] | None:
    """PostgreSQL: the ordinary move that does not end its game, without a transaction around
    it: the play as the memo has it from this process's last move or start of the game, else read
    as it is (no lock); the move worked out as `try_move` does; every write in one statement that
    is carried out only if the play still has the move count read and its participant the state
    and cookie (so a move of the same game made meanwhile, by a second tab or another worker,
    leaves nothing written). One or two round trips where the locked transaction takes six or
    seven (its BEGIN, the locked read, three or four writes, the COMMIT): a move's statements
    were most of its server time there. Returns as `try_move`, or None with nothing written: the
    caller then plays the move in a write transaction (try_move, or games.move for every other
    case)."""
    if not 0 <= action < N_ACTIONS:
        return None
    with database.autocommit() as conn:
        p, memo = None, RECENT.latest(token)
        if memo is not None:
            p = plan(conn, study_of, memo[0], cookies, step, action, now, known=memo[1:])
        if p is None:          # not in the memo, or the memo's play is not this move's: read it
            p = plan(conn, study_of, conn.execute(_PEEK, {"token": token}).first(), cookies, step, action, now)
        if p is None or p.state.done:
            return None
        g = p.g
        place = p.place if p.place is not None else (
            (None, None) if g.practice else _place(conn.execute(_PLAYS, {"person": g.participant_id}).all(), g.id))
        params = {"b_play": g.id, "b_n": g.n_moves, "v_n_moves": p.state.moves_made,
                  "b_person": g.participant_id, "b_state": g.state, "b_hash": g.cookie_hash,
                  "b_seen_before": now - pp.TOUCH_EVERY, "v_seen_at": now,        # (presence.touch)
                  **{"m_" + k: v for k, v in p.move_row(reaction_ms, now).items()}}
        if p.new_token is not None:
            params.update(zip(("t_role", "t_row", "t_col", "t_token"), p.new_token))
        if conn.execute(_played(p.new_token is not None), params).scalar_one() != 1:
            RECENT.forget(token)
            return None
    return p.view(m.STARTED, place, now), p.memo(place)


def try_start(db: Session, study_of: Mapping[str, LoadedStudy], token: str, cookies: Mapping[str, str],
              now: datetime) -> tuple[View, tuple] | None:
    """Start the game and return its view (to render once committed) and what to `RECENT.put`
    then (so that the game's first move needs no read of its history), or None (nothing
    written) if it is not the ordinary case: that is games.start's, through game_api.start, with
    every rule and refusal."""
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

    place = (None, None) if g.practice else _place(plays, g.id)
    state = GameState(s.grid, (g.start_row, g.start_col), (g.goal_row, g.goal_col), g.max_moves)
    view = partial(
        games.render, s.grid, token=g.token, practice=g.practice, status=m.STARTED, max_moves=g.max_moves,
        time_limit_s=g.time_limit_s, state=state, tokens=tokens,
        time_left=None if deadline is None else (deadline - now).total_seconds(), time_used=None,
        number=place[0], of=place[1], png=lambda cell: s.images.png(g.area_id, cell))
    played = Peek(id=g.id, token=g.token, study_id=g.study_id, participant_id=g.participant_id, practice=g.practice,
                  status=m.STARTED, n_moves=0, time_limit_s=g.time_limit_s, started_at=now, deadline_at=deadline,
                  area_id=g.area_id, start_row=g.start_row, start_col=g.start_col, goal_row=g.goal_row,
                  goal_col=g.goal_col, max_moves=g.max_moves, state=g.state, cookie_hash=g.cookie_hash,
                  last_seen_at=now if now - g.last_seen_at >= pp.TOUCH_EVERY else g.last_seen_at)
    return view, (g.token, 0, (), tokens, place, played)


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
