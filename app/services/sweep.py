"""Housekeeping that must happen even when nobody calls: games left running past their
deadline are ended as timed out, and abandoned scored slots are released."""

from __future__ import annotations

from datetime import datetime
from typing import Callable

from sqlalchemy import select
from sqlalchemy.orm import Session

from app import models as m
from app.db import Database
from app.services import assignment, games
from app.services.studies import LoadedStudy


def run(db: Session, studies: dict[str, LoadedStudy], now: datetime) -> dict[str, int]:
    expired = released = 0
    overdue = db.scalars(select(m.Play).where(m.Play.status == m.STARTED, m.Play.deadline_at <= now,
                                              m.Play.study_id.in_(list(studies)))).all()
    for play in overdue:
        expired += games.expire_if_due(db, play, studies[play.study_id].grid, now)
    for s in studies.values():
        released += assignment.release_abandoned(db, s, now)
    return {"games_timed_out": expired, "participants_timed_out": released}


def run_committed(database: Database, studies: dict[str, LoadedStudy], clock: Callable[[], datetime]):
    with database.write() as db:
        return run(db, studies, clock())
