"""The researcher area (/researcher): login, live progress, participants (withdraw, delete),
games and replays, the comparison with the agents, exports. Every route needs the researcher's
session; every form carries its CSRF token."""

from __future__ import annotations

import secrets
import tempfile
from datetime import datetime
from pathlib import Path
from urllib.parse import urlencode

from fastapi import APIRouter, Depends, Request
from fastapi.responses import HTMLResponse, JSONResponse, RedirectResponse, Response
from sqlalchemy import select
from sqlalchemy.orm import Session

from app import models as m
from app.deps import get_db, now
from app.errors import ApiError, not_found
from app.researcher_deps import PageError, checked_form, researcher, rstudy
from app.services import agent_runner as ar
from app.services import exports as ex
from app.services import replay as rp
from app.services import researcher as rs
from app.services import researcher_auth as auth
from app.services import statistics as stats
from app.services.images import to_png
from app.services.records import trajectory
from app.services.studies import LoadedStudy
from model.env.patches import BLACK, patch_at

router = APIRouter(prefix="/researcher")
OUTCOMES = ("success", "out_of_moves", "timeout")
FIGURES = ("success-by-difficulty.png",)
MAX_RESAMPLES = 20000


def render(request: Request, name: str, session: m.ResearcherSession | None, status: int = 200, **ctx) -> HTMLResponse:
    ctx.setdefault("studies", list(request.app.state.studies.values()))
    return request.app.state.templates.TemplateResponse(
        request, f"researcher/{name}", {"rsession": session, **ctx}, status_code=status)


def back(url: str, **params) -> RedirectResponse:
    return RedirectResponse(url + (f"?{urlencode(params)}" if params else ""), 303)


# -- login ---------------------------------------------------------------------------------------

def _safe_next(url: str | None) -> str:
    return url if url and url.startswith("/researcher") and not url.startswith("//") and "\\" not in url \
        else "/researcher"


def _login_page(request: Request, next_url: str, error: str | None = None, status: int = 200) -> HTMLResponse:
    token = secrets.token_urlsafe(24)
    resp = render(request, "login.html", None, status, next_url=_safe_next(next_url), login_token=token, error=error,
                  user=request.app.state.settings.researcher_user)
    resp.set_cookie(auth.LOGIN_COOKIE, token, max_age=3600, httponly=True, samesite="strict",
                    secure=request.app.state.settings.cookie_secure, path="/researcher/login")
    return resp


@router.get("/login", response_class=HTMLResponse)
def login_page(request: Request, next: str = "/researcher"):
    return _login_page(request, next)


@router.post("/login", response_class=HTMLResponse)
async def login(request: Request, db: Session = Depends(get_db), t: datetime = Depends(now)):
    form = await request.form()
    next_url = _safe_next(form.get("next"))
    cookie, field = request.cookies.get(auth.LOGIN_COOKIE), form.get("login_token")
    if not cookie or not field or not secrets.compare_digest(cookie, str(field)):
        return _login_page(request, next_url, "The login form had expired. Please try again.", 403)
    client = request.client.host if request.client else "?"
    limiter: auth.FailedLogins = request.app.state.failed_logins
    if limiter.blocked(client):
        return _login_page(request, next_url, "Too many failed attempts. Wait a few minutes and try again.", 429)
    secret = auth.login(db, request.app.state.researcher_credentials, request.app.state.settings,
                        str(form.get("username", "")), str(form.get("password", "")), t)
    if secret is None:
        limiter.failed(client)
        return _login_page(request, next_url, "Wrong user name or password.", 401)
    limiter.succeeded(client)
    db.commit()
    resp = RedirectResponse(next_url, 303)
    resp.set_cookie(auth.COOKIE, secret, httponly=True, samesite="strict", path="/researcher",
                    secure=request.app.state.settings.cookie_secure,
                    max_age=int(request.app.state.settings.researcher_session_hours * 3600))
    resp.delete_cookie(auth.LOGIN_COOKIE, path="/researcher/login")
    return resp


@router.post("/logout")
async def logout(request: Request, s: m.ResearcherSession = Depends(researcher), db: Session = Depends(get_db)):
    await checked_form(request, s)
    auth.logout(db, request.cookies.get(auth.COOKIE))
    db.commit()
    resp = RedirectResponse("/researcher/login", 303)
    resp.delete_cookie(auth.COOKIE, path="/researcher")
    return resp


# -- overview and progress -------------------------------------------------------------------------

def _agents_status(db: Session, request: Request, st: LoadedStudy) -> list[dict]:
    return rs.agents_status(db, request.app.state.runner, st)


@router.get("", response_class=HTMLResponse)
def dashboard(request: Request, s: m.ResearcherSession = Depends(researcher), db: Session = Depends(get_db),
              t: datetime = Depends(now)):
    rows = [(st, rs.progress(db, st, t)) for st in request.app.state.studies.values()]
    return render(request, "dashboard.html", s, rows=rows)


@router.get("/api/studies/{study_id}/progress")
def progress_api(request: Request, st: LoadedStudy = Depends(rstudy), s: m.ResearcherSession = Depends(researcher),
                 db: Session = Depends(get_db), t: datetime = Depends(now)):
    return {**rs.progress(db, st, t), "agents": _agents_status(db, request, st)}


@router.get("/studies/{study_id}", response_class=HTMLResponse)
def study_page(request: Request, st: LoadedStudy = Depends(rstudy), s: m.ResearcherSession = Depends(researcher),
               db: Session = Depends(get_db), t: datetime = Depends(now), done: str | None = None):
    return render(request, "study.html", s, st=st, progress=rs.progress(db, st, t),
                  participants=rs.participant_lines(db, st, t), agents=_agents_status(db, request, st), done=done,
                  states=m.PARTICIPANT_STATES)


@router.post("/studies/{study_id}/open")
async def open_study(request: Request, st: LoadedStudy = Depends(rstudy), s: m.ResearcherSession = Depends(researcher),
                     db: Session = Depends(get_db), t: datetime = Depends(now)):
    form = await checked_form(request, s)
    rs.set_open(db, st.id, form.get("open") == "1", t)
    db.commit()
    return back(f"/researcher/studies/{st.id}", done="opened" if form.get("open") == "1" else "closed")


# -- participants ----------------------------------------------------------------------------------

def _participant(db: Session, st: LoadedStudy, pid: int) -> m.Participant:
    p = rs.get_participant(db, st, pid)
    if p is None:
        raise PageError(404, "No such participant", f"Study {st.id!r} has no participant #{pid} (deleted?).")
    return p


@router.get("/studies/{study_id}/participants/{pid}", response_class=HTMLResponse)
def participant_page(request: Request, pid: int, st: LoadedStudy = Depends(rstudy),
                     s: m.ResearcherSession = Depends(researcher), db: Session = Depends(get_db),
                     t: datetime = Depends(now), done: str | None = None):
    p = _participant(db, st, pid)
    plays = sorted(p.plays, key=lambda x: x.ordinal)
    events = db.scalars(select(m.Event).where(m.Event.participant_id == p.id).order_by(m.Event.id)).all()
    return render(request, "participant.html", s, st=st, p=p, line=rs.participant_line(p, t), plays=plays,
                  events=events, done=done, time_used=stats.time_used_s)


@router.post("/studies/{study_id}/participants/{pid}/withdraw")
async def withdraw_participant(request: Request, pid: int, st: LoadedStudy = Depends(rstudy),
                               s: m.ResearcherSession = Depends(researcher), db: Session = Depends(get_db),
                               t: datetime = Depends(now)):
    await checked_form(request, s)
    p = _participant(db, st, pid)
    changed = rs.withdraw(db, p, t)
    db.commit()
    return back(f"/researcher/studies/{st.id}/participants/{pid}", done="withdrawn" if changed else "already")


@router.get("/studies/{study_id}/participants/{pid}/delete", response_class=HTMLResponse)
def confirm_delete(request: Request, pid: int, st: LoadedStudy = Depends(rstudy),
                   s: m.ResearcherSession = Depends(researcher), db: Session = Depends(get_db), error: str | None = None):
    p = _participant(db, st, pid)
    n_moves = sum(len(x.moves) for x in p.plays)
    n_events = len(db.scalars(select(m.Event.id).where(m.Event.participant_id == p.id)).all())
    return render(request, "delete.html", s, st=st, p=p, n_plays=len(p.plays), n_moves=n_moves, n_events=n_events,
                  error=error)


@router.post("/studies/{study_id}/participants/{pid}/delete")
async def delete_participant(request: Request, pid: int, st: LoadedStudy = Depends(rstudy),
                             s: m.ResearcherSession = Depends(researcher), db: Session = Depends(get_db),
                             t: datetime = Depends(now)):
    form = await checked_form(request, s)
    p = _participant(db, st, pid)
    if form.get("confirm", "").strip() != p.external_id:
        return back(f"/researcher/studies/{st.id}/participants/{pid}/delete",
                    error="Type the participant's id exactly to confirm.")
    counts = rs.delete_participant(db, p, t)
    db.commit()
    return back(f"/researcher/studies/{st.id}", done=f"deleted participant #{pid}: {counts['plays']} games, "
                                                     f"{counts['moves']} moves, {counts['events']} events")


# -- games and replays -------------------------------------------------------------------------------

@router.get("/studies/{study_id}/games", response_class=HTMLResponse)
def games_page(request: Request, st: LoadedStudy = Depends(rstudy), s: m.ResearcherSession = Depends(researcher),
               db: Session = Depends(get_db), difficulty: str = "", outcome: str = "", participant: str = "",
               practice: str = ""):
    q = (select(m.Play).join(m.Participant, m.Play.participant_id == m.Participant.id)
         .where(m.Play.study_id == st.id, m.Play.actor_kind == m.HUMAN, m.Play.status == m.DONE)
         .order_by(m.Play.id))
    if practice != "1":
        q = q.where(m.Play.practice.is_(False))
    if outcome in OUTCOMES:
        q = q.where(m.Play.outcome == outcome)
    if participant:
        q = q.where(m.Play.actor == participant)
    plays = [p for p in db.scalars(q) if not difficulty.isdigit() or p.game.difficulty == int(difficulty)]
    names = ar.agent_names(db, st)
    by_agent = {n: ar.stored_plays(db, n, {p.game_key for p in plays}) for n in names}
    people = db.scalars(select(m.Participant.external_id).where(m.Participant.study_id == st.id)
                        .order_by(m.Participant.external_id)).all()
    ds = sorted(st.scored_pool)
    return render(request, "games.html", s, st=st, plays=plays, names=names, by_agent=by_agent, people=people,
                  difficulties=ds, outcomes=OUTCOMES,
                  f={"difficulty": difficulty, "outcome": outcome, "participant": participant, "practice": practice},
                  time_used=stats.time_used_s)


def _human_play(db: Session, st: LoadedStudy, play_id: int) -> m.Play:
    p = db.get(m.Play, play_id)
    if p is None or p.study_id != st.id or p.actor_kind != m.HUMAN:
        raise not_found(f"study {st.id!r} has no human game #{play_id}")
    return p


@router.get("/studies/{study_id}/replay/{play_id}", response_class=HTMLResponse)
def replay_page(request: Request, play_id: int, st: LoadedStudy = Depends(rstudy),
                s: m.ResearcherSession = Depends(researcher), db: Session = Depends(get_db), agent: str = ""):
    p = db.get(m.Play, play_id)
    if p is None or p.study_id != st.id or p.actor_kind != m.HUMAN:
        raise PageError(404, "No such game", f"Study {st.id!r} has no human game #{play_id}.")
    names = ar.agent_names(db, st)
    return render(request, "replay.html", s, st=st, play=p, names=names, agent=agent if agent in names else
                  (names[0] if names else ""))


@router.get("/api/studies/{study_id}/replay/{play_id}")
def replay_api(request: Request, play_id: int, st: LoadedStudy = Depends(rstudy),
               s: m.ResearcherSession = Depends(researcher), db: Session = Depends(get_db), agent: str = ""):
    p = _human_play(db, st, play_id)
    human = trajectory(p)
    names = ar.agent_names(db, st)
    if agent and agent not in names:
        raise not_found(f"study {st.id!r} has no agent {agent!r} (agents: {', '.join(names) or 'none'})")
    name = agent or (names[0] if names else None)
    runner: ar.AgentRunner = request.app.state.runner
    agent_traj = probe = error = None
    if name:
        db.commit()     # release the database while the worker plays (it writes the agent's game)
        try:
            agent_traj = runner.trajectory(st, name, human.game)
            if agent_traj.steps and agent_traj.steps[0].action >= 0:
                probe = runner.probe(st, name, human.game, [x.action for x in human.steps])
        except ar.ProbeError as e:
            error = f"no distribution along the human's path: {e}"
        except Exception as e:  # noqa: BLE001 - shown on the page; the replay still shows the human
            error = f"{name} could not play this game: {type(e).__name__}: {e}"
    return rp.replay_view(st, p, human, stats.time_used_s(p), agent_traj, error, probe, names, name)


def _png(data: bytes) -> Response:
    return Response(data, media_type="image/png", headers={"cache-control": "private, max-age=3600"})


@router.get("/img/{study_id}/play/{play_id}/area.png")
def area_image(play_id: int, st: LoadedStudy = Depends(rstudy), s: m.ResearcherSession = Depends(researcher),
               db: Session = Depends(get_db)):
    p = _human_play(db, st, play_id)
    area = st.dataset.areas[st.dataset.index_of(p.game.area_id)]
    return _png(to_png(area[:3]))


@router.get("/img/{study_id}/play/{play_id}/patch/{row}/{col}.png")
def patch_image(play_id: int, row: int, col: int, st: LoadedStudy = Depends(rstudy),
                s: m.ResearcherSession = Depends(researcher), db: Session = Depends(get_db)):
    p = _human_play(db, st, play_id)
    if max(abs(row), abs(col)) > 60:
        raise ApiError(422, "invalid_request", "cell out of range")
    area = st.dataset.areas[st.dataset.index_of(p.game.area_id)]
    return _png(to_png(patch_at(area, st.grid, (row, col), fill=BLACK)))


# -- the comparison ------------------------------------------------------------------------------

def _report(db: Session, st: LoadedStudy, t: datetime, resamples: int | None, seed: int | None):
    n = 2000 if resamples is None else resamples
    if not 0 <= n <= MAX_RESAMPLES:
        raise ApiError(422, "invalid_request", f"resamples must lie in 0..{MAX_RESAMPLES}")
    return stats.report(stats.load(db, st), n, 0 if seed is None else seed, t)


@router.get("/studies/{study_id}/stats", response_class=HTMLResponse)
def stats_page(request: Request, st: LoadedStudy = Depends(rstudy), s: m.ResearcherSession = Depends(researcher),
               db: Session = Depends(get_db), t: datetime = Depends(now), resamples: int | None = None,
               seed: int | None = None):
    rep = _report(db, st, t, resamples, seed)
    missing = [r for r in rep["same_games"][1:] if r["coverage"][0] < r["coverage"][1]]
    missing += [r for r in rep["eval_list"]["rows"] if r["coverage"][0] < r["coverage"][1]]
    if missing:
        db.commit()
        request.app.state.runner.ensure_study(st)     # the page reloads itself until they are in
    header, drows = stats.difficulty_rows(rep)
    q = urlencode({k: v for k, v in (("resamples", resamples), ("seed", seed)) if v is not None})
    return render(request, "stats.html", s, st=st, rep=rep, main=stats.main_rows(rep), main_header=stats.MAIN_HEADER,
                  paired=stats.paired_rows(rep), paired_header=stats.PAIRED_HEADER, d_header=header, d_rows=drows,
                  eval_rows=stats.eval_rows(rep), eval_header=stats.EVAL_HEADER, pending=bool(missing),
                  query=("?" + q) if q else "", amp=("&" + q) if q else "")


@router.get("/studies/{study_id}/report.{fmt}")
def report_file(request: Request, fmt: str, st: LoadedStudy = Depends(rstudy),
                s: m.ResearcherSession = Depends(researcher), db: Session = Depends(get_db),
                t: datetime = Depends(now), resamples: int | None = None, seed: int | None = None):
    rep = _report(db, st, t, resamples, seed)
    disp = {"content-disposition": f'attachment; filename="{st.id}-report.{fmt}"'}
    if fmt == "json":
        return JSONResponse(rep, headers=disp)
    if fmt == "md":
        return Response(stats.markdown(rep), media_type="text/markdown; charset=utf-8", headers=disp)
    raise not_found("reports are report.json or report.md")


@router.get("/studies/{study_id}/figures/{name}")
def figure(request: Request, name: str, st: LoadedStudy = Depends(rstudy), s: m.ResearcherSession = Depends(researcher),
           db: Session = Depends(get_db), t: datetime = Depends(now), seed: int | None = None, download: int = 0):
    if name not in FIGURES:
        raise not_found(f"figures are {', '.join(FIGURES)}")
    rep = _report(db, st, t, 0, seed)      # the figure needs no bootstrap
    with tempfile.TemporaryDirectory() as tmp:
        made = stats.figures(rep, Path(tmp))
        if name not in made:
            raise not_found("nothing to draw yet: no finished games")
        data = made[name].read_bytes()
    headers = {"cache-control": "no-store"}
    if download:
        headers["content-disposition"] = f'attachment; filename="{st.id}-{name}"'
    return Response(data, media_type="image/png", headers=headers)


# -- exports -------------------------------------------------------------------------------------

@router.get("/studies/{study_id}/export", response_class=HTMLResponse)
def export_page(request: Request, st: LoadedStudy = Depends(rstudy), s: m.ResearcherSession = Depends(researcher),
                db: Session = Depends(get_db)):
    return render(request, "export.html", s, st=st, files=ex.FILES, schemas=ex.SCHEMAS)


@router.get("/studies/{study_id}/export/{name}")
def export_file(request: Request, name: str, st: LoadedStudy = Depends(rstudy),
                s: m.ResearcherSession = Depends(researcher), db: Session = Depends(get_db), practice: int = 0,
                withdrawn: int = 0):
    opts = ex.ExportOptions(include_practice=bool(practice), include_withdrawn=bool(withdrawn))
    if name == "all.zip":
        files = ex.csv_files(db, st, opts)
        return Response(ex.zip_bytes(files, f"{st.id}-export"), media_type="application/zip",
                        headers={"content-disposition": f'attachment; filename="{st.id}-export.zip"'})
    if name not in ex.FILES:
        raise not_found(f"exports are {', '.join(ex.FILES)} and all.zip")
    text = ex.csv_files(db, st, opts)[name]
    return Response(text.encode("utf-8"), media_type="text/csv; charset=utf-8",
                    headers={"content-disposition": f'attachment; filename="{st.id}-{name}"'})
