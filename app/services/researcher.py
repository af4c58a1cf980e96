"""What the researcher area shows and does: a study's live progress, its participants, and
withdrawing or deleting a participant's data.

Withdrawing keeps the rows but leaves them out of every result and export (the participant's
unstarted games go back to the pool). Deleting removes the participant and everything that
names them (their plays, moves, image tokens and events) in one transaction: all of it or,
if anything fails, none of it. A `participant_deleted` event that names no one records that
it happened.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from datetime import datetime, timedelta

from sqlalchemy import delete, func, or_, select
from sqlalchemy.orm import Session

from app import models as m
from app.services import assignment, games
from app.services import participants as pp
from app.services import population as pop
from app.services import records as rec
from app.services import survey
from app.services.statistics import coverage
from app.services.studies import LoadedStudy

ONLINE_WITHIN = timedelta(minutes=2)


@dataclass
class ParticipantLine:
    id: int
    external_id: str
    id_source: str
    state: str
    consented_at: datetime
    last_seen_at: datetime
    online: bool
    practice_done: int
    scored_total: int
    scored_done: int
    successes: int
    playing: bool
    status: str = pop.IN_PROGRESS       # completed | in_progress | returned | timed_out | withdrawn | pilot
    base_status: str = pop.IN_PROGRESS  # the status without the pilot flag
    pilot: bool = False
    abandoned: int = 0                  # scored games left mid-game


def participant_line(db: Session, study: LoadedStudy, p: m.Participant, now: datetime,
                     last_page_event: str | None = None) -> ParticipantLine:
    """One participant as the researcher pages list them (`last_page_event`: "" for none, None:
    look it up)."""
    if last_page_event is None:
        last_page_event = pop.last_page_events(db, study.id, [p.id]).get(p.id)
    scored = pp.scored_slots(p)
    active = p.state in pp.ACTIVE
    base = pop.base_status(study, p, now, last_page_event or None)
    return ParticipantLine(
        p.id, p.external_id, p.id_source, p.state, p.consented_at, p.last_seen_at,
        active and now - p.last_seen_at <= ONLINE_WITHIN,
        sum(1 for x in p.plays if x.practice and x.status == m.DONE), len(scored),
        sum(1 for x in scored if x.status == m.DONE), sum(1 for x in scored if x.outcome == "success"),
        active and any(x.status == m.STARTED for x in p.plays),        # a withdrawn participant is in no game
        pop.PILOT if p.pilot else base, base, bool(p.pilot), sum(1 for x in scored if x.outcome == "abandoned"))


def participant_lines(db: Session, study: LoadedStudy, now: datetime) -> list[ParticipantLine]:
    ps = db.scalars(select(m.Participant).where(m.Participant.study_id == study.id).order_by(m.Participant.id))
    last = pop.last_page_events(db, study.id)
    return [participant_line(db, study, p, now, last.get(p.id, "")) for p in ps]


def progress(db: Session, study: LoadedStudy, now: datetime) -> dict:
    """Counts for the dashboard (JSON-able; the page polls it)."""
    lines = participant_lines(db, study, now)
    states = Counter(x.state for x in lines)
    statuses = Counter(x.status for x in lines)
    row = db.get(m.Study, study.id)
    pool = [g.key for d in study.scored_pool.values() for g in d]
    # every finished scored game of who has not withdrawn, pilot runs left out (the live count)
    finished = db.execute(rec.human_plays(study.id, pop.Selection("all"))
                          .with_only_columns(m.Play.game_key, m.Play.outcome)).all()
    refusals = db.scalar(select(func.count()).select_from(m.Refusal).where(m.Refusal.study_id == study.id))
    kept = [x for x in lines if x.state != m.WITHDRAWN and not x.pilot]
    return {
        "study": study.id, "open": bool(row.is_open) if row else None,
        "participants": len(lines), "states": {s: states.get(s, 0) for s in m.PARTICIPANT_STATES},
        "statuses": {s: statuses.get(s, 0) for s in pop.STATUSES},
        "online": sum(x.online for x in lines), "playing_now": sum(x.playing for x in lines),
        "refusals": refusals,
        "scored_finished": len(finished), "scored_assigned": sum(x.scored_total for x in kept),
        "scored_successes": sum(1 for _, o in finished if o == "success"),
        "scored_abandoned": sum(1 for _, o in finished if o == "abandoned"),
        "practice_finished": sum(x.practice_done for x in kept),
        "pool_games": len(pool), "pool_played": len({k for k, _ in finished} & set(pool)),
        "at": now.isoformat(),
    }


def pilot_link(db: Session, study: LoadedStudy) -> str | None:
    """The study's pilot entry link (its runs are flagged pilot and left out of every result)."""
    row = db.get(m.Study, study.id)
    return f"/s/{study.id}?pilot={row.pilot_token}" if row is not None and row.pilot_token else None


def questionnaire_rows(study: LoadedStudy, p: m.Participant) -> list[tuple[str, str | None]]:
    """(question, answer) of the participant's questionnaire, as asked."""
    if not p.questionnaire:
        return []
    return [(survey.QUESTIONS[k].text if k in survey.QUESTIONS else k, v) for k, v in p.questionnaire.items()]


def agents_status(db: Session, runner, study: LoadedStudy) -> list[dict]:
    """Per agent of the study: its spec, how many of the humans' games and of the evaluation
    list it has played, and its worker job (if any)."""
    jobs = {j.agent: j for j in runner.jobs_for(study.id)}
    out = []
    for name, c in coverage(db, study).items():
        rec = db.get(m.AgentRecord, name)
        j = jobs.get(name)
        out.append({"name": name, "spec": rec.spec if rec else "", "origin": rec.origin if rec else "",
                    "played": c["played"], "eval": c["eval"], "job": j.to_dict() if j else None})
    return out


def get_participant(db: Session, study: LoadedStudy, participant_id: int) -> m.Participant | None:
    p = db.get(m.Participant, participant_id)
    return p if p is not None and p.study_id == study.id else None


def withdraw(db: Session, p: m.Participant, now: datetime, study: LoadedStudy | None = None) -> bool:
    """Withdraw on the participant's behalf (e.g. they asked by e-mail). A game they are playing
    ends as abandoned (given the study). False if nothing changed."""
    if p.state == m.WITHDRAWN:
        return False
    before = p.state
    p.state = m.WITHDRAWN
    pp.log(db, p, "withdrawn_by_researcher", now, detail={"state_before": before})
    games.leave(db, study, p, now, "withdrawn by the researcher")
    return True


def delete_participant(db: Session, p: m.Participant, now: datetime) -> dict[str, int]:
    """Delete the participant's data; the caller commits (one transaction: all or nothing)."""
    study_id, pid = p.study_id, p.id
    held = {x.game_key for x in p.plays if not x.practice}
    db.flush()
    for play in list(p.plays):          # the deleted rows must not be flushed back from the session
        for mv in list(play.moves):
            db.expunge(mv)
        db.expunge(play)
    db.expunge(p)
    plays = select(m.Play.id).where(m.Play.participant_id == pid).scalar_subquery()
    quiet = {"synchronize_session": False}
    counts = {
        "moves": db.execute(delete(m.Move).where(m.Move.play_id.in_(plays)), execution_options=quiet).rowcount,
        "patch_tokens": db.execute(delete(m.PatchToken).where(m.PatchToken.play_id.in_(plays)),
                                   execution_options=quiet).rowcount,
        "events": db.execute(delete(m.Event).where(or_(m.Event.participant_id == pid, m.Event.play_id.in_(plays))),
                             execution_options=quiet).rowcount,
    }
    counts["plays"] = db.execute(delete(m.Play).where(m.Play.participant_id == pid), execution_options=quiet).rowcount
    counts["participants"] = db.execute(delete(m.Participant).where(m.Participant.id == pid),
                                        execution_options=quiet).rowcount
    db.add(m.Event(study_id=study_id, participant_id=None, play_id=None, kind="participant_deleted", at=now,
                   detail={k: v for k, v in counts.items()}))
    assignment.recount(db, study_id, held)       # (their games no longer count; flushes)
    return counts


def set_open(db: Session, study_id: str, is_open: bool, now: datetime) -> m.Study:
    row = db.get(m.Study, study_id)
    if row is None:
        raise ValueError(f"study {study_id!r} is not in this database (it is registered when `airloc serve` "
                         f"first serves it)")
    row.is_open, row.updated_at = is_open, now
    return row


def events_of(db: Session, p: m.Participant) -> list[m.Event]:
    return list(db.scalars(select(m.Event).where(m.Event.participant_id == p.id).order_by(m.Event.id)))


def delete_preview(db: Session, p: m.Participant) -> dict[str, int]:
    """What deleting `p` would remove (the confirmation page)."""
    n_events = db.scalar(select(func.count()).select_from(m.Event).where(m.Event.participant_id == p.id))
    return {"plays": len(p.plays), "moves": sum(len(x.moves) for x in p.plays), "events": n_events}


EVERYONE = pop.Selection("all", include_withdrawn=True, include_pilot=True)


def finished_human_plays(db: Session, study: LoadedStudy, difficulty: str = "", outcome: str = "",
                         participant: str = "", practice: bool = False) -> list[m.Play]:
    """The humans' finished games of the study (everyone's: the page flags withdrawn participants
    and pilot runs), filtered as the games page asks."""
    q = rec.human_plays(study.id, EVERYONE, practice=rec.WITH if practice else rec.WITHOUT).order_by(m.Play.id)
    if outcome:
        q = q.where(m.Play.outcome == outcome)
    if participant:
        q = q.where(m.Play.actor == participant)
    return [x for x in db.scalars(q) if not difficulty.isdigit() or x.game.difficulty == int(difficulty)]


def participant_ids(db: Session, study: LoadedStudy) -> list[str]:
    return list(db.scalars(select(m.Participant.external_id).where(m.Participant.study_id == study.id)
                           .order_by(m.Participant.external_id)))


def human_play(db: Session, study: LoadedStudy, play_id: int) -> m.Play | None:
    p = db.get(m.Play, play_id)
    return p if p is not None and p.study_id == study.id and p.actor_kind == m.HUMAN else None
