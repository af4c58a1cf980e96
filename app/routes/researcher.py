"""The researcher area (/researcher): login, live progress, participants (withdraw, delete),
games and replays, the comparison with the agents, exports. Every route needs the researcher's
session; every form carries its CSRF token."""

from __future__ import annotations

import secrets
import tempfile
from datetime import datetime
from pathlib import Path
from typing import Annotated
from urllib.parse import urlencode

from fastapi import APIRouter, Form, Request
from fastapi.responses import HTMLResponse, JSONResponse, RedirectResponse, Response
from starlette.concurrency import run_in_threadpool

from app import models as m
from app.deps import AppState, Now
from app.errors import ApiError, not_found
from app.researcher_deps import PageError, Researcher, RStudy, checked_form
from app.services import agent_games as ar
from app.services import exports as ex
from app.services import games
from app.services import participants as pp
from app.services import population as pop
from app.services import replay as rp
from app.services import researcher as rs
from app.services import researcher_auth as auth
from app.services import statistics as stats
from app.services.records import trajectory
from app.services.studies import LoadedStudy

router = APIRouter(prefix="/researcher")
OUTCOMES = ("success", "out_of_moves", "timeout", "abandoned")
FIGURES = ("success-by-difficulty.png",)
MAX_RESAMPLES = 20000
FormField = Annotated[str, Form(max_length=1000)]


def render(request: Request, name: str, session: m.ResearcherSession | None, status: int = 200, **ctx) -> HTMLResponse:
    services = request.app.state.services
    ctx.setdefault("studies", list(services.studies.values()))
    return services.templates.TemplateResponse(
        request, f"researcher/{name}", {"rsession": session, **ctx}, status_code=status)


def back(url: str, **params) -> RedirectResponse:
    return RedirectResponse(url + (f"?{urlencode(params)}" if params else ""), 303)


# -- login ---------------------------------------------------------------------------------------

def _safe_next(url: str | None) -> str:
    return url if url and url.startswith("/researcher") and not url.startswith("//") and "\\" not in url \
        else "/researcher"


def _login_page(request: Request, next_url: str, error: str | None = None, status: int = 200) -> HTMLResponse:
    settings = request.app.state.services.settings
    token = secrets.token_urlsafe(24)
    resp = render(request, "login.html", None, status, next_url=_safe_next(next_url), login_token=token, error=error,
                  user=settings.researcher_user)
    resp.set_cookie(auth.LOGIN_COOKIE, token, max_age=3600, httponly=True, samesite="strict",
                    secure=settings.cookie_secure, path="/researcher/login")
    return resp


@router.get("/login", response_class=HTMLResponse)
def login_page(request: Request, next: str = "/researcher"):
    return _login_page(request, next)


@router.post("/login", response_class=HTMLResponse)
def login(request: Request, app: AppState, t: Now, username: FormField = "", password: FormField = "",
          login_token: FormField = "", next: FormField = ""):
    """A plain function: the scrypt hash (~45 ms) runs in the thread pool, not on the event loop."""
    next_url = _safe_next(next)
    cookie = request.cookies.get(auth.LOGIN_COOKIE)
    if not cookie or not login_token or not secrets.compare_digest(cookie, login_token):
        return _login_page(request, next_url, "The login form had expired. Please try again.", 403)
    client = request.client.host if request.client else "?"     # the peer, or what a trusted proxy said
    with app.db.write() as db:
        if app.throttle.blocked(db, app.settings.researcher_user, client, t):
            return _login_page(request, next_url, "Too many failed attempts. Wait a few minutes and try again.", 429)
    with app.db.write() as db:      # (not holding the write lock while hashing)
        secret = auth.login(db, app.credentials, app.settings, username, password, t)
        if secret is None:
            app.throttle.failed(db, app.settings.researcher_user, client, t)
        else:
            app.throttle.succeeded(db, app.settings.researcher_user, client, t)
    if secret is None:
        return _login_page(request, next_url, "Wrong user name or password.", 401)
    resp = RedirectResponse(next_url, 303)
    resp.set_cookie(auth.COOKIE, secret, httponly=True, samesite="strict", path="/researcher",
                    secure=app.settings.cookie_secure, max_age=int(app.settings.researcher_session_hours * 3600))
    resp.delete_cookie(auth.LOGIN_COOKIE, path="/researcher/login")
    return resp


@router.post("/logout")
async def logout(request: Request, s: Researcher, app: AppState):
    await checked_form(request, s)
    await run_in_threadpool(_logout, app, request.cookies.get(auth.COOKIE))
    resp = RedirectResponse("/researcher/login", 303)
    resp.delete_cookie(auth.COOKIE, path="/researcher")
    return resp


def _logout(app, secret: str | None) -> None:
    with app.db.write() as db:
        auth.logout(db, secret)


# -- overview and progress -------------------------------------------------------------------------

@router.get("", response_class=HTMLResponse)
def dashboard(request: Request, s: Researcher, app: AppState, t: Now):
    with app.db.read() as db:
        rows = [(st, rs.progress(db, st, t)) for st in app.studies.values()]
        return render(request, "dashboard.html", s, rows=rows)


@router.get("/api/studies/{study_id}/progress")
def progress_api(st: RStudy, s: Researcher, app: AppState, t: Now):
    with app.db.read() as db:
        return {**rs.progress(db, st, t), "agents": rs.agents_status(db, app.runner, st)}


@router.get("/studies/{study_id}", response_class=HTMLResponse)
def study_page(request: Request, st: RStudy, s: Researcher, app: AppState, t: Now, done: str | None = None):
    with app.db.read() as db:
        return render(request, "study.html", s, st=st, progress=rs.progress(db, st, t),
                      participants=rs.participant_lines(db, st, t), agents=rs.agents_status(db, app.runner, st),
                      done=done, states=m.PARTICIPANT_STATES, statuses=pop.STATUSES, labels=pop.LABELS,
                      pilot_link=rs.pilot_link(db, st))


@router.post("/studies/{study_id}/open")
async def open_study(request: Request, st: RStudy, s: Researcher, app: AppState, t: Now):
    form = await checked_form(request, s)
    is_open = form.get("open") == "1"
    await run_in_threadpool(_in_write, app, rs.set_open, st.id, is_open, t)
    return back(f"/researcher/studies/{st.id}", done="opened" if is_open else "closed")


def _in_write(app, fn, *args):
    with app.db.write() as db:
        return fn(db, *args)


# -- participants ----------------------------------------------------------------------------------

def _participant(db, st: LoadedStudy, pid: int) -> m.Participant:
    p = rs.get_participant(db, st, pid)
    if p is None:
        raise PageError(404, "No such participant", f"Study {st.id!r} has no participant #{pid} (deleted?).")
    return p


@router.get("/studies/{study_id}/participants/{pid}", response_class=HTMLResponse)
def participant_page(request: Request, pid: int, st: RStudy, s: Researcher, app: AppState, t: Now,
                     done: str | None = None):
    with app.db.read() as db:
        p = _participant(db, st, pid)
        plays = sorted(p.plays, key=lambda x: x.ordinal)
        return render(request, "participant.html", s, st=st, p=p, line=rs.participant_line(db, st, p, t), plays=plays,
                      events=rs.events_of(db, p), done=done, time_used=games.time_used_s,
                      numbers=scored_numbers(p), questions=rs.questionnaire_rows(st, p))


@router.post("/studies/{study_id}/participants/{pid}/withdraw")
async def withdraw_participant(request: Request, pid: int, st: RStudy, s: Researcher, app: AppState, t: Now):
    await checked_form(request, s)

    def work():
        with app.db.write() as db:
            return rs.withdraw(db, _participant(db, st, pid), t, st)

    changed = await run_in_threadpool(work)
    return back(f"/researcher/studies/{st.id}/participants/{pid}", done="withdrawn" if changed else "already")


@router.post("/studies/{study_id}/participants/{pid}/resume-code")
async def reissue_resume_code(request: Request, pid: int, st: RStudy, s: Researcher, app: AppState, t: Now):
    """A new resume code for a participant who changed browser and lost theirs (shown once here)."""
    await checked_form(request, s)

    def work():
        with app.db.write() as db:
            return pp.reissue_resume_code(db, _participant(db, st, pid), t)

    code = await run_in_threadpool(work)
    return back(f"/researcher/studies/{st.id}/participants/{pid}",
                done=f"new resume code {code[:4]}-{code[4:]}: give it to the participant")


@router.get("/studies/{study_id}/participants/{pid}/delete", response_class=HTMLResponse)
def confirm_delete(request: Request, pid: int, st: RStudy, s: Researcher, app: AppState, error: str | None = None):
    with app.db.read() as db:
        p = _participant(db, st, pid)
        n = rs.delete_preview(db, p)
        return render(request, "delete.html", s, st=st, p=p, n_plays=n["plays"], n_moves=n["moves"],
                      n_events=n["events"], error=error)


@router.post("/studies/{study_id}/participants/{pid}/delete")
async def delete_participant(request: Request, pid: int, st: RStudy, s: Researcher, app: AppState, t: Now):
    form = await checked_form(request, s)
    confirm = str(form.get("confirm", "")).strip()

    def work():
        with app.db.write() as db:
            p = _participant(db, st, pid)
            if confirm != p.external_id:
                return None
            return rs.delete_participant(db, p, t)

    counts = await run_in_threadpool(work)
    if counts is None:
        return back(f"/researcher/studies/{st.id}/participants/{pid}/delete",
                    error="Type the participant's id exactly to confirm.")
    return back(f"/researcher/studies/{st.id}", done=f"deleted participant #{pid}: {counts['plays']} games, "
                                                     f"{counts['moves']} moves, {counts['events']} events")


# -- games and replays -------------------------------------------------------------------------------

@router.get("/studies/{study_id}/games", response_class=HTMLResponse)
def games_page(request: Request, st: RStudy, s: Researcher, app: AppState, difficulty: str = "", outcome: str = "",
               participant: str = "", practice: str = ""):
    with app.db.read() as db:
        plays = rs.finished_human_plays(db, st, difficulty, outcome if outcome in OUTCOMES else "", participant,
                                        practice == "1")
        names = ar.agent_names(db, st)
        by_agent = {n: ar.stored_plays(db, n, {p.game_key for p in plays}) for n in names}
        numbers: dict[int, str] = {}
        for who in {p.participant for p in plays}:
            numbers.update(scored_numbers(who))
        return render(request, "games.html", s, st=st, plays=plays, names=names, by_agent=by_agent, numbers=numbers,
                      people=rs.participant_ids(db, st), difficulties=sorted(st.scored_pool), outcomes=OUTCOMES,
                      f={"difficulty": difficulty, "outcome": outcome, "participant": participant,
                         "practice": practice},
                      time_used=games.time_used_s)


def default_agent(names: list[str]) -> str:
    """The agent a replay compares with first: AiRLoc (a name starting with "airloc"), else the first."""
    return next((n for n in names if n.lower().startswith("airloc")), names[0] if names else "")


def scored_numbers(p: m.Participant | None) -> dict[int, str]:
    """play id -> the number a researcher sees: scored games 1..n in the order played (as the
    participant saw "Game k of n"), practice games P1, P2..."""
    if p is None:
        return {}
    practice = sorted((x for x in p.plays if x.practice), key=lambda x: x.ordinal)
    return {**{x.id: f"P{j + 1}" for j, x in enumerate(practice)},
            **{x.id: str(k + 1) for k, x in enumerate(pp.scored_slots(p))}}


def _human_play(db, st: LoadedStudy, play_id: int) -> m.Play:
    p = rs.human_play(db, st, play_id)
    if p is None:
        raise not_found(f"study {st.id!r} has no human game #{play_id}")
    return p


@router.get("/studies/{study_id}/replay/{play_id}", response_class=HTMLResponse)
def replay_page(request: Request, play_id: int, st: RStudy, s: Researcher, app: AppState, agent: str = ""):
    with app.db.read() as db:
        p = rs.human_play(db, st, play_id)
        if p is None:
            raise PageError(404, "No such game", f"Study {st.id!r} has no human game #{play_id}.")
        names = ar.agent_names(db, st)
        return render(request, "replay.html", s, st=st, play=p, names=names, agent=agent if agent in names else
                      default_agent(names), number=scored_numbers(p.participant).get(p.id) if p.participant else None)


@router.get("/api/studies/{study_id}/replay/{play_id}")
def replay_api(play_id: int, st: RStudy, s: Researcher, app: AppState, agent: str = ""):
    with app.db.read() as db:       # read what is needed, then let go of the database while agents play
        p = _human_play(db, st, play_id)
        human = trajectory(p)
        names = ar.agent_names(db, st)
    if agent and agent not in names:
        raise not_found(f"study {st.id!r} has no agent {agent!r} (agents: {', '.join(names) or 'none'})")
    name = agent or default_agent(names) or None
    agent_traj = probe = error = None
    if name:
        try:
            agent_traj = app.runner.trajectory(st, name, human.game)
            if agent_traj.steps and agent_traj.steps[0].action >= 0:
                probe = app.runner.probe(st, name, human.game, [x.action for x in human.steps])
        except ar.ProbeError as e:
            error = f"no distribution along the human's path: {e}"
        except Exception as e:  # noqa: BLE001 - shown on the page; the replay still shows the human
            error = f"{name} could not play this game: {type(e).__name__}: {e}"
    return rp.replay_view(st, p, human, agent_traj, error, probe, names, name)


def _png(data: bytes) -> Response:
    return Response(data, media_type="image/png", headers={"cache-control": "private, max-age=3600"})


@router.get("/img/{study_id}/play/{play_id}/area.png")
def area_image(play_id: int, st: RStudy, s: Researcher, app: AppState):
    with app.db.read() as db:
        area_id = _human_play(db, st, play_id).game.area_id
    return _png(st.images.area_png(area_id))


@router.get("/img/{study_id}/play/{play_id}/patch/{row}/{col}.png")
def patch_image(play_id: int, row: int, col: int, st: RStudy, s: Researcher, app: AppState):
    if max(abs(row), abs(col)) > 60:
        raise ApiError(422, "invalid_request", "cell out of range")
    with app.db.read() as db:
        area_id = _human_play(db, st, play_id).game.area_id
    return _png(st.images.png(area_id, (row, col)))


# -- the comparison ------------------------------------------------------------------------------

def _selection(participants: str, pilot: int, withdrawn: int = 0) -> pop.Selection:
    if participants not in ("completed", "all"):
        raise ApiError(422, "invalid_request", "participants must be 'completed' (the default) or 'all'")
    return pop.Selection(participants, include_withdrawn=bool(withdrawn), include_pilot=bool(pilot))


def _report(app, st: LoadedStudy, t: datetime, resamples: int | None, seed: int | None,
            sel: pop.Selection | None = None, abandoned: int = 0):
    n = 2000 if resamples is None else resamples
    if not 0 <= n <= MAX_RESAMPLES:
        raise ApiError(422, "invalid_request", f"resamples must lie in 0..{MAX_RESAMPLES}")
    with app.db.read() as db:
        data = stats.load(db, st, sel, t, include_abandoned=bool(abandoned))
    return stats.report(data, n, 0 if seed is None else seed, t)


def _options(**given) -> dict:
    """The page's query options that differ from the defaults (kept in its links)."""
    defaults = {"resamples": None, "seed": None, "participants": "completed", "pilot": 0, "abandoned": 0}
    return {k: v for k, v in given.items() if v != defaults[k]}


@router.get("/studies/{study_id}/stats", response_class=HTMLResponse)
def stats_page(request: Request, st: RStudy, s: Researcher, app: AppState, t: Now, resamples: int | None = None,
               seed: int | None = None, participants: str = "completed", pilot: int = 0, abandoned: int = 0):
    rep = _report(app, st, t, resamples, seed, _selection(participants, pilot), abandoned)
    missing = [r for r in rep["same_games"][1:] if r["coverage"][0] < r["coverage"][1]]
    missing += [r for r in rep["eval_list"]["rows"] if r["coverage"][0] < r["coverage"][1]]
    if missing:
        app.runner.ensure_study(st)     # the page reloads itself until they are in
    header, drows = stats.difficulty_rows(rep)
    opts = _options(resamples=resamples, seed=seed, participants=participants, pilot=pilot, abandoned=abandoned)
    q = urlencode(opts)
    main_header, main = stats.main_table(rep)
    paired_header, paired = stats.paired_table(rep)
    toggle = {**opts, "participants": "completed" if participants == "all" else "all"}
    return render(request, "stats.html", s, st=st, rep=rep, main=main, main_header=main_header,
                  paired=paired if len(rep["same_games"]) > 1 else [], paired_header=paired_header,
                  d_header=header, d_rows=drows,
                  eval_rows=stats.eval_rows(rep), eval_header=stats.EVAL_HEADER, pending=bool(missing),
                  query=("?" + q) if q else "", amp=("&" + q) if q else "", selection=stats.selection_text(rep),
                  small_sample=stats.small_sample_text(rep), participants=participants,
                  toggle="?" + urlencode({k: v for k, v in toggle.items() if k != "participants" or v == "all"}),
                  fig_query=urlencode({k: v for k, v in opts.items() if k in ("participants", "pilot", "abandoned")}))


@router.get("/studies/{study_id}/report.{fmt}")
def report_file(fmt: str, st: RStudy, s: Researcher, app: AppState, t: Now, resamples: int | None = None,
                seed: int | None = None, participants: str = "completed", pilot: int = 0, abandoned: int = 0):
    if fmt not in ("json", "md"):
        raise not_found("reports are report.json or report.md")
    rep = _report(app, st, t, resamples, seed, _selection(participants, pilot), abandoned)
    disp = {"content-disposition": f'attachment; filename="{st.id}-report.{fmt}"'}
    if fmt == "json":
        return JSONResponse(rep, headers=disp)
    return Response(stats.markdown(rep), media_type="text/markdown; charset=utf-8", headers=disp)


@router.get("/studies/{study_id}/figures/{name}")
def figure(name: str, st: RStudy, s: Researcher, app: AppState, t: Now, seed: int | None = None, download: int = 0,
           participants: str = "completed", pilot: int = 0, abandoned: int = 0):
    if name not in FIGURES:
        raise not_found(f"figures are {', '.join(FIGURES)}")
    rep = _report(app, st, t, 0, seed, _selection(participants, pilot), abandoned)      # the figure needs no bootstrap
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
def export_page(request: Request, st: RStudy, s: Researcher):
    return render(request, "export.html", s, st=st, files=ex.ALL_FILES, schemas=ex.SCHEMAS, described=ex.DESCRIBED)


@router.get("/studies/{study_id}/export/{name}")
def export_file(name: str, st: RStudy, s: Researcher, app: AppState, t: Now, practice: int = 0, withdrawn: int = 0,
                participants: str = "completed", pilot: int = 0):
    sel = _selection(participants, pilot, withdrawn)
    opts = ex.ExportOptions(include_practice=bool(practice), include_withdrawn=bool(withdrawn),
                            participants=sel.participants, include_pilot=sel.include_pilot)
    if name != "all.zip" and name not in ex.ALL_FILES:
        raise not_found(f"exports are {', '.join(ex.ALL_FILES)} and all.zip")
    with app.db.read() as db:
        files = ex.csv_files(db, st, opts, t)
    tag = ex.selection_tag(opts)
    if name == "all.zip":
        return Response(ex.zip_bytes(files, f"{st.id}-export"), media_type="application/zip",
                        headers={"content-disposition": f'attachment; filename="{st.id}-export{tag}.zip"'})
    media = "text/csv; charset=utf-8" if name.endswith(".csv") else "text/plain; charset=utf-8"
    return Response(files[name].encode("utf-8"), media_type=media,
                    headers={"content-disposition": f'attachment; filename="{st.id}{tag}-{name}"'})
