"""The model server's routes (researcher only): the study's agents, running them (jobs a worker
plays), uploading a checkpoint, an agent's trajectory for a game, and the policy's distribution at
a given state (both answered by this process within the request: app/services/agent_games.py)."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import HTMLResponse
from starlette.concurrency import run_in_threadpool

from app import models as m
from app.deps import AppState, Now
from app.errors import ApiError, not_found
from app.researcher_deps import CsrfResearcher, Researcher, RStudy, checked_form
from app.routes.researcher import back, render
from app.services import agent_games as ag
from app.services import researcher as rs
from app.services.agent_uploads import UploadError, add_uploaded_agent
from app.services.studies import LoadedStudy
from model.records import GameSpec

router = APIRouter(prefix="/researcher")
UPLOAD_PATH = "/researcher/studies/{study_id}/agents/upload"


def _agent_name(db, st: LoadedStudy, name: str) -> str:
    names = ag.agent_names(db, st)
    if name not in names:
        raise not_found(f"study {st.id!r} has no agent {name!r} (agents: {', '.join(names) or 'none'})")
    return name


def _game(db, st: LoadedStudy, key: str) -> GameSpec:
    if key in st.by_key:
        return st.by_key[key]
    row = db.get(m.Game, key) if len(key) <= 200 else None
    if row is None or row.dataset_hash != st.dataset.hash:
        raise not_found(f"no game {key!r} in study {st.id!r}'s dataset")
    return ag.spec_from_game_row(row, st.definition.games.time_limit_s)


@router.get("/studies/{study_id}/agents", response_class=HTMLResponse)
def agents_page(request: Request, st: RStudy, s: Researcher, app: AppState, done: str | None = None,
                error: str | None = None):
    with app.db.read() as db:
        return render(request, "agents.html", s, st=st, agents=rs.agents_status(db, app.runner, st),
                      done=done, error=error, max_mb=app.settings.upload_max_bytes // (1024 * 1024))


def _names(app, st: LoadedStudy) -> list[str]:
    with app.db.read() as db:
        return ag.agent_names(db, st)


@router.post("/studies/{study_id}/agents/run")
async def run_agents(request: Request, st: RStudy, s: Researcher, app: AppState):
    form = await checked_form(request, s)
    only = form.get("agent")

    def work():
        names = _names(app, st)
        return app.runner.ensure_study(st, [only] if only in names else None)

    jobs = await run_in_threadpool(work)
    where = form.get("back") if form.get("back") in ("agents", "study") else "agents"
    url = f"/researcher/studies/{st.id}" + ("/agents" if where == "agents" else "")
    return back(url, done=f"queued {sum(j.total for j in jobs)} games for {len(jobs)} agents" if jobs
                else "nothing to run: every agent has played every game")


@router.post("/studies/{study_id}/agents/upload")
async def upload_agent(request: Request, st: RStudy, s: Researcher, app: AppState, t: Now):
    form = await checked_form(request, s)
    f = form.get("checkpoint")
    if f is None or not hasattr(f, "read"):
        return back(f"/researcher/studies/{st.id}/agents", error="choose a checkpoint file to upload")
    data = await f.read()
    limit = app.settings.upload_max_bytes
    if len(data) > limit:
        return back(f"/researcher/studies/{st.id}/agents", error=f"the file is over {limit} bytes")
    try:
        rec = await run_in_threadpool(add_uploaded_agent, app.db, st, data, f.filename or "upload",
                                      str(form.get("name", "")), form.get("privileged") == "1",
                                      app.settings.uploads_dir, t)
    except UploadError as e:
        return back(f"/researcher/studies/{st.id}/agents", error=f"refused: {e}")
    if form.get("run") == "1":
        await run_in_threadpool(app.runner.ensure_study, st, [rec.name])
    return back(f"/researcher/studies/{st.id}/agents", done=f"added agent {rec.name!r} ({rec.kind}, sha256 "
                                                            f"{rec.checkpoint_sha256[:12]})")


# -- the model server's API ----------------------------------------------------------------------

@router.get("/api/studies/{study_id}/agents")
def list_agents(st: RStudy, s: Researcher, app: AppState):
    with app.db.read() as db:
        return {"study": st.id, "agents": rs.agents_status(db, app.runner, st)}


@router.post("/api/studies/{study_id}/agents/run")
def run_agents_api(st: RStudy, s: CsrfResearcher, app: AppState):
    jobs = app.runner.ensure_study(st)
    return {"jobs": [j.to_dict() for j in jobs]}


@router.get("/api/studies/{study_id}/agents/{name}/trajectory")
def agent_trajectory(name: str, game: str, st: RStudy, s: Researcher, app: AppState):
    """The agent's game (played now if it has not played it yet; then stored)."""
    with app.db.read() as db:
        name, spec = _agent_name(db, st, name), _game(db, st, game)
    t = app.runner.trajectory(st, name, spec)     # (the agent busy for too long: 503 busy, Retry-After)
    rec = t.to_dict()
    return {"agent": name, "game": spec.key, "outcome": t.outcome, "success": t.success, "n_moves": t.n_steps,
            "final": list(t.final_cell), "steps": rec["steps"], "record": rec}


@router.get("/api/studies/{study_id}/agents/{name}/policy")
def agent_policy(name: str, game: str, st: RStudy, s: Researcher, app: AppState, actions: str = ""):
    """The policy's distribution over the 8 moves at the state reached from the game's start by
    `actions` (comma-separated, 0 = up then clockwise), and at every state on the way."""
    with app.db.read() as db:
        name, spec = _agent_name(db, st, name), _game(db, st, game)
    try:
        path = [int(a) for a in actions.split(",") if a.strip() != ""]
    except ValueError:
        raise ApiError(422, "invalid_request", f"actions must be comma-separated integers 0..7, got {actions!r}") from None
    try:
        out = app.runner.probe(st, name, spec, path)
    except ag.ProbeError as e:
        raise ApiError(409 if "ends after" in str(e) else 422, "bad_path", str(e)) from None
    return {"game": spec.key, "actions": path, **out}
