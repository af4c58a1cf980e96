"""The web app: `create_app(settings)` builds it; `airloc serve` runs it under uvicorn."""

from __future__ import annotations

import asyncio
import gc
import hashlib
import logging
from contextlib import asynccontextmanager
from datetime import datetime, timezone
from typing import Callable

import anyio
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import HTMLResponse, JSONResponse, RedirectResponse
from fastapi.staticfiles import StaticFiles
from fastapi.templating import Jinja2Templates
from markupsafe import Markup, escape
from sqlalchemy.exc import OperationalError
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException

from app.db import Busy, Checkpointer, Database
from app.deps import Services
from app.errors import ApiError
from app.middleware import BodyLimit, SecurityHeaders
from app.researcher_deps import LoginRequired, PageError
from app.schema import init_schema
from app.routes import agents, game, participant, researcher
from app.services import agent_games, researcher_auth, sweep
from app.services.studies import LoadedStudy, open_study, register
from app.settings import Settings
from app.storage import StorageProblem, storage_problem
from app.studies import load_study
from app.worker import Worker
from model.env.grid import action_table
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


def prepare(settings: Settings, clock: Callable[[], datetime] = utcnow) -> dict[str, LoadedStudy]:
    """What must happen once before several worker processes start: the schema, each study's
    row and agents, and the researcher's password (printed here if generated)."""
    studies = load_studies(settings)
    database = Database(settings.database_url, pool_size=2)
    try:
        _set_up(database, studies, settings, clock)
    finally:
        database.dispose()
    return studies


def app_from_environment() -> FastAPI:
    """One worker's app (`airloc serve --workers N`): settings from AIRLOC_* variables."""
    app = create_app(Settings())
    settle_heap()
    return app


def settle_heap() -> None:
    """For a server process, once its app is built. Everything loaded by then (modules, torch,
    the studies, the agents) lives as long as the process: moved out of the collector's view, so
    its full passes no longer walk all of it. They took ~170 ms every ~20 s under a study's load,
    stopping every request meanwhile; after this, under 10 ms (docs/study.md, "Load")."""
    gc.collect()
    gc.freeze()


def _set_up(database: Database, studies: dict[str, LoadedStudy], settings: Settings,
            clock: Callable[[], datetime], sweep_now: bool = False):
    """The schema, each study's row and agents, the researcher's credentials (the password
    printed once if generated); with `sweep_now`, games left running are ended first."""
    init_schema(database.engine)
    database.check_writable()         # a read-only database: one line now, not at the first move
    with database.write() as db:
        for s in studies.values():
            register(db, s, clock())
            agent_games.register_agents(db, s, clock())
        if sweep_now:
            sweep.run(db, studies, clock())
        credentials = researcher_auth.bootstrap(db, settings, clock())
    _announce(settings, credentials)
    return credentials


def _announce(settings: Settings, credentials) -> None:
    if credentials.generated_password:
        # Shown this once: only its hash is stored. Set AIRLOC_RESEARCHER_PASSWORD to choose one.
        print(f"researcher area: http://{settings.host}:{settings.port}/researcher  user {credentials.username!r}  "
              f"password {credentials.generated_password!r}  (generated now and shown only this once; only its "
              f"hash is stored)", flush=True)


def create_app(settings: Settings | None = None, clock: Callable[[], datetime] = utcnow,
               studies: dict[str, LoadedStudy] | None = None) -> FastAPI:
    settings = settings or Settings()
    studies = studies if studies is not None else load_studies(settings)
    database = Database(settings.database_url, pool_size=settings.request_threads, write_wait_s=settings.write_wait_s,
                        synchronous=settings.sqlite_synchronous, background_checkpoint=True)
    checkpointer = Checkpointer(database)
    credentials = _set_up(database, studies, settings, clock, sweep_now=True)
    # The agents' games are jobs in the database; this process plays them in a thread unless
    # told not to (then `airloc worker` processes do). The thread starts with the server, or
    # when this process first queues a job (apps driven without their lifespan, as in tests).
    worker = (Worker(database, clock, studies=studies, only=studies, torch_threads=settings.agent_threads)
              if settings.agent_thread else None)
    runner = agent_games.AgentGames(database, clock, wake=worker.wake if worker else None)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        # Threads for the plain handlers: as many as pooled read connections, so a handler never
        # waits for a connection that another handler waiting for a thread holds.
        anyio.to_thread.current_default_thread_limiter().total_tokens = settings.request_threads

        async def sweeper():
            # Time out games left running and release abandoned slots even when nobody calls.
            while True:
                await asyncio.sleep(SWEEP_EVERY_S)
                try:
                    await run_in_threadpool(sweep.run_committed, database, studies, clock)
                except Exception:   # a failed sweep must not stop the server; the next one retries
                    log.exception("sweep failed")

        task = asyncio.create_task(sweeper())
        checkpointer.start()
        if worker is not None:
            worker.start()
        for s in studies.values():      # agents catch up on the games they have not played yet
            if s.agents and s.definition.agents.run_on_start:
                try:
                    await run_in_threadpool(runner.ensure_study, s)
                except Exception:   # noqa: BLE001 - the researcher page shows and retries it
                    log.exception("queueing the agents of study %s failed", s.id)
        yield
        task.cancel()
        if worker is not None:
            await run_in_threadpool(worker.stop)
        await run_in_threadpool(checkpointer.stop)
        database.dispose()

    app = FastAPI(title="AiRLoc study", lifespan=lifespan, docs_url=None, redoc_url=None, openapi_url=None)
    templates = Jinja2Templates(directory=str(TEMPLATES))
    templates.env.filters["paragraphs"] = paragraphs
    templates.env.globals["asset_version"] = asset_version()
    templates.env.globals["actions"] = action_table()     # the browser's moves and keys, from the rules
    app.state.services = Services(settings=settings, studies=studies, clock=clock, db=database, templates=templates,
                                  runner=runner, credentials=credentials, throttle=researcher_auth.LoginThrottle())
    # The same, by name, for scripts and tests that look at a running app.
    app.state.settings, app.state.studies, app.state.clock = settings, studies, clock
    app.state.db = app.state.sessions = database
    app.state.engine, app.state.runner, app.state.templates = database.engine, runner, templates
    app.state.worker = worker

    # The game API (its moves are three requests in four of a study) goes on the app's own router,
    # first: behind `include_router`, FastAPI 0.168 matches each request through one more layer of
    # wrappers, 0.3 of a move's 3.5 ms in-process (docs/study.md, "Seventh round").
    app.router.routes.extend(game.router.routes)
    app.include_router(participant.router)
    app.include_router(researcher.router)
    app.include_router(agents.router)
    app.mount("/static", StaticFiles(directory=str(STATIC)), name="static")
    _errors(app)
    app.add_middleware(SecurityHeaders)
    # Checkpoint uploads (a logged-in researcher's browser only) may be larger than study requests:
    # the larger limit applies only once the cookie names a live researcher session.
    app.add_middleware(BodyLimit, limit=settings.max_body_bytes,
                       larger={"pattern": agents.UPLOAD_PATH, "limit": settings.upload_max_bytes,
                               "cookie": researcher_auth.COOKIE,
                               "verify": lambda secret: researcher_auth.live_session(database, settings, secret,
                                                                                     clock())},
                       max_header_bytes=settings.max_header_bytes, max_query_bytes=settings.max_query_bytes)
    return app


def _is_api(request: Request) -> bool:
    return request.url.path.startswith(("/api/", "/researcher/api/", "/researcher/img/"))


def _errors(app: FastAPI) -> None:
    @app.exception_handler(ApiError)
    async def api_error(request: Request, e: ApiError):
        return JSONResponse(e.body(), status_code=e.status)

    def unavailable(request: Request, code: str, detail: str, retry_after: int):
        headers = {"retry-after": str(retry_after)}
        if _is_api(request):
            return JSONResponse({"error": code, "detail": detail}, status_code=503, headers=headers)
        return HTMLResponse(request.app.state.services.templates.get_template("message.html").render(
            request=request, title="Please try again in a moment", study=None,
            text="The server is very busy or cannot store data right now. Nothing you did was lost; "
                 "please reload this page in a few seconds."), status_code=503, headers=headers)

    @app.exception_handler(Busy)
    async def busy(request: Request, e: Busy):
        log.warning("database busy: %s (%s %s)", e, request.method, request.url.path)
        return unavailable(request, "busy", f"the server is busy ({e}); try again in a moment", 2)

    @app.exception_handler(StorageProblem)
    async def storage(request: Request, e: StorageProblem):
        return unavailable(request, e.code, e.detail, e.retry_after)

    @app.exception_handler(OperationalError)
    async def operational(request: Request, e: OperationalError):
        problem = storage_problem(e)
        if problem is None:
            raise e
        log.error("database problem on %s %s: %s", request.method, request.url.path, problem.log_line)
        return unavailable(request, problem.code, problem.detail, problem.retry_after)

    @app.exception_handler(LoginRequired)
    async def login_required(request: Request, e: LoginRequired):
        from urllib.parse import quote

        return RedirectResponse(f"/researcher/login?next={quote(e.next_url, safe='/')}", 303)

    @app.exception_handler(PageError)
    async def page_error(request: Request, e: PageError):
        return request.app.state.services.templates.TemplateResponse(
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
        if _is_api(request) and e.status_code == 400:
            # FastAPI's answer to a body it cannot decode at all (e.g. JSON nested too deeply to
            # parse): the documented answer to a malformed body is 422 invalid_request
            return JSONResponse({"error": "invalid_request", "detail": f"the body could not be read as JSON "
                                 f"({e.detail}; nested too deeply?)"}, status_code=422)
        if _is_api(request):
            code = {404: "not_found", 405: "method_not_allowed"}.get(e.status_code, "http_error")
            return JSONResponse({"error": code, "detail": str(e.detail)}, status_code=e.status_code)
        return HTMLResponse(request.app.state.services.templates.get_template("message.html").render(
            request=request, title="Page not found" if e.status_code == 404 else "Something went wrong",
            text="There is nothing at this address. Please check the link you were given."
            if e.status_code == 404 else str(e.detail), study=None), status_code=e.status_code)
