"""Request dependencies: the database session, the clock, the study, the current participant."""

from __future__ import annotations

from datetime import datetime
from typing import Iterator

from fastapi import Depends, Request
from sqlalchemy import select
from sqlalchemy.orm import Session

from app import models as m
from app.errors import ApiError, not_found
from app.services import participants as pp
from app.services.studies import LoadedStudy


def get_db(request: Request) -> Iterator[Session]:
    # Handlers commit themselves before returning, so a move is stored before its answer leaves;
    # anything not committed (an error) is rolled back here.
    with request.app.state.sessions() as db:
        yield db


def now(request: Request) -> datetime:
    return request.app.state.clock()


def study(study_id: str, request: Request) -> LoadedStudy:
    s = request.app.state.studies.get(study_id)
    if s is None:
        raise not_found(f"no study {study_id!r} is served here")
    return s


def participant(request: Request, s: LoadedStudy = Depends(study), db: Session = Depends(get_db),
                t: datetime = Depends(now)) -> m.Participant:
    p = pp.by_cookie(db, s.id, request.cookies.get(pp.cookie_name(s.id)))
    if p is None:
        raise ApiError(401, "no_session", f"no participant session for study {s.id!r} in this browser; "
                                          f"open the study link again")
    pp.touch(db, s, p, t)
    return p


class PlayContext:
    def __init__(self, play: m.Play, study: LoadedStudy, participant: m.Participant):
        self.play, self.study, self.participant = play, study, participant


def own_play(token: str, request: Request, db: Session = Depends(get_db), t: datetime = Depends(now)) -> PlayContext:
    """The game named by `token`, if it belongs to the participant of this browser."""
    play = db.scalar(select(m.Play).where(m.Play.token == token)) if len(token) <= 64 else None
    if play is None or play.study_id not in request.app.state.studies:
        raise not_found("no such game")
    s = request.app.state.studies[play.study_id]
    p = pp.by_cookie(db, s.id, request.cookies.get(pp.cookie_name(s.id)))
    if p is None:
        raise ApiError(401, "no_session", "no participant session in this browser; open the study link again")
    if play.participant_id != p.id:
        raise ApiError(403, "not_your_game", "this game belongs to another participant")
    pp.touch(db, s, p, t)
    return PlayContext(play, s, p)
