"""Where a participant is in the study, and the steps between phases (practice, scored, done)."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy.orm import Session

from app import models as m
from app.errors import conflict
from app.services import assignment, games
from app.services import participants as pp
from app.services.studies import LoadedStudy

PHASE = {m.CONSENTED: "practice", m.PRACTISING: "practice", m.PLAYING: "scored",
         m.FINISHED: "done", m.WITHDRAWN: "withdrawn", m.TIMED_OUT: "practice"}


def open_plays(p: m.Participant) -> list[m.Play]:
    return [x for x in p.plays if x.status in (m.ASSIGNED, m.STARTED)]


def current(db: Session, study: LoadedStudy, p: m.Participant, now: datetime) -> m.Play | None:
    """The game the participant is on: a running one, else the next assigned one."""
    for x in open_plays(p):
        games.expire_if_due(db, x, study.grid, now)
    live = open_plays(p)
    running = [x for x in live if x.status == m.STARTED]
    if running:
        return running[0]
    if p.state == m.PLAYING:
        nxt = sorted((x for x in live if not x.practice), key=lambda x: x.ordinal)
        return nxt[0] if nxt else None
    practice = [x for x in live if x.practice]
    return practice[0] if practice else None


def scored_number(p: m.Participant, play: m.Play) -> tuple[int | None, int | None]:
    if play.practice:
        return None, None
    scored = pp.scored_slots(p)
    return scored.index(play) + 1, len(scored)


def game_view(db: Session, study: LoadedStudy, p: m.Participant, play: m.Play, now: datetime) -> dict[str, Any]:
    n, of = scored_number(p, play)
    area_id = play.game.area_id
    return games.view(db, play, study.grid, now, n, of, png=lambda cell: study.images.png(area_id, cell))


def session_view(db: Session, study: LoadedStudy, p: m.Participant, now: datetime) -> dict[str, Any]:
    play = current(db, study, p, now) if p.state in pp.ACTIVE else None
    scored = pp.scored_slots(p)
    return {
        "state": p.state, "phase": PHASE[p.state],
        "practice_played": sum(1 for x in p.plays if x.practice and x.status == m.DONE),
        "scored_total": len(scored) if scored else study.n_scored,
        "scored_done": sum(1 for x in scored if x.status == m.DONE),
        "current": game_view(db, study, p, play, now) if play is not None else None,
    }


def begin_practice(db: Session, study: LoadedStudy, p: m.Participant, now: datetime) -> m.Play:
    pp.require_active(p)
    pp.require_ready(study, p)
    if p.state == m.PLAYING:
        raise conflict("practice_over", "practice is over once the scored games have begun")
    play = current(db, study, p, now)
    if play is not None:
        if play.status == m.STARTED:
            raise conflict("game_running", "finish the current game first")
        return play                     # an unstarted practice game: hand the same one back
    game = assignment.practice_game(db, study, p)
    play = assignment.new_play(p, game, study, True, len(p.plays), now)
    p.plays.append(play)
    p.state = m.PRACTISING
    db.flush()
    return play


def begin_scored(db: Session, study: LoadedStudy, p: m.Participant, now: datetime) -> None:
    pp.require_active(p)
    if p.state == m.PLAYING:
        return                          # already begun: nothing changes
    pp.require_ready(study, p)
    running = current(db, study, p, now)
    if running is not None and running.status == m.STARTED:
        raise conflict("game_running", "finish the current practice game first")
    for x in open_plays(p):            # an unstarted practice game is dropped
        x.status = m.RELEASED
    games.discard_practice(db, study, p, now)     # (a study that does not keep practice games)
    p.state, p.scored_started_at = m.PLAYING, now
    pp.log(db, p, "scored_started", now)
    assignment.assign_scored(db, study, p, now)       # (last: it ends holding the study's lock)
