"""The game API (JSON): the participant's session, starting games, moves, page events, images.

Each handler commits before it returns, so what it answered is what is stored.
"""

from __future__ import annotations

from datetime import datetime

from fastapi import APIRouter, Depends, Request
from fastapi.responses import Response
from sqlalchemy import select
from sqlalchemy.orm import Session

from app import models as m
from app.deps import PlayContext, get_db, now, own_play, participant, study
from app.errors import ApiError, not_found
from app.schemas import ErrorOut, EventIn, GameOut, MoveIn, SessionOut
from app.services import games, progress
from app.services import participants as pp
from app.services.studies import LoadedStudy

ERRORS = {code: {"model": ErrorOut} for code in (401, 403, 404, 409, 413, 422)}
router = APIRouter(prefix="/api", responses=ERRORS)
LEAN = {"response_model_exclude_none": True}   # fields a view does not have are left out


@router.get("/s/{study_id}/session", response_model=SessionOut, **LEAN)
def get_session(s: LoadedStudy = Depends(study), p: m.Participant = Depends(participant),
                db: Session = Depends(get_db), t: datetime = Depends(now)):
    out = progress.session_view(db, s, p, t)
    db.commit()
    return out


@router.post("/s/{study_id}/practice", response_model=GameOut, **LEAN)
def new_practice(s: LoadedStudy = Depends(study), p: m.Participant = Depends(participant),
                 db: Session = Depends(get_db), t: datetime = Depends(now)):
    play = progress.begin_practice(db, s, p, t)
    out = progress.game_view(db, s, p, play, t)
    db.commit()
    return out


@router.post("/s/{study_id}/scored", response_model=SessionOut, **LEAN)
def begin_scored(s: LoadedStudy = Depends(study), p: m.Participant = Depends(participant),
                 db: Session = Depends(get_db), t: datetime = Depends(now)):
    progress.begin_scored(db, s, p, t)
    out = progress.session_view(db, s, p, t)
    db.commit()
    return out


@router.post("/s/{study_id}/events", status_code=204)
def page_event(body: EventIn, s: LoadedStudy = Depends(study), p: m.Participant = Depends(participant),
               db: Session = Depends(get_db), t: datetime = Depends(now)):
    play = None
    if body.game is not None:
        play = db.scalar(select(m.Play).where(m.Play.token == body.game))
        if play is None or play.participant_id != p.id:
            raise not_found("no such game for this participant")
    pp.log(db, p, body.kind, t, play=play, client_ms=body.client_ms, detail=body.detail)
    db.commit()
    return Response(status_code=204)


@router.post("/s/{study_id}/ping", status_code=204)
def ping(p: m.Participant = Depends(participant), db: Session = Depends(get_db)):
    db.commit()     # last seen is updated by the participant dependency
    return Response(status_code=204)


def _view(ctx: PlayContext, db: Session, t: datetime) -> dict:
    return progress.game_view(db, ctx.study, ctx.participant, ctx.play, t)


@router.get("/games/{token}", response_model=GameOut, **LEAN)
def get_game(ctx: PlayContext = Depends(own_play), db: Session = Depends(get_db), t: datetime = Depends(now)):
    games.expire_if_due(db, ctx.play, ctx.study.grid, t)
    out = _view(ctx, db, t)
    db.commit()
    return out


@router.post("/games/{token}/start", response_model=GameOut, **LEAN)
def start_game(ctx: PlayContext = Depends(own_play), db: Session = Depends(get_db), t: datetime = Depends(now)):
    pp.require_active(ctx.participant)
    if ctx.play.status == m.ASSIGNED:
        cur = progress.current(db, ctx.study, ctx.participant, t)
        if cur is not ctx.play:
            raise ApiError(409, "not_next", "this is not the game to play now; reload the page")
    games.start(db, ctx.play, ctx.study.grid, t)
    out = _view(ctx, db, t)
    db.commit()
    return out


@router.post("/games/{token}/moves", response_model=GameOut, **LEAN)
def make_move(body: MoveIn, ctx: PlayContext = Depends(own_play), db: Session = Depends(get_db),
              t: datetime = Depends(now)):
    try:
        res = games.move(db, ctx.play, ctx.study.grid, body.step, body.action, body.reaction_ms, t)
    except ApiError as e:
        if e.code == "time_up":
            db.commit()     # the refusal ends the game: keep that, and the refused move's event
        raise
    out = _view(ctx, db, t)
    out["repeated"] = res.repeated
    db.commit()
    return out


@router.post("/games/{token}/timeout", response_model=GameOut, **LEAN)
def clock_ran_out(ctx: PlayContext = Depends(own_play), db: Session = Depends(get_db),
                  t: datetime = Depends(now)):
    """The browser's countdown reached zero: the server ends the game if its own clock agrees
    (if not, the answer says how much time is really left)."""
    games.expire_if_due(db, ctx.play, ctx.study.grid, t)
    out = _view(ctx, db, t)
    db.commit()
    return out


@router.get("/img/{token}", include_in_schema=False)
def patch_image(token: str, request: Request, db: Session = Depends(get_db), t: datetime = Depends(now)):
    row = db.get(m.PatchToken, token) if len(token) <= 64 else None
    if row is None:
        raise not_found("no such image")
    play = db.get(m.Play, row.play_id)
    ctx = own_play(play.token, request, db, t)
    db.commit()
    png = ctx.study.images.png(play.game.area_id, (row.row, row.col))
    return Response(png, media_type="image/png", headers={"cache-control": "private, max-age=86400"})
