"""A participant's life in a study: identity, consent, cookie, state, last seen, completion.

States: consented -> practising -> playing -> finished; withdrawn (by the participant) and
timed_out (unseen for the study's release time; undone when they come back) from any of the
first three.
"""

from __future__ import annotations

import hashlib
import hmac
import re
import secrets
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Mapping

from sqlalchemy import select
from sqlalchemy.orm import Session

from app import models as m
from app.errors import ApiError
from app.services.studies import LoadedStudy

ID_PATTERN = re.compile(r"^[A-Za-z0-9_.@:+-]{1,128}$")
CODE_ALPHABET = "ABCDEFGHJKLMNPQRSTUVWXYZ23456789"   # no 0/O, 1/I: codes are typed by hand
ACTIVE = (m.CONSENTED, m.PRACTISING, m.PLAYING)
TOUCH_EVERY = timedelta(seconds=10)


@dataclass(frozen=True)
class Identity:
    """Who the entry link says the participant is (external_id None: generate an anonymous one)."""

    external_id: str | None = None
    source: str = "anonymous"                  # prolific | param | anonymous
    prolific_study_id: str | None = None
    prolific_session_id: str | None = None

    def form_fields(self) -> dict[str, str]:
        """The URL parameters that carry this identity on to the consent form."""
        if self.source == "prolific":
            f = {"PROLIFIC_PID": self.external_id}
            if self.prolific_study_id:
                f["STUDY_ID"] = self.prolific_study_id
            if self.prolific_session_id:
                f["SESSION_ID"] = self.prolific_session_id
            return f
        return {"participant": self.external_id} if self.external_id else {}


def identity_from(params) -> Identity:
    """Identity from URL or form parameters; raises ValueError naming a malformed one."""
    def get(name: str) -> str | None:
        v = params.get(name)
        if v is None or v == "":
            return None
        if not ID_PATTERN.match(v):
            raise ValueError(f"{name} must be 1-128 letters, digits or _.@:+- characters")
        return v

    pid, generic = get("PROLIFIC_PID"), get("participant")
    if pid:
        return Identity(pid, "prolific", get("STUDY_ID"), get("SESSION_ID"))
    if generic:
        return Identity(generic, "param")
    return Identity()


def hash_secret(secret: str) -> str:
    return hashlib.sha256(secret.encode()).hexdigest()


def cookie_name(study_id: str) -> str:
    return f"airloc_{study_id}"


MAX_SECRET = 100     # the secrets issued are 43 characters; a longer cookie is not hashed or looked up


def secret_in(cookies: Mapping[str, str], study_id: str) -> str | None:
    """The study's participant cookie among a request's cookies, if it is there and of a sane length."""
    secret = cookies.get(cookie_name(study_id))
    return secret if secret and len(secret) <= MAX_SECRET else None


def holds(cookies: Mapping[str, str], study_id: str, cookie_hash: str) -> bool:
    """Does this browser hold the study's cookie whose hash is `cookie_hash`? (constant time)"""
    secret = secret_in(cookies, study_id)
    return secret is not None and hmac.compare_digest(hash_secret(secret), cookie_hash)


def by_cookie(db: Session, study_id: str, cookies: Mapping[str, str]) -> m.Participant | None:
    """The participant of this browser in the study, or None."""
    secret = secret_in(cookies, study_id)
    if secret is None:
        return None
    p = db.scalar(select(m.Participant).where(m.Participant.cookie_hash == hash_secret(secret)))
    return p if p is not None and p.study_id == study_id else None


def by_external_id(db: Session, study_id: str, external_id: str) -> m.Participant | None:
    return db.scalar(select(m.Participant).where(m.Participant.study_id == study_id,
                                                 m.Participant.external_id == external_id))


def new_code() -> str:
    return "".join(secrets.choice(CODE_ALPHABET) for _ in range(8))


def resume_with_code(db: Session, study: LoadedStudy, p: m.Participant, code: str, now: datetime) -> str | None:
    """A new cookie secret for another browser of `p` if `code` is p's resume code, else None."""
    given = code.strip().upper().replace("-", "").replace(" ", "")
    if not p.resume_code or not hmac.compare_digest(given.encode(), p.resume_code.encode()):
        log(db, p, "resume_refused", now)
        return None
    secret = secrets.token_urlsafe(32)
    p.cookie_hash = hash_secret(secret)
    log(db, p, "resumed", now, detail={"via": "resume code"})
    return secret          # (the caller marks p as seen: app/services/presence.py)


def reissue_resume_code(db: Session, p: m.Participant, now: datetime) -> str:
    """A new resume code (the researcher hands it to a participant who lost theirs)."""
    p.resume_code = new_code()
    log(db, p, "resume_code_reissued", now)
    return p.resume_code


def consent(db: Session, study: LoadedStudy, who: Identity, now: datetime,
            user_agent: str | None = None, pilot: bool = False) -> tuple[m.Participant, str, bool]:
    """Join the study (or resume: the same id never starts twice). Returns (participant,
    new cookie secret, resumed). Resuming issues a new secret: the newest browser holds it."""
    secret = secrets.token_urlsafe(32)
    existing = by_external_id(db, study.id, who.external_id) if who.external_id else None
    if existing is not None:
        existing.cookie_hash = hash_secret(secret)
        log(db, existing, "resumed", now, detail={"via": "entry link"})
        return existing, secret, True       # (the caller marks it as seen: app/services/presence.py)
    external = who.external_id or f"anon-{secrets.token_hex(8)}"
    p = m.Participant(study_id=study.id, external_id=external, id_source=who.source,
                      prolific_study_id=who.prolific_study_id, prolific_session_id=who.prolific_session_id,
                      cookie_hash=hash_secret(secret), state=m.CONSENTED,
                      completion_code=study.definition.completion.code or new_code(),
                      consented_at=now, last_seen_at=now, user_agent=(user_agent or "")[:400] or None,
                      resume_code=new_code(), pilot=pilot)
    db.add(p)
    db.flush()
    log(db, p, "consented", now, detail={"pilot": True} if pilot else None)
    return p, secret, False


def refuse(db: Session, study: LoadedStudy, now: datetime) -> None:
    """A declined consent: only the fact and the time are stored."""
    db.add(m.Refusal(study_id=study.id, at=now))


def log(db: Session, p: m.Participant | None, kind: str, now: datetime, study_id: str | None = None,
        play: m.Play | None = None, client_ms: float | None = None, detail: dict | None = None) -> None:
    db.add(m.Event(study_id=study_id or p.study_id, participant_id=p.id if p else None,
                   play_id=play.id if play else None, kind=kind, at=now, client_ms=client_ms, detail=detail))


def require_active(p: m.Participant) -> None:
    if p.state == m.WITHDRAWN:
        raise ApiError(409, "withdrawn", "you have withdrawn from this study")
    if p.state == m.FINISHED:
        raise ApiError(409, "finished", "you have finished this study")


def pilot_token_ok(db: Session, study: LoadedStudy, token: str | None) -> bool:
    row = db.get(m.Study, study.id)
    return bool(token and row is not None and row.pilot_token
                and hmac.compare_digest(token.encode(), row.pilot_token.encode()))


# -- the study's options before and after the games (issue 12) ----------------------------------

DEVICE_NUMBERS = ("viewport_w", "viewport_h", "screen_w", "screen_h", "pixel_ratio", "touch_points")
DEVICE_TEXT = ("pointer", "orientation")
DEVICE_FLAGS = ("any_fine_pointer", "hover")


def device_problems(study: LoadedStudy, d: dict) -> list[str]:
    """What the study's device rules find wrong with a device report (empty: it meets them)."""
    rules, out = study.definition.device, []
    w, h = d.get("viewport_w"), d.get("viewport_h")
    if rules.min_width and (not isinstance(w, (int, float)) or w < rules.min_width):
        out.append("narrow")
    if rules.min_height and (not isinstance(h, (int, float)) or h < rules.min_height):
        out.append("short")
    if not rules.touch and not d.get("any_fine_pointer"):
        out.append("touch")
    return out


def record_device(db: Session, study: LoadedStudy, p: m.Participant, detail: dict | None, now: datetime) -> dict:
    """The page's device report: kept on the participant (the latest) with the server's verdict,
    and logged as an event `device`."""
    d = detail or {}
    report = {k: d[k] for k in DEVICE_NUMBERS if isinstance(d.get(k), (int, float)) and not isinstance(d.get(k), bool)}
    report.update({k: str(d[k])[:40] for k in DEVICE_TEXT if isinstance(d.get(k), str)})
    report.update({k: d[k] for k in DEVICE_FLAGS if isinstance(d.get(k), bool)})
    problems = device_problems(study, report)
    p.device = {**report, "ok": not problems, "problems": problems, "at": now.isoformat()}
    log(db, p, "device", now, detail={**report, "ok": not problems, "problems": ",".join(problems)})
    return p.device


def device_ok(study: LoadedStudy, p: m.Participant) -> bool | None:
    """Does the participant's device meet the study's rules? None: not reported yet."""
    if not study.definition.device.has_rules:
        return True
    if not p.device:
        return None
    return not device_problems(study, p.device)


def not_ready(study: LoadedStudy, p: m.Participant) -> str | None:
    """What a participant who has just consented must still do before the games: "device" (the
    device rules are not met or not checked), "comprehension" (the check is not passed), or None."""
    if p.state != m.CONSENTED:
        return None
    if not device_ok(study, p):
        return "device"
    if study.definition.comprehension.enabled and p.comprehension_at is None:
        return "comprehension"
    return None


def require_ready(study: LoadedStudy, p: m.Participant) -> None:
    what = not_ready(study, p)
    if what == "device":
        raise ApiError(409, "device_not_suitable", "this device does not meet the study's requirements")
    if what == "comprehension":
        raise ApiError(409, "comprehension_needed", "answer the questions after the instructions first")


def check_comprehension(db: Session, study: LoadedStudy, p: m.Participant, answers: list[str | None],
                        now: datetime) -> bool:
    """Mark the comprehension check passed if every answer is right; log the attempt either way."""
    qs = study.definition.comprehension.questions
    wrong = [i for i, q in enumerate(qs) if (answers[i] if i < len(answers) else None) != q.answer]
    if wrong:
        log(db, p, "comprehension_failed", now, detail={"wrong": ",".join(str(i + 1) for i in wrong),
                                                        **{f"q{i + 1}": (answers[i] or "")[:200]
                                                           for i in range(len(qs)) if i < len(answers)}})
        return False
    if p.comprehension_at is None:
        p.comprehension_at = now
    log(db, p, "comprehension_passed", now)
    return True


def save_questionnaire(db: Session, p: m.Participant, answers: dict[str, str | None], now: datetime) -> None:
    p.questionnaire = answers
    p.questionnaire_at = now
    log(db, p, "questionnaire_done", now, detail={"answered": sum(v not in (None, "") for v in answers.values())})


def scored_slots(p: m.Participant) -> list[m.Play]:
    """The participant's scored games in the order given (assigned, being played or finished; a
    game given back after a long absence is no longer theirs): "Game k of n" counts these."""
    return scored_of(p.plays)


def scored_of(plays):
    """`scored_slots` of a participant's plays as any rows with practice, status and ordinal
    (ORM objects, or the Core rows of app/services/next_move.py)."""
    return sorted((x for x in plays if not x.practice and x.status != m.RELEASED), key=lambda x: x.ordinal)


def after_play(db: Session, p: m.Participant, now: datetime) -> None:
    """Finish the participant once every scored game is played."""
    if p.state != m.PLAYING:
        return
    scored = scored_slots(p)
    if scored and all(x.status == m.DONE for x in scored):
        p.state, p.finished_at = m.FINISHED, now
        log(db, p, "finished", now)


def abandoned_before(study: LoadedStudy, now: datetime) -> datetime:
    return now - timedelta(minutes=study.definition.assignment.release_after_min)
