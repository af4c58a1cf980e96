"""Housekeeping that must happen even when nobody calls: games left running past their
deadline are ended (timed out, or abandoned when the participant had left: see
app/services/games.py), abandoned scored slots are released, and practice games that a
study does not keep are deleted once their participant has timed out."""

from __future__ import annotations

from datetime import datetime, timedelta
from typing import Callable

from sqlalchemy import select
from sqlalchemy.orm import Session

from app import models as m
from app.db import Database
from app.services import assignment, games
from app.services.studies import LoadedStudy


def run(db: Session, studies: dict[str, LoadedStudy], now: datetime) -> dict[str, int]:
    expired = abandoned = released = 0
    overdue = db.scalars(select(m.Play).where(
        m.Play.status == m.STARTED, m.Play.deadline_at <= now - timedelta(seconds=games.NEAR_S),
        m.Play.study_id.in_(list(studies)))).all()
    for play in overdue:
        if games.expire_if_due(db, play, studies[play.study_id].grid, now, by_participant=False):
            expired += 1
            abandoned += play.outcome == games.ABANDONED
    for s in studies.values():
        released += assignment.release_abandoned(db, s, now)
        if not s.definition.games.store_practice:
            practising = select(m.Play.participant_id).where(m.Play.study_id == s.id, m.Play.practice.is_(True))
            for p in db.scalars(select(m.Participant).where(
                    m.Participant.study_id == s.id, m.Participant.state == m.TIMED_OUT,
                    m.Participant.id.in_(practising))):
                games.discard_practice(db, s, p, now)
    return {"games_timed_out": expired - abandoned, "games_abandoned": abandoned,
            "participants_timed_out": released}


def run_committed(database: Database, studies: dict[str, LoadedStudy], clock: Callable[[], datetime]):
    with database.write() as db:
        return run(db, studies, clock())
