"""Who counts: participant statuses like Prolific's, and the selection of participants that the
comparison, the report and the exports are computed over.

A participant's *state* (app/models.py) is the study's own life cycle; their *status* is what
a researcher asks about, derived from the state and the record:

    completed     finished every scored game (and the questionnaire, when the study has one)
    in_progress   not finished, and seen within the study's release time
    returned      left before finishing: unseen for the release time, and the page said it
                  was closed or put away (its last page event was `unload` or `hidden`)
    timed_out     unseen for the release time with no such sign: the browser went quiet
                  (asleep, offline, crashed) while the study page was open
    withdrawn     pressed Withdraw, or was withdrawn by the researcher
    pilot         a researcher's pilot run (the study's pilot link); its other status is kept
                  as `base status`

By default results and exports take completed participants only (pilots and withdrawn
participants never, unless asked for); `Selection(participants="all")` takes everyone who has
not withdrawn. Every page and file that reports numbers says which selection it used.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from typing import Iterable, Literal

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app import models as m
from app.services import participants as pp
from app.services.studies import LoadedStudy

COMPLETED, IN_PROGRESS, RETURNED, TIMED_OUT, WITHDRAWN, PILOT = (
    "completed", "in_progress", "returned", "timed_out", "withdrawn", "pilot")
STATUSES = (COMPLETED, IN_PROGRESS, RETURNED, TIMED_OUT, WITHDRAWN, PILOT)
LABELS = {COMPLETED: "completed", IN_PROGRESS: "in progress", RETURNED: "returned (left)",
          TIMED_OUT: "timed out", WITHDRAWN: "withdrawn", PILOT: "pilot"}
# page events that say the page was closed or put out of view, and those that say it is there
LEAVE_EVENTS = ("unload", "hidden")
PAGE_EVENTS = ("page_load", "reload", "hidden", "visible", "unload", "focus_back", "game_shown", "result_shown")


def questionnaire_pending(study: LoadedStudy, p: m.Participant) -> bool:
    return study.definition.questionnaire.enabled and p.questionnaire_at is None


def last_page_events(db: Session, study_id: str, ids: Iterable[int] | None = None) -> dict[int, str]:
    """participant id -> the kind of their latest page event (one query)."""
    latest = (select(func.max(m.Event.id)).where(m.Event.study_id == study_id, m.Event.kind.in_(PAGE_EVENTS),
                                                 m.Event.participant_id.is_not(None))
              .group_by(m.Event.participant_id))
    if ids is not None:
        latest = latest.where(m.Event.participant_id.in_(list(ids)))
    rows = db.execute(select(m.Event.participant_id, m.Event.kind).where(m.Event.id.in_(latest.scalar_subquery())))
    return {pid: kind for pid, kind in rows}


def base_status(study: LoadedStudy, p: m.Participant, now: datetime, last_page_event: str | None) -> str:
    """The status without the pilot flag."""
    if p.state == m.WITHDRAWN:
        return WITHDRAWN
    if p.state == m.FINISHED and not questionnaire_pending(study, p):
        return COMPLETED
    away = p.state == m.TIMED_OUT or p.last_seen_at < pp.abandoned_before(study, now)
    if not away:
        return IN_PROGRESS
    return RETURNED if last_page_event in LEAVE_EVENTS else TIMED_OUT


def status(study: LoadedStudy, p: m.Participant, now: datetime, last_page_event: str | None) -> str:
    return PILOT if p.pilot else base_status(study, p, now, last_page_event)


@dataclass(frozen=True)
class Member:
    participant: m.Participant
    status: str            # with pilot
    base_status: str       # without


def members(db: Session, study: LoadedStudy, now: datetime) -> list[Member]:
    """Every participant of the study with their status, in the order they joined."""
    people = list(db.scalars(select(m.Participant).where(m.Participant.study_id == study.id)
                             .order_by(m.Participant.id)))
    last = last_page_events(db, study.id)
    out = []
    for p in people:
        b = base_status(study, p, now, last.get(p.id))
        out.append(Member(p, PILOT if p.pilot else b, b))
    return out


@dataclass(frozen=True)
class Selection:
    """Which participants results and exports are computed over."""

    participants: Literal["completed", "all"] = "completed"
    include_withdrawn: bool = False
    include_pilot: bool = False

    def __post_init__(self) -> None:
        if self.participants not in ("completed", "all"):
            raise ValueError(f"participants must be 'completed' or 'all', not {self.participants!r}")

    def keeps(self, x: Member) -> bool:
        if x.participant.pilot and not self.include_pilot:
            return False
        if x.base_status == WITHDRAWN:
            return self.include_withdrawn
        return self.participants == "all" or x.base_status == COMPLETED

    def describe(self) -> str:
        who = ("completed participants only" if self.participants == "completed"
               else "all participants (completed, in progress, returned and timed out)")
        extra = [w for w, on in (("withdrawn participants", self.include_withdrawn),
                                 ("pilot runs", self.include_pilot)) if on]
        left = [w for w, on in (("withdrawn participants", self.include_withdrawn),
                                ("pilot runs", self.include_pilot)) if not on]
        return (f"Participants: {who}" + (f", with {' and '.join(extra)}" if extra else "")
                + (f"; {' and '.join(left)} left out" if left else "") + ".")

    def to_dict(self) -> dict:
        return {"participants": self.participants, "include_withdrawn": self.include_withdrawn,
                "include_pilot": self.include_pilot, "text": self.describe()}


def selected(db: Session, study: LoadedStudy, sel: Selection, now: datetime) -> tuple[list[Member], list[Member]]:
    """(kept, left out) members of the study under `sel`."""
    everyone = members(db, study, now)
    return [x for x in everyone if sel.keeps(x)], [x for x in everyone if not sel.keeps(x)]
