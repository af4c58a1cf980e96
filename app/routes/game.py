"""The game API (JSON): the participant's session, starting games, moves, page events, images.

Handlers are plain functions (run in the thread pool, never on the event loop) that parse and
call one use case of app/services/game_api.py; each use case is one transaction that is
committed before the handler returns, so what it answered is what is stored.

A handler returns its response model's JSON itself (`lean`), made in the same worker thread:
returned as a plain value, FastAPI validates it in a second trip to the thread pool, and each
trip costs a wake-up of a worker thread and of the event loop, contended for the interpreter
lock at a launch (benchmarks/web_load.py; docs/study.md, fifteenth round). `response_model`
stays for the API's schema.

The scored assignment is the one handler that waits for others: on PostgreSQL every assignment
of a study takes the study's row lock, one at a time across all workers. At a launch hundreds
arrive within seconds, and each waiting one held a thread of the pool (and its connection)
until the moves queued behind them. At most ASSIGNING_AT_ONCE of a process's threads assign;
the others wait on the event loop, holding nothing, for at most the write wait, then 503. (Not on
SQLite: there every write, an assignment as a move, waits for the process's write lock, with its
own bounded wait; a second queue in front of it made a burst of assignments wait twice.)
"""

from __future__ import annotations

from functools import cache
from typing import Any

import anyio
from anyio.lowlevel import RunVar
from fastapi import APIRouter, Request
from fastapi.responses import Response
from pydantic import BaseModel, TypeAdapter
from starlette.concurrency import run_in_threadpool

from app.db import Busy
from app.deps import AppState, Now, StudyDep
from app.schemas import ErrorOut, EventIn, GameOut, MoveIn, SessionOut
from app.services import game_api as api

ERRORS = {code: {"model": ErrorOut} for code in (401, 403, 404, 409, 413, 422, 503)}
router = APIRouter(prefix="/api", responses=ERRORS)
LEAN = {"response_model_exclude_none": True}   # fields a view does not have are left out


@cache
def _adapter(model: type[BaseModel]) -> TypeAdapter:
    return TypeAdapter(model)


def lean(model: type[BaseModel], view: dict[str, Any]) -> Response:
    """`view` checked against `model` and written as JSON without the fields it does not have,
    as FastAPI would for `response_model=model, **LEAN`, but in the calling thread."""
    adapter = _adapter(model)
    return Response(adapter.dump_json(adapter.validate_python(view), exclude_none=True),
                    media_type="application/json")


@router.get("/s/{study_id}/session", response_model=SessionOut, **LEAN)
def get_session(s: StudyDep, request: Request, app: AppState, t: Now):
    return lean(SessionOut, api.session_view(app.db, s, request.cookies, t))


@router.post("/s/{study_id}/practice", response_model=GameOut, **LEAN)
def new_practice(s: StudyDep, request: Request, app: AppState, t: Now):
    return lean(GameOut, api.new_practice(app.db, s, request.cookies, t))


ASSIGNING_AT_ONCE = 2           # more would only wait for the study's lock, holding a thread each
_assigning: RunVar[anyio.Semaphore] = RunVar("airloc_assigning")     # (one per event loop)


def assigning() -> anyio.Semaphore:
    try:
        return _assigning.get()
    except LookupError:
        _assigning.set(sem := anyio.Semaphore(ASSIGNING_AT_ONCE))
        return sem


@router.post("/s/{study_id}/scored", response_model=SessionOut, **LEAN)
async def begin_scored(s: StudyDep, request: Request, app: AppState, t: Now):
    def assign() -> Response:
        return lean(SessionOut, api.begin_scored(app.db, s, request.cookies, t))
    if app.db.is_sqlite:        # no row lock: SQLite's writes queue for the process's write lock,
        return await run_in_threadpool(assign)        # each bounded there (40 threads, not 8)
    turn = assigning()
    with anyio.move_on_after(app.db.write_wait_s) as waited:      # (only the wait for a turn)
        await turn.acquire()
    if waited.cancelled_caught:
        raise Busy(f"{ASSIGNING_AT_ONCE} assignments at once in this process for {app.db.write_wait_s:.0f} s")
    try:
        return await run_in_threadpool(assign)
    finally:
        turn.release()


@router.post("/s/{study_id}/events", status_code=204)
def page_event(body: EventIn, s: StudyDep, request: Request, app: AppState, t: Now):
    api.page_event(app.db, s, request.cookies, body.kind, body.game, body.client_ms, body.detail, t)
    return Response(status_code=204)


@router.post("/s/{study_id}/ping", status_code=204)
def ping(s: StudyDep, request: Request, app: AppState, t: Now):
    api.ping(app.db, s, request.cookies, t)
    return Response(status_code=204)


@router.get("/games/{token}", response_model=GameOut, **LEAN)
def get_game(token: str, request: Request, app: AppState, t: Now):
    return lean(GameOut, api.game_state(app.db, app.studies, token, request.cookies, t))


@router.post("/games/{token}/start", response_model=GameOut, **LEAN)
def start_game(token: str, request: Request, app: AppState, t: Now):
    return lean(GameOut, api.start(app.db, app.studies, token, request.cookies, t))


@router.post("/games/{token}/moves", response_model=GameOut, **LEAN)
def make_move(token: str, body: MoveIn, request: Request, app: AppState, t: Now):
    return lean(GameOut, api.move(app.db, app.studies, token, request.cookies, body.step, body.action,
                                    body.reaction_ms, t))


@router.post("/games/{token}/timeout", response_model=GameOut, **LEAN)
def clock_ran_out(token: str, request: Request, app: AppState, t: Now):
    """The browser's countdown reached zero: the server ends the game if its own clock agrees
    (if not, the answer says how much time is really left)."""
    return lean(GameOut, api.game_state(app.db, app.studies, token, request.cookies, t))


@router.get("/img/{token}", include_in_schema=False)
def patch_image(token: str, request: Request, app: AppState):
    png = api.patch_png(app.db, app.studies, token, request.cookies)
    return Response(png, media_type="image/png", headers={"cache-control": "private, max-age=86400"})
