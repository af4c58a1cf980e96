"""A participant seen: the last-seen time, and coming back after a timeout (their state
restored, scored games given again for the slots that were released). Apart from
participants.py because it assigns games, and assignment needs the participants' helpers.
"""

from __future__ import annotations

from datetime import datetime

from sqlalchemy.orm import Session

from app import models as m
from app.services import assignment
from app.services import participants as pp
from app.services.studies import LoadedStudy


def due(p: m.Participant, now: datetime, force: bool = False) -> bool:
    """Whether `touch` would write anything now."""
    return force or p.state == m.TIMED_OUT or now - p.last_seen_at >= pp.TOUCH_EVERY


def touch(db: Session, study: LoadedStudy, p: m.Participant, now: datetime, force: bool = False) -> None:
    """The participant was seen now. One who had timed out is back: restore their state and
    give them scored games again for the slots that were released.

    The last-seen time is written at most every `pp.TOUCH_EVERY` (unless `force`): it only has to
    be good to minutes (release after absence, "online"), and most requests then write nothing."""
    if p.state != m.TIMED_OUT:
        if due(p, now, force):
            p.last_seen_at = now
        return
    p.last_seen_at = now
    plays = list(p.plays)
    p.state = m.PLAYING if p.scored_started_at is not None else (
        m.PRACTISING if any(x.practice for x in plays) else m.CONSENTED)
    pp.log(db, p, "back_after_timeout", now, detail={"state": p.state})
    if p.state == m.PLAYING:
        assignment.assign_scored(db, study, p, now)   # (last: it ends holding the study's lock)
