"""The web app: `create_app(settings)` builds it; `airloc serve` runs it under uvicorn."""

from __future__ import annotations

import asyncio
import hashlib
import logging
from contextlib import asynccontextmanager
from datetime import datetime, timezone
from typing import Callable

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import HTMLResponse, JSONResponse, RedirectResponse
from fastapi.staticfiles import StaticFiles
from fastapi.templating import Jinja2Templates
from markupsafe import Markup, escape
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException

from app.db import init_schema, make_engine, session_factory
from app.errors import ApiError
from app.middleware import BodyLimit, SecurityHeaders
from app.researcher_deps import LoginRequired, PageError
from app.routes import agents, game, participant, researcher
from app.services import agent_runner, researcher_auth, sweep
from app.services.studies import LoadedStudy, open_study, register
from app.settings import Settings
from app.studies import load_study
from model.paths import PROJECT_ROOT

log = logging.getLogger("airloc.web")
TEMPLATES = PROJECT_ROOT / "templates"
STATIC = PROJECT_ROOT / "static"
SWEEP_EVERY_S = 30.0


def utcnow() -> datetime:
    return datetime.now(timezone.utc)


def paragraphs(text: str) -> Markup:
    """Study texts: blank lines separate paragraphs; lines starting with '- ' make a list."""
    out = []
    for block in [b.strip() for b in text.strip().split("\n\n") if b.strip()]:
        lines = block.splitlines()
        if all(ln.lstrip().startswith("- ") for ln in lines):
            out.append("<ul>" + "".join(f"<li>{escape(ln.lstrip()[2:])}</li>" for ln in lines) + "</ul>")
        else:
            out.append(f"<p>{escape(' '.join(ln.strip() for ln in lines))}</p>")
    return Markup("\n".join(out))


def asset_version() -> str:
    h = hashlib.sha256()
    for p in sorted(STATIC.rglob("*")):
        if p.is_file():
            h.update(p.name.encode())
            h.update(p.read_bytes())
    return h.hexdigest()[:10]


def load_studies(settings: Settings) -> dict[str, LoadedStudy]:
    studies: dict[str, LoadedStudy] = {}
    for path in settings.studies:
        s = open_study(load_study(path))
        if s.id in studies:
            raise ValueError(f"{path}: study id {s.id!r} is also used by {studies[s.id].definition.source}")
        studies[s.id] = s
    return studies


def create_app(settings: Settings | None = None, clock: Callable[[], datetime] = utcnow,
               studies: dict[str, LoadedStudy] | None = None) -> FastAPI:
    settings = settings or Settings()
    studies = studies if studies is not None else load_studies(settings)
    engine = make_engine(settings.database_url)
    init_schema(engine)
    sessions = session_factory(engine)
    with sessions() as db:
        for s in studies.values():
            register(db, s, clock())
            agent_runner.register_agents(db, s, clock())
        sweep.run(db, studies, clock())
        credentials = researcher_auth.bootstrap(db, settings, clock())
        db.commit()
    if credentials.generated_password:
        # Shown this once: only its hash is stored. Set AIRLOC_RESEARCHER_PASSWORD to choose one.
        print(f"researcher area: http://{settings.host}:{settings.port}/researcher  user {credentials.username!r}  "
              f"password {credentials.generated_password!r}  (generated now and shown only this once; only its "
              f"hash is stored)", flush=True)
    runner = agent_runner.AgentRunner(sessions, clock, settings.agent_threads)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        async def sweeper():
            # Time out games left running and release abandoned slots even when nobody calls.
            while True:
                await asyncio.sleep(SWEEP_EVERY_S)
                try:
                    await run_in_threadpool(sweep.run_committed, sessions, studies, clock)
                except Exception:   # a failed sweep must not stop the server; the next one retries
                    log.exception("sweep failed")

        task = asyncio.create_task(sweeper())
        for s in studies.values():      # agents catch up on the games they have not played yet
            if s.agents and s.definition.agents.run_on_start:
                try:
                    await run_in_threadpool(runner.ensure_study, s)
                except Exception:   # noqa: BLE001 - the researcher page shows and retries it
                    log.exception("queueing the agents of study %s failed", s.id)
        yield
        task.cancel()
        await run_in_threadpool(runner.stop)
        engine.dispose()

    app = FastAPI(title="AiRLoc study", lifespan=lifespan, docs_url=None, redoc_url=None, openapi_url=None)
    app.state.settings, app.state.studies, app.state.clock = settings, studies, clock
    app.state.engine, app.state.sessions = engine, sessions
    app.state.runner, app.state.researcher_credentials = runner, credentials
    app.state.failed_logins = researcher_auth.FailedLogins()
    templates = Jinja2Templates(directory=str(TEMPLATES))
    templates.env.filters["paragraphs"] = paragraphs
    templates.env.globals["asset_version"] = asset_version()
    app.state.templates = templates

    app.include_router(participant.router)
    app.include_router(game.router)
    app.include_router(researcher.router)
    app.include_router(agents.router)
    app.mount("/static", StaticFiles(directory=str(STATIC)), name="static")
    _errors(app)
    app.add_middleware(SecurityHeaders)
    # Checkpoint uploads (a logged-in researcher's browser only) may be larger than study requests.
    app.add_middleware(BodyLimit, limit=settings.max_body_bytes,
                       larger={"pattern": agents.UPLOAD_PATH, "limit": settings.upload_max_bytes,
                               "cookie": researcher_auth.COOKIE})
    return app


def _is_api(request: Request) -> bool:
    return request.url.path.startswith(("/api/", "/researcher/api/", "/researcher/img/"))


def _errors(app: FastAPI) -> None:
    @app.exception_handler(ApiError)
    async def api_error(request: Request, e: ApiError):
        return JSONResponse(e.body(), status_code=e.status)

    @app.exception_handler(LoginRequired)
    async def login_required(request: Request, e: LoginRequired):
        from urllib.parse import quote

        return RedirectResponse(f"/researcher/login?next={quote(e.next_url, safe='/')}", 303)

    @app.exception_handler(PageError)
    async def page_error(request: Request, e: PageError):
        return request.app.state.templates.TemplateResponse(
            request, "researcher/message.html", {"title": e.title, "text": e.text, "rsession": None,
                                                 "studies": list(request.app.state.studies.values())},
            status_code=e.status)

    @app.exception_handler(RequestValidationError)
    async def invalid(request: Request, e: RequestValidationError):
        problems = []
        for err in e.errors():
            where = ".".join(str(x) for x in err["loc"] if x != "body") or "body"
            if err["type"] == "json_invalid":
                problems.append("the body is not valid JSON")
            elif where == "body" and err["type"] in ("model_attributes_type", "dict_type"):
                problems.append("the body must be a JSON object (sent as application/json)")
            elif err["type"] == "extra_forbidden":
                problems.append(f"{where}: unknown field")
            elif err["type"] == "missing":
                problems.append(f"{where}: required")
            else:
                problems.append(f"{where}: {err['msg'].removeprefix('Value error, ')}")
        return JSONResponse({"error": "invalid_request", "detail": "; ".join(problems)}, status_code=422)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, e: StarletteHTTPException):
        if _is_api(request):
            code = {404: "not_found", 405: "method_not_allowed"}.get(e.status_code, "http_error")
            return JSONResponse({"error": code, "detail": str(e.detail)}, status_code=e.status_code)
        return HTMLResponse(request.app.state.templates.get_template("message.html").render(
            request=request, title="Page not found" if e.status_code == 404 else "Something went wrong",
            text="There is nothing at this address. Please check the link you were given."
            if e.status_code == 404 else str(e.detail), study=None), status_code=e.status_code)
