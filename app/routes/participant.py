"""Participant pages: entry link, consent, resuming in another browser, instructions, the
device page, the comprehension check, the game page, the questionnaire, the end page,
withdrawal. Handlers are plain functions (thread pool, never the event
loop): forms are parsed by FastAPI before the handler runs; each handler calls one use case of
app/services/entry.py and renders what it says."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Form, Request
from fastapi.responses import HTMLResponse, RedirectResponse, Response

from app import models as m
from app.deps import AppState, Now
from app.services import entry, survey
from app.services import participants as pp
from app.services.studies import LoadedStudy

router = APIRouter()
COOKIE_DAYS = 30
ID_FIELDS = ("PROLIFIC_PID", "STUDY_ID", "SESSION_ID", "participant")
OptionalField = Annotated[str | None, Form(max_length=200)]
TextField = Annotated[str | None, Form(max_length=survey.MAX_TEXT + 200)]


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
            SESSION_ID: OptionalField = None, participant: OptionalField = None,  # noqa: N803
            pilot: OptionalField = None):
    s = page_study(request, study_id)
    if isinstance(s, Response):
        return s
    form = form_of(decision=decision, PROLIFIC_PID=PROLIFIC_PID, STUDY_ID=STUDY_ID, SESSION_ID=SESSION_ID,
                   participant=participant, pilot=pilot)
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
def instructions(study_id: str, request: Request, app: AppState, t: Now, check: str | None = None):
    s = page_study(request, study_id)
    if isinstance(s, Response):
        return s
    out = entry.page(app.db, s, request.cookies, t, not_while_playing=True)
    if out.participant is None:
        return show(request, s, out)
    p = out.participant
    check_due = s.definition.comprehension.enabled and p.comprehension_at is None and p.state == m.CONSENTED
    nxt = f"/s/{s.id}/check" if check_due else f"/s/{s.id}/play"
    d = s.definition.device
    report = p.state == m.CONSENTED and (d.record or d.has_rules)
    return render(request, "instructions.html", study=s, participant=p, next_url=nxt, check_again=check == "again",
                  device=d if report else None)


@router.get("/s/{study_id}/play", response_class=HTMLResponse)
def play(study_id: str, request: Request, app: AppState, t: Now):
    s = page_study(request, study_id)
    if isinstance(s, Response):
        return s
    return show(request, s, entry.play_page(app.db, s, request.cookies, t), "play.html")


@router.get("/s/{study_id}/device", response_class=HTMLResponse)
def device(study_id: str, request: Request, app: AppState, t: Now):
    """The polite page for a screen or pointer that does not meet the study's rules."""
    s = page_study(request, study_id)
    if isinstance(s, Response):
        return s
    out = entry.device_page(app.db, s, request.cookies, t)
    if out.participant is None:
        return show(request, s, out)
    problems = (out.participant.device or {}).get("problems") or []
    return render(request, "device.html", study=s, participant=out.participant, rules=s.definition.device,
                  problems=problems, report=out.participant.device or {})


@router.get("/s/{study_id}/check", response_class=HTMLResponse)
def comprehension_page(study_id: str, request: Request, app: AppState, t: Now):
    s = page_study(request, study_id)
    if isinstance(s, Response):
        return s
    out = entry.comprehension_page(app.db, s, request.cookies, t)
    if out.participant is None:
        return show(request, s, out)
    return render(request, "check.html", study=s, questions=s.definition.comprehension.questions)


@router.post("/s/{study_id}/check", response_class=HTMLResponse)
def comprehension(study_id: str, request: Request, app: AppState, t: Now, q1: OptionalField = None,
                  q2: OptionalField = None, q3: OptionalField = None, q4: OptionalField = None,
                  q5: OptionalField = None):
    s = page_study(request, study_id)
    if isinstance(s, Response):
        return s
    return show(request, s, entry.comprehension(app.db, s, request.cookies, [q1, q2, q3, q4, q5], t))


def _questionnaire(request: Request, s: LoadedStudy, answers=None, problems=None, status: int = 200):
    return render(request, "questionnaire.html", status, study=s, section=s.definition.questionnaire,
                  questions=survey.asked(s.definition.questionnaire), answers=answers or {}, problems=problems or {})


@router.get("/s/{study_id}/questionnaire", response_class=HTMLResponse)
def questionnaire_page(study_id: str, request: Request, app: AppState, t: Now):
    s = page_study(request, study_id)
    if isinstance(s, Response):
        return s
    out = entry.questionnaire_page(app.db, s, request.cookies, t)
    if out.participant is None:
        return show(request, s, out)
    return _questionnaire(request, s)


@router.post("/s/{study_id}/questionnaire", response_class=HTMLResponse)
def questionnaire(study_id: str, request: Request, app: AppState, t: Now, age: OptionalField = None,
                  gender: OptionalField = None, maps: OptionalField = None, aerial: OptionalField = None,
                  games: OptionalField = None, comments: TextField = None):
    s = page_study(request, study_id)
    if isinstance(s, Response):
        return s
    form = {"age": age, "gender": gender, "maps": maps, "aerial": aerial, "games": games, "comments": comments}
    out, problems = entry.questionnaire(app.db, s, request.cookies, form, t)
    if out.participant is not None:
        return _questionnaire(request, s, {k: v or "" for k, v in form.items()}, problems, out.status)
    return show(request, s, out)


@router.get("/s/{study_id}/done", response_class=HTMLResponse)
def done(study_id: str, request: Request, app: AppState, t: Now):
    s = page_study(request, study_id)
    if isinstance(s, Response):
        return s
    out = entry.done_page(app.db, s, request.cookies, t)
    if out.participant is None:
        return show(request, s, out)
    p = out.participant
    c = s.definition.completion
    url = c.redirect_url.replace("{code}", p.completion_code)
    return render(request, "done.html", study=s, participant=p, redirect_url=url,
                  auto_redirect=bool(url) and c.auto_redirect, delay=c.redirect_delay_s)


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
