"""Request dependencies of the researcher area: the logged-in session, CSRF checks, the study.

Pages without a session redirect to the login page; the researcher API and images answer
401 JSON. Nothing under /researcher is reachable with a participant's cookie.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from app import models as m
from app.deps import AppState, Now
from app.errors import ApiError
from app.services import researcher_auth as auth
from app.services.studies import LoadedStudy

CSRF_HEADER = "x-csrf-token"


class LoginRequired(Exception):
    def __init__(self, next_url: str):
        self.next_url = next_url


class PageError(Exception):
    """An error shown as a researcher page (not JSON)."""

    def __init__(self, status: int, title: str, text: str):
        self.status, self.title, self.text = status, title, text


def _is_api(request: Request) -> bool:
    return request.url.path.startswith(("/researcher/api/", "/researcher/img/"))


def researcher(request: Request, app: AppState, t: Now) -> m.ResearcherSession:
    """The logged-in session (a short write of its own: the last-seen time, or the expired
    session's removal; committed here, in this one thread call)."""
    secret = request.cookies.get(auth.COOKIE)
    s = None
    if secret:                  # no cookie: no database work at all
        with app.db.write() as db:
            s = auth.session_for(db, app.settings, secret, t)
    if s is None:
        if _is_api(request):
            raise ApiError(401, "login_required", "log in to the researcher area first (/researcher/login)")
        path = request.url.path + (f"?{request.url.query}" if request.url.query else "")
        raise LoginRequired(path)
    return s


def csrf_header(request: Request, s: m.ResearcherSession = Depends(researcher)) -> m.ResearcherSession:
    """For state-changing API calls from scripts."""
    if not auth.csrf_ok(s, request.headers.get(CSRF_HEADER)):
        raise ApiError(403, "csrf", "missing or wrong X-CSRF-Token header; reload the page")
    return s


async def checked_form(request: Request, s: m.ResearcherSession):
    """The posted form, once its CSRF token matches the session's."""
    form = await request.form()
    if not auth.csrf_ok(s, form.get("csrf")):
        raise PageError(403, "This form has expired", "The form was not sent from a page of this session (or "
                        "the session has changed). Go back, reload the page and try again.")
    return form


async def rstudy(study_id: str, request: Request) -> LoadedStudy:
    s = request.app.state.services.studies.get(study_id)
    if s is None:
        if _is_api(request):
            raise ApiError(404, "not_found", f"no study {study_id!r} is served here")
        raise PageError(404, "No such study", f"There is no study {study_id!r} on this server.")
    return s


Researcher = Annotated[m.ResearcherSession, Depends(researcher)]
CsrfResearcher = Annotated[m.ResearcherSession, Depends(csrf_header)]
RStudy = Annotated[LoadedStudy, Depends(rstudy)]
