"""Participant pages: entry link, consent, resuming in another browser, instructions, the game
page, the end page, withdrawal. Handlers are plain functions (thread pool, never the event
loop): forms are parsed by FastAPI before the handler runs; each handler calls one use case of
app/services/entry.py and renders what it says."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Form, Request
from fastapi.responses import HTMLResponse, RedirectResponse, Response

from app import models as m
from app.deps import AppState, Now
from app.services import entry
from app.services import participants as pp
from app.services.studies import LoadedStudy

router = APIRouter()
COOKIE_DAYS = 30
ID_FIELDS = ("PROLIFIC_PID", "STUDY_ID", "SESSION_ID", "participant")
OptionalField = Annotated[str | None, Form(max_length=200)]


def render(request: Request, name: str, status: int = 200, **ctx) -> HTMLResponse:
    return request.app.state.services.templates.TemplateResponse(request, name, ctx, status_code=status)


def message(request: Request, title: str, text: str, status: int = 200, study: LoadedStudy | None = None):
    return render(request, "message.html", status, title=title, text=text, study=study)


def page_study(request: Request, study_id: str) -> LoadedStudy | HTMLResponse:
    s = request.app.state.services.studies.get(study_id)
    if s is None:
        return message(request, "Study not found", f"There is no study called “{study_id}” here. "
                       "Please check the link you were given.", 404)
    return s


def show(request: Request, s: LoadedStudy, out: entry.Outcome, template: str | None = None) -> Response:
    """The response for a use case's outcome (a redirect, maybe with the new cookie, or a page)."""
    if out.url is not None:
        resp = RedirectResponse(out.url, 303)
        if out.cookie is not None:
            resp.set_cookie(pp.cookie_name(s.id), out.cookie, max_age=COOKIE_DAYS * 86400, httponly=True,
                            samesite="lax", secure=request.app.state.services.settings.cookie_secure, path="/")
        return resp
    if out.page == "invalid":
        return message(request, out.title, out.text, out.status, s)
    if out.page == "closed":
        return message(request, "This study is closed", "This study is not taking new participants. "
                       "Thank you for your interest.", 200, s)
    if out.page == "declined":
        return render(request, "declined.html", study=s)
    if out.page == "consent":
        return render(request, "consent.html", study=s, identity=out.identity)
    if out.page == "resume":
        return render(request, "resume.html", out.status, study=s, identity=out.identity, error=out.text or None)
    return render(request, template, study=s, participant=out.participant)


def form_of(**fields) -> dict[str, str]:
    return {k: v for k, v in fields.items() if v is not None}


@router.get("/", response_class=HTMLResponse)
def index(request: Request, app: AppState):
    studies = list(app.studies.values())
    if len(studies) == 1:
        return RedirectResponse(f"/s/{studies[0].id}", 303)
    return render(request, "index.html", studies=studies)


@router.get("/s/{study_id}", response_class=HTMLResponse)
def entry_link(study_id: str, request: Request, app: AppState, t: Now):
    s = page_study(request, study_id)
    if isinstance(s, Response):
        return s
    return show(request, s, entry.entry(app.db, s, request.cookies, request.query_params, t))


@router.post("/s/{study_id}/consent", response_class=HTMLResponse)
def consent(study_id: str, request: Request, app: AppState, t: Now, decision: OptionalField = None,
            PROLIFIC_PID: OptionalField = None, STUDY_ID: OptionalField = None,   # noqa: N803 - Prolific's names
            SESSION_ID: OptionalField = None, participant: OptionalField = None):  # noqa: N803
    s = page_study(request, study_id)
    if isinstance(s, Response):
        return s
    form = form_of(decision=decision, PROLIFIC_PID=PROLIFIC_PID, STUDY_ID=STUDY_ID, SESSION_ID=SESSION_ID,
                   participant=participant)
    return show(request, s, entry.consent(app.db, s, request.cookies, form, t, request.headers.get("user-agent")))


@router.post("/s/{study_id}/resume", response_class=HTMLResponse)
def resume(study_id: str, request: Request, app: AppState, t: Now, resume_code: OptionalField = None,
           PROLIFIC_PID: OptionalField = None, STUDY_ID: OptionalField = None,   # noqa: N803
           SESSION_ID: OptionalField = None, participant: OptionalField = None):  # noqa: N803
    s = page_study(request, study_id)
    if isinstance(s, Response):
        return s
    form = form_of(resume_code=resume_code or "", PROLIFIC_PID=PROLIFIC_PID, STUDY_ID=STUDY_ID,
                   SESSION_ID=SESSION_ID, participant=participant)
    return show(request, s, entry.resume(app.db, s, form, t))


def _page(request: Request, study_id: str, app, t, template: str, want: str | None = None):
    s = page_study(request, study_id)
    if isinstance(s, Response):
        return s
    return show(request, s, entry.page(app.db, s, request.cookies, t, want), template)


@router.get("/s/{study_id}/instructions", response_class=HTMLResponse)
def instructions(study_id: str, request: Request, app: AppState, t: Now):
    return _page(request, study_id, app, t, "instructions.html")


@router.get("/s/{study_id}/play", response_class=HTMLResponse)
def play(study_id: str, request: Request, app: AppState, t: Now):
    return _page(request, study_id, app, t, "play.html")


@router.get("/s/{study_id}/done", response_class=HTMLResponse)
def done(study_id: str, request: Request, app: AppState, t: Now):
    s = page_study(request, study_id)
    if isinstance(s, Response):
        return s
    out = entry.page(app.db, s, request.cookies, t, m.FINISHED)
    if out.participant is None:
        return show(request, s, out)
    p = out.participant
    url = s.definition.completion.redirect_url.replace("{code}", p.completion_code)
    return render(request, "done.html", study=s, participant=p, redirect_url=url)


@router.post("/s/{study_id}/withdraw", response_class=HTMLResponse)
def withdraw(study_id: str, request: Request, app: AppState, t: Now):
    s = page_study(request, study_id)
    if isinstance(s, Response):
        return s
    return show(request, s, entry.withdraw(app.db, s, request.cookies, t))


@router.get("/s/{study_id}/withdrawn", response_class=HTMLResponse)
def withdrawn(study_id: str, request: Request, app: AppState, t: Now):
    s = page_study(request, study_id)
    if isinstance(s, Response):
        return s
    out = entry.page(app.db, s, request.cookies, t, m.WITHDRAWN)
    if out.participant is None:
        return show(request, s, out)
    return message(request, "You have withdrawn", "You have left the study. Thank you for your time. "
                   "You can close this page.", 200, s)
