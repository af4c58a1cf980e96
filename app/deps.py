"""Request dependencies, typed (`Annotated`): the app's services, the clock, the study.

None of them touches the database: every handler's database work is one transaction inside
one service call (app/db.py). They are `async` because they only look things up, so FastAPI
runs them on the event loop without a thread hop each.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from typing import Annotated, Any, Callable

from fastapi import Depends, Request
from fastapi.templating import Jinja2Templates

from app.db import Database
from app.errors import not_found
from app.services.studies import LoadedStudy
from app.settings import Settings


@dataclass
class Services:
    """What one app instance holds; `create_app` builds it, handlers get it as `AppState`."""

    settings: Settings
    studies: dict[str, LoadedStudy]
    clock: Callable[[], datetime]
    db: Database
    templates: Jinja2Templates
    runner: Any                      # app.services.agent_games.AgentGames
    credentials: Any                 # app.services.researcher_auth.Credentials
    throttle: Any                    # app.services.researcher_auth.LoginThrottle


async def services(request: Request) -> Services:
    return request.app.state.services


async def now(request: Request) -> datetime:
    return request.app.state.services.clock()


async def study(study_id: str, request: Request) -> LoadedStudy:
    s = request.app.state.services.studies.get(study_id)
    if s is None:
        raise not_found(f"no study {study_id!r} is served here")
    return s


AppState = Annotated[Services, Depends(services)]
Now = Annotated[datetime, Depends(now)]
StudyDep = Annotated[LoadedStudy, Depends(study)]
