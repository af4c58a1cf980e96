"""The participant's pages as use cases: the entry link, consent, resuming in another browser,
withdrawal, and which page a participant belongs on. Each function is one transaction.

Resuming: a participant id in a link is not a secret (Prolific ids are seen by others), so a
known id never takes over a session by itself. The browser that holds the study's cookie goes
on; another browser must give the participant's resume code (shown on the study pages, and
re-issued by the researcher for someone who lost it). The completion code is shown only to the
browser holding the cookie.

Before the games a study may ask for a device that meets its rules (reported by the
instructions page) and a passed comprehension check; after them, a questionnaire before the
end page. A pilot link (`?pilot=<the study's pilot token>`) flags the participant as a pilot
run, and works while the study is closed.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from typing import Callable, Mapping, TypeVar

from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app import models as m
from app.db import Database
from app.services import games
from app.services import participants as pp
from app.services import presence
from app.services import survey
from app.services.studies import LoadedStudy

T = TypeVar("T")


@dataclass
class Outcome:
    """What a page shows: redirect to `url` (setting `cookie` if given), or render `page`."""

    url: str | None = None
    cookie: str | None = None
    page: str | None = None            # consent | closed | declined | resume | invalid (+ template pages)
    text: str = ""
    title: str = ""
    identity: dict | None = None
    participant: m.Participant | None = None
    status: int = 200


def _invalid(e) -> Outcome:
    return Outcome(page="invalid", title="This link is not valid", status=400,
                   text=f"{e}. Please use the link you were given.")


def where_next(s: LoadedStudy, p: m.Participant) -> str:
    if p.state == m.FINISHED:
        if s.definition.questionnaire.enabled and p.questionnaire_at is None:
            return f"/s/{s.id}/questionnaire"
        return f"/s/{s.id}/done"
    if p.state == m.WITHDRAWN:
        return f"/s/{s.id}/withdrawn"
    if p.state == m.CONSENTED:
        return f"/s/{s.id}/instructions"
    return f"/s/{s.id}/play"


def after_instructions(s: LoadedStudy, p: m.Participant) -> str:
    """Where the instructions page's Continue leads: the device page, the check, or the games."""
    what = pp.not_ready(s, p)
    if what == "device":
        return f"/s/{s.id}/device" if p.device else f"/s/{s.id}/instructions"
    if what == "comprehension":
        return f"/s/{s.id}/check"
    return f"/s/{s.id}/play"


def _pilot(db: Session, s: LoadedStudy, params) -> tuple[bool, Outcome | None]:
    """(pilot run?, the page refusing a wrong pilot token)."""
    token = params.get("pilot")
    if not token:
        return False, None
    if not pp.pilot_token_ok(db, s, token):
        return False, Outcome(page="invalid", title="This pilot link is not valid", status=400,
                              text="This pilot link is not (or no longer) valid. The researcher's study page "
                                   "shows the current one.")
    return True, None


def _current(db: Session, s: LoadedStudy, cookies: Mapping[str, str], now: datetime) -> m.Participant | None:
    p = pp.by_cookie(db, s.id, cookies)
    if p is not None:
        presence.touch(db, s, p, now)
    return p


def _seen_by(database: Database, s: LoadedStudy, cookies: Mapping[str, str], now: datetime,
             step: Callable[[Session, m.Participant | None], T]) -> T:
    """`step(db, p)` for the participant of this browser (None if none), seen now. `step` only
    reads. In a read transaction when seeing them writes nothing (`presence.touch` writes at most
    every TOUCH_EVERY: most page views), else in a write transaction: a page view then does not
    hold the write lock that every move waits for (on SQLite, one at a time per process)."""
    with database.read() as db:
        p = pp.by_cookie(db, s.id, cookies)
        if p is None or not presence.due(p, now):
            return step(db, p)
    with database.write() as db:
        return step(db, _current(db, s, cookies, now))


def _is_closed(db: Session, s: LoadedStudy) -> bool:
    row = db.get(m.Study, s.id)
    return row is not None and not row.is_open


def _gate(db: Session, s: LoadedStudy, p: m.Participant | None, who: pp.Identity, params
          ) -> tuple[bool, Outcome | None]:
    """Whether this browser (its participant `p`, if any) may join now: (pilot run?, where to
    send it instead, if anywhere). A browser that has joined goes on; a known id without this
    browser's cookie must resume with its code; a closed study takes only pilots. Only reads."""
    if p is not None and (who.external_id is None or who.external_id == p.external_id):
        return False, Outcome(url=where_next(s, p))
    if who.external_id is not None and pp.by_external_id(db, s.id, who.external_id) is not None:
        return False, Outcome(page="resume", identity=who.form_fields())
    pilot, refused = _pilot(db, s, params)
    if refused is not None:
        return pilot, refused
    if _is_closed(db, s) and not pilot:
        return pilot, Outcome(page="closed")
    return pilot, None


def entry(database: Database, s: LoadedStudy, cookies, params, now: datetime) -> Outcome:
    try:
        who = pp.identity_from(params)
    except ValueError as e:
        return _invalid(e)
    def gate(db: Session, p: m.Participant | None) -> Outcome:
        pilot, stop = _gate(db, s, p, who, params)
        if stop is not None:
            return stop
        fields = who.form_fields() | ({"pilot": params.get("pilot")} if pilot else {})
        return Outcome(page="consent", identity=fields)

    return _seen_by(database, s, cookies, now, gate)


def consent(database: Database, s: LoadedStudy, cookies, form, now: datetime, user_agent: str | None) -> Outcome:
    decision = form.get("decision")
    if decision not in ("accept", "decline"):
        return Outcome(page="invalid", title="Please choose", status=400,
                       text="Please go back and choose whether you agree to take part.")
    if decision == "decline":
        with database.write() as db:
            pp.refuse(db, s, now)
        return Outcome(page="declined")
    try:
        who = pp.identity_from(form)
    except ValueError as e:
        return _invalid(e)
    try:
        with database.write() as db:
            pilot, stop = _gate(db, s, _current(db, s, cookies, now), who, form)
            if stop is not None:
                return stop
            p, secret, _ = pp.consent(db, s, who, now, user_agent, pilot=pilot)
            return Outcome(url=where_next(s, p), cookie=secret)
    except IntegrityError:      # the same id consented at this moment in another request (PostgreSQL)
        return Outcome(page="resume", identity=who.form_fields())


def resume(database: Database, s: LoadedStudy, form, now: datetime) -> Outcome:
    """Another browser for a known id: the resume code moves the session here."""
    try:
        who = pp.identity_from(form)
    except ValueError as e:
        return _invalid(e)
    if who.external_id is None:
        return _invalid("the link names no participant")
    with database.write() as db:
        p = pp.by_external_id(db, s.id, who.external_id)
        if p is None:
            return Outcome(page="consent", identity=who.form_fields())
        secret = pp.resume_with_code(db, s, p, str(form.get("resume_code", "")), now)
        if secret is None:
            return Outcome(page="resume", identity=who.form_fields(), status=403,
                           text="That resume code is not right. Please check it and try again.")
        presence.touch(db, s, p, now, force=True)
        return Outcome(url=where_next(s, p), cookie=secret)


def page(database: Database, s: LoadedStudy, cookies, now: datetime, want: str | None = None,
         not_while_playing: bool = False) -> Outcome:
    """A page of the study for the participant of this browser (`want`: the state it needs).
    `not_while_playing`: a page that is no place to be while a game's clock runs (Back from the
    game to the instructions): the game page instead."""
    def show(db: Session, p: m.Participant | None) -> Outcome:
        if p is None:
            return Outcome(url=f"/s/{s.id}")
        if want is not None and p.state != want:
            return Outcome(url=where_next(s, p) if want != m.WITHDRAWN else f"/s/{s.id}")
        if want is None and p.state in (m.FINISHED, m.WITHDRAWN):
            return Outcome(url=where_next(s, p))
        if not_while_playing and any(x.status == m.STARTED for x in p.plays):
            return Outcome(url=f"/s/{s.id}/play")
        return Outcome(participant=p)

    return _seen_by(database, s, cookies, now, show)


def done_page(database: Database, s: LoadedStudy, cookies, now: datetime) -> Outcome:
    """The end page with the completion code, once every scored game (and the questionnaire) is done."""
    out = page(database, s, cookies, now, m.FINISHED)
    if out.participant is not None and where_next(s, out.participant) != f"/s/{s.id}/done":
        return Outcome(url=where_next(s, out.participant))          # the questionnaire comes first
    return out


def play_page(database: Database, s: LoadedStudy, cookies, now: datetime) -> Outcome:
    """The game page, for a participant who has done what the study asks before the games."""
    out = page(database, s, cookies, now)
    if out.participant is not None and pp.not_ready(s, out.participant):
        return Outcome(url=after_instructions(s, out.participant))
    return out


def device_page(database: Database, s: LoadedStudy, cookies, now: datetime) -> Outcome:
    """The polite page for a device that does not meet the study's rules (or the games, if it does)."""
    out = page(database, s, cookies, now, m.CONSENTED)
    if out.participant is not None and pp.device_ok(s, out.participant) is not False:
        return Outcome(url=after_instructions(s, out.participant))
    return out


def comprehension_page(database: Database, s: LoadedStudy, cookies, now: datetime) -> Outcome:
    out = page(database, s, cookies, now, m.CONSENTED)
    if out.participant is not None and pp.not_ready(s, out.participant) != "comprehension":
        return Outcome(url=after_instructions(s, out.participant))
    return out


def comprehension(database: Database, s: LoadedStudy, cookies, answers: list[str | None], now: datetime) -> Outcome:
    """The answers to the comprehension check: right, on to the games; wrong, back to the instructions."""
    with database.write() as db:
        p = _current(db, s, cookies, now)
        if p is None:
            return Outcome(url=f"/s/{s.id}")
        if p.state != m.CONSENTED or pp.not_ready(s, p) != "comprehension":
            return Outcome(url=where_next(s, p) if p.state != m.CONSENTED else after_instructions(s, p))
        if pp.check_comprehension(db, s, p, answers, now):
            return Outcome(url=after_instructions(s, p))
        return Outcome(url=f"/s/{s.id}/instructions?check=again")


def questionnaire_page(database: Database, s: LoadedStudy, cookies, now: datetime) -> Outcome:
    out = page(database, s, cookies, now, m.FINISHED)
    p = out.participant
    if p is not None and (not s.definition.questionnaire.enabled or p.questionnaire_at is not None):
        return Outcome(url=f"/s/{s.id}/done")
    return out


def questionnaire(database: Database, s: LoadedStudy, cookies, form: dict[str, str | None],
                  now: datetime) -> tuple[Outcome, dict[str, str]]:
    """The questionnaire's answers: stored if they are complete (then the end page), else the
    page again with what is missing (the second value: question id -> problem)."""
    answers, problems = survey.parse(s.definition.questionnaire, form)
    with database.write() as db:
        p = _current(db, s, cookies, now)
        if p is None:
            return Outcome(url=f"/s/{s.id}"), {}
        if p.state != m.FINISHED or not s.definition.questionnaire.enabled or p.questionnaire_at is not None:
            return Outcome(url=where_next(s, p)), {}
        if problems:
            return Outcome(participant=p, status=400), problems
        pp.save_questionnaire(db, p, answers, now)
        return Outcome(url=f"/s/{s.id}/done"), {}


def withdraw(database: Database, s: LoadedStudy, cookies, now: datetime) -> Outcome:
    with database.write() as db:
        p = _current(db, s, cookies, now)
        if p is None:
            return Outcome(url=f"/s/{s.id}")
        games.withdraw(db, p, now, s)
        return Outcome(url=where_next(s, p))
