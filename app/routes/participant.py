"""Participant pages: entry link, consent, instructions, the game page, the end page."""

from __future__ import annotations

from datetime import datetime

from fastapi import APIRouter, Depends, Request
from fastapi.responses import HTMLResponse, RedirectResponse, Response
from sqlalchemy.orm import Session

from app import models as m
from app.deps import get_db, now
from app.services import participants as pp
from app.services.studies import LoadedStudy

router = APIRouter()
COOKIE_DAYS = 30


def render(request: Request, name: str, status: int = 200, **ctx) -> HTMLResponse:
    return request.app.state.templates.TemplateResponse(request, name, ctx, status_code=status)


def message(request: Request, title: str, text: str, status: int = 200, study: LoadedStudy | None = None):
    return render(request, "message.html", status, title=title, text=text, study=study)


def page_study(request: Request, study_id: str) -> LoadedStudy | HTMLResponse:
    s = request.app.state.studies.get(study_id)
    if s is None:
        return message(request, "Study not found", f"There is no study called “{study_id}” here. "
                       "Please check the link you were given.", 404)
    return s


def set_cookie(request: Request, resp: Response, s: LoadedStudy, secret: str) -> None:
    resp.set_cookie(pp.cookie_name(s.id), secret, max_age=COOKIE_DAYS * 86400, httponly=True,
                    samesite="lax", secure=request.app.state.settings.cookie_secure, path="/")


def where_next(s: LoadedStudy, p: m.Participant) -> str:
    if p.state == m.FINISHED:
        return f"/s/{s.id}/done"
    if p.state == m.WITHDRAWN:
        return f"/s/{s.id}/withdrawn"
    if p.state == m.CONSENTED:
        return f"/s/{s.id}/instructions"
    return f"/s/{s.id}/play"


def current_participant(request: Request, db: Session, s: LoadedStudy, t: datetime) -> m.Participant | None:
    p = pp.by_cookie(db, s.id, request.cookies.get(pp.cookie_name(s.id)))
    if p is not None:
        pp.touch(db, s, p, t)
        db.commit()
    return p


@router.get("/", response_class=HTMLResponse)
def index(request: Request):
    studies = list(request.app.state.studies.values())
    if len(studies) == 1:
        return RedirectResponse(f"/s/{studies[0].id}", 303)
    return render(request, "index.html", studies=studies)


@router.get("/s/{study_id}", response_class=HTMLResponse)
def entry(study_id: str, request: Request, db: Session = Depends(get_db), t: datetime = Depends(now)):
    s = page_study(request, study_id)
    if isinstance(s, Response):
        return s
    try:
        who = pp.identity_from(request.query_params)
    except ValueError as e:
        return message(request, "This link is not valid", f"{e}. Please use the link you were given.", 400, s)
    p = current_participant(request, db, s, t)
    if p is not None and (who.external_id is None or who.external_id == p.external_id):
        return RedirectResponse(where_next(s, p), 303)
    if who.external_id is not None:
        known = pp.by_external_id(db, s.id, who.external_id)
        if known is not None:       # the same id never starts twice: it resumes, in this browser now
            known, secret, _ = pp.consent(db, s, who, t, request.headers.get("user-agent"))
            db.commit()
            resp = RedirectResponse(where_next(s, known), 303)
            set_cookie(request, resp, s, secret)
            return resp
    row = db.get(m.Study, s.id)
    if row is not None and not row.is_open:
        return message(request, "This study is closed", "This study is not taking new participants. "
                       "Thank you for your interest.", 200, s)
    return render(request, "consent.html", study=s, identity=who.form_fields())


@router.post("/s/{study_id}/consent", response_class=HTMLResponse)
async def consent(study_id: str, request: Request, db: Session = Depends(get_db), t: datetime = Depends(now)):
    s = page_study(request, study_id)
    if isinstance(s, Response):
        return s
    form = await request.form()
    decision = form.get("decision")
    if decision not in ("accept", "decline"):
        return message(request, "Please choose", "Please go back and choose whether you agree to take part.", 400, s)
    if decision == "decline":
        pp.refuse(db, s, t)
        db.commit()
        return render(request, "declined.html", study=s)
    try:
        who = pp.identity_from(form)
    except ValueError as e:
        return message(request, "This link is not valid", f"{e}. Please use the link you were given.", 400, s)
    row = db.get(m.Study, s.id)
    if row is not None and not row.is_open and (who.external_id is None
                                                  or pp.by_external_id(db, s.id, who.external_id) is None):
        return message(request, "This study is closed", "This study is not taking new participants.", 200, s)
    p, secret, _ = pp.consent(db, s, who, t, request.headers.get("user-agent"))
    db.commit()
    resp = RedirectResponse(where_next(s, p), 303)
    set_cookie(request, resp, s, secret)
    return resp


def _page(request: Request, study_id: str, db: Session, t: datetime, template: str, **ctx):
    s = page_study(request, study_id)
    if isinstance(s, Response):
        return s
    p = current_participant(request, db, s, t)
    if p is None:
        return RedirectResponse(f"/s/{s.id}", 303)
    if p.state in (m.FINISHED, m.WITHDRAWN):
        return RedirectResponse(where_next(s, p), 303)
    return render(request, template, study=s, participant=p, **ctx)


@router.get("/s/{study_id}/instructions", response_class=HTMLResponse)
def instructions(study_id: str, request: Request, db: Session = Depends(get_db), t: datetime = Depends(now)):
    return _page(request, study_id, db, t, "instructions.html")


@router.get("/s/{study_id}/play", response_class=HTMLResponse)
def play(study_id: str, request: Request, db: Session = Depends(get_db), t: datetime = Depends(now)):
    return _page(request, study_id, db, t, "play.html")


@router.get("/s/{study_id}/done", response_class=HTMLResponse)
def done(study_id: str, request: Request, db: Session = Depends(get_db), t: datetime = Depends(now)):
    s = page_study(request, study_id)
    if isinstance(s, Response):
        return s
    p = current_participant(request, db, s, t)
    if p is None:
        return RedirectResponse(f"/s/{s.id}", 303)
    if p.state != m.FINISHED:
        return RedirectResponse(where_next(s, p), 303)
    url = s.definition.completion.redirect_url.replace("{code}", p.completion_code)
    return render(request, "done.html", study=s, participant=p, redirect_url=url)


@router.post("/s/{study_id}/withdraw", response_class=HTMLResponse)
def withdraw(study_id: str, request: Request, db: Session = Depends(get_db), t: datetime = Depends(now)):
    s = page_study(request, study_id)
    if isinstance(s, Response):
        return s
    p = current_participant(request, db, s, t)
    if p is None:
        return RedirectResponse(f"/s/{s.id}", 303)
    pp.withdraw(db, p, t)
    db.commit()
    return RedirectResponse(where_next(s, p), 303)


@router.get("/s/{study_id}/withdrawn", response_class=HTMLResponse)
def withdrawn(study_id: str, request: Request, db: Session = Depends(get_db), t: datetime = Depends(now)):
    s = page_study(request, study_id)
    if isinstance(s, Response):
        return s
    p = current_participant(request, db, s, t)
    if p is None or p.state != m.WITHDRAWN:
        return RedirectResponse(f"/s/{s.id}", 303)
    return message(request, "You have withdrawn", "You have left the study. Thank you for your time. "
                   "You can close this page.", 200, s)
