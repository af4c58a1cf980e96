"""The participant's game API as use cases: each function is one transaction, opened and ended
inside the call (app/db.py, `Database`), so the routes only parse and hand on.

Who is asking comes from the study's cookie (`cookies`: the request's cookies): a game token
answers only to the browser of the participant it belongs to.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any, Mapping

from sqlalchemy import select
from sqlalchemy.orm import Session, joinedload, selectinload

from app import models as m
from app.db import Database
from app.errors import ApiError, not_found
from app.services import assignment, games, next_move, progress
from app.services import participants as pp
from app.services import presence
from app.services.studies import LoadedStudy


def participant(db: Session, s: LoadedStudy, cookies: Mapping[str, str]) -> m.Participant:
    p = pp.by_cookie(db, s.id, cookies)
    if p is None:
        raise ApiError(401, "no_session", f"no participant session for study {s.id!r} in this browser; "
                                          f"open the study link again")
    return p


def seen(db: Session, s: LoadedStudy, cookies: Mapping[str, str], now: datetime) -> m.Participant:
    """The participant of this browser, marked as seen now."""
    p = participant(db, s, cookies)
    presence.touch(db, s, p, now)
    return p


def own_play(db: Session, studies: Mapping[str, LoadedStudy], token: str,
             cookies: Mapping[str, str]) -> tuple[m.Play, LoadedStudy, m.Participant]:
    """The game named by `token`, if it belongs to the participant of this browser."""
    # the game and its moves come with the play: a move needs both (one query each, not lazy loads).
    # FOR NO KEY UPDATE: on PostgreSQL two tabs' moves on one game run one after the other
    # (SQLite's write transactions already do); inserts naming the play do not wait (assignment.py).
    play = db.scalar(select(m.Play).where(m.Play.token == token).with_for_update(of=m.Play, key_share=True)
                     .options(joinedload(m.Play.game, innerjoin=True), selectinload(m.Play.moves),
                              selectinload(m.Play.tokens))) \
        if len(token) <= games.MAX_TOKEN else None
    if play is None or play.study_id not in studies:
        raise not_found("no such game")
    s = studies[play.study_id]
    p = pp.by_cookie(db, s.id, cookies)
    if p is None:
        raise ApiError(401, "no_session", "no participant session in this browser; open the study link again")
    if play.participant_id != p.id:
        raise ApiError(403, "not_your_game", "this game belongs to another participant")
    return play, s, p


# -- the participant's session ----------------------------------------------------------------------

def session_view(database: Database, s: LoadedStudy, cookies, now: datetime) -> dict[str, Any]:
    """Between games in SQL Core (next_move.try_session), with a game running through the ORM."""
    with database.write() as db:
        fast = next_move.try_session(db, s, cookies, now)
        if fast is not None:
            return fast
        p = seen(db, s, cookies, now)
        return progress.session_view(db, s, p, now)


def new_practice(database: Database, s: LoadedStudy, cookies, now: datetime) -> dict[str, Any]:
    with database.write() as db:
        p = seen(db, s, cookies, now)
        play = progress.begin_practice(db, s, p, now)
        return progress.game_view(db, s, p, play, now)


def begin_scored(database: Database, s: LoadedStudy, cookies, now: datetime) -> dict[str, Any]:
    """Begin the scored games: the assignment (which takes the study's lock last, for as short
    as it can: assignment.py) committed first, the session view read after, outside the lock."""
    with database.write() as db:
        p = seen(db, s, cookies, now)
        progress.begin_scored(db, s, p, now)
    with database.read() as db:
        view = next_move.try_session(db, s, cookies, now)   # (writes nothing: the participant was just seen)
    if view is not None:
        return view
    with database.write() as db:        # (not the ordinary case: the ORM's view, which may write)
        return progress.session_view(db, s, seen(db, s, cookies, now), now)


def page_event(database: Database, s: LoadedStudy, cookies, kind: str, game: str | None,
               client_ms: float | None, detail: dict | None, now: datetime) -> None:
    with database.write() as db:
        p = seen(db, s, cookies, now)
        play = None
        if game is not None:
            play = db.scalar(select(m.Play).where(m.Play.token == game))
            if play is None or play.participant_id != p.id:
                raise not_found("no such game for this participant")
        if kind == "device":
            pp.record_device(db, s, p, detail, now)
            return
        pp.log(db, p, kind, now, play=play, client_ms=client_ms, detail=detail)


def ping(database: Database, s: LoadedStudy, cookies, now: datetime) -> None:
    with database.write() as db:
        presence.touch(db, s, participant(db, s, cookies), now, force=True)


# -- one game -------------------------------------------------------------------------------------

def game_state(database: Database, studies, token: str, cookies, now: datetime) -> dict[str, Any]:
    """The game as the browser may see it (ending it first if its deadline has passed)."""
    with database.write() as db:
        play, s, p = own_play(db, studies, token, cookies)
        presence.touch(db, s, p, now)
        games.expire_if_due(db, play, s.grid, now)
        return progress.game_view(db, s, p, play, now)


def start(database: Database, studies, token: str, cookies, now: datetime) -> dict[str, Any]:
    """Start the clock. The ordinary start is played in SQL Core (next_move.try_start), every
    other case here through the ORM."""
    with database.write() as db:
        fast = next_move.try_start(db, studies, token, cookies, now)
        if fast is None:
            play, s, p = own_play(db, studies, token, cookies)
            presence.touch(db, s, p, now)
            pp.require_active(p)
            if play.status == m.ASSIGNED and progress.current(db, s, p, now) is not play:
                raise ApiError(409, "not_next", "this is not the game to play now; reload the page")
            games.start(db, play, s.grid, now)
            return progress.game_view(db, s, p, play, now)
    view, memo = fast
    next_move.RECENT.put(*memo)         # (committed now)
    return view()           # (rendered once committed, outside the write lock)


def move(database: Database, studies, token: str, cookies, step: int, action: int, reaction_ms: float | None,
         now: datetime) -> dict[str, Any]:
    """One move, committed before the answer. A move after the deadline is refused, and the
    refusal itself is kept: the game ends as timed out and the late move is logged.

    The ordinary move (the next step of a running game, in time) is played in SQL Core
    (app/services/next_move.py): on PostgreSQL, one that does not end its game in a single
    statement without a transaction around it (try_move_at_once); every other ordinary move in
    a write transaction (try_move); every other case by games.move through the ORM."""
    if not database.is_sqlite:
        fast = next_move.try_move_at_once(database, studies, token, cookies, step, action, reaction_ms, now)
        if fast is not None:
            view, memo = fast
            next_move.RECENT.put(*memo)             # (committed: the statement was its own transaction)
            return {**view(), "repeated": False}
    refused: ApiError | None = None
    with database.write() as db:
        fast = next_move.try_move(db, studies, token, cookies, step, action, reaction_ms, now)
        if fast is None:
            play, s, p = own_play(db, studies, token, cookies)
            presence.touch(db, s, p, now)
            try:
                res = games.move(db, play, s.grid, step, action, reaction_ms, now)
            except ApiError as e:
                if e.code != "time_up":
                    raise
                refused = e      # leave the block normally: what the refusal changed is committed
            else:
                view = {**progress.game_view(db, s, p, play, now), "repeated": res.repeated}
    if fast is not None:
        view, memo = fast
        next_move.RECENT.put(*memo)         # (committed now)
        return {**view(), "repeated": False}     # (rendered outside the write lock)
    if refused is None:
        return view
    raise refused


def patch_png(database: Database, studies, token: str, cookies) -> bytes:
    """A patch the participant has been shown. The most frequent request of a study (one per
    move), so one read-only query answers who may see it; the image is cut outside it."""
    if len(token) > games.MAX_TOKEN:
        raise not_found("no such image")
    with database.read() as db:
        row = db.execute(
            select(m.PatchToken.row, m.PatchToken.col, m.Game.area_id, m.Play.study_id, m.Participant.cookie_hash)
            .join(m.Play, m.Play.id == m.PatchToken.play_id).join(m.Game, m.Game.key == m.Play.game_key)
            .join(m.Participant, m.Participant.id == m.Play.participant_id)
            .where(m.PatchToken.token == token)).first()
    if row is None or row.study_id not in studies:
        raise not_found("no such image")
    if pp.secret_in(cookies, row.study_id) is None:
        raise ApiError(401, "no_session", "no participant session in this browser; open the study link again")
    if not pp.holds(cookies, row.study_id, row.cookie_hash):
        raise ApiError(403, "not_your_game", "this game belongs to another participant")
    return studies[row.study_id].images.png(row.area_id, (row.row, row.col))
