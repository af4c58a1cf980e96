"""Study options in a real browser (headless Chromium, issue 12): the instructions page reports
the device, the questionnaire after the last game is answered and lands in the export, the end
page shows the code and then goes to the completion URL by itself; a game left by closing the
page ends as abandoned. Screenshots go to tests/artifacts/ (or $AIRLOC_ARTEFACTS)."""

from __future__ import annotations

import csv
import io
import os
from pathlib import Path

import pytest
from sqlalchemy import select

from app import models as m
from app.main import create_app
from app.screenshot import CHROMIUM
from app.services import sweep
from app.settings import Settings
from helpers import (ARTIFACTS, TEST_PASSWORD, build_test_dataset, free_port, researcher_client,
                         running_server, shot, start_and_goal, study_toml)
from model.env.grid import chebyshev, move

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(not CHROMIUM.exists(), reason="/usr/bin/chromium is absent (apt-get install chromium, "
                                                      "or `make browser`)"),
]
ARTEFACTS = Path(os.environ.get("AIRLOC_ARTEFACTS") or ARTIFACTS)
QUESTIONNAIRE = '''
[questionnaire]
age = "required"
gender = "optional"
comments = "optional"
'''


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("options")
    ds = build_test_dataset(tmp / "data")
    port = free_port()
    done = f"http://127.0.0.1:{port}/static/img/favicon.svg?cc={{code}}"     # somewhere to land, on this server
    f = tmp / "study.toml"
    f.write_text(study_toml(ds.path, per_difficulty={1: 1}, redirect_url=done, auto_redirect=True,
                            redirect_delay_s=1, extra=QUESTIONNAIRE))
    app = create_app(Settings(database_url=f"sqlite:///{tmp}/db.sqlite", studies=[f],
                              researcher_password=TEST_PASSWORD))
    with running_server(app, port) as url:
        yield url, app


def running_token(app, who: str) -> str:
    with app.state.sessions() as db:
        return db.scalar(select(m.Play.token).where(m.Play.actor == who, m.Play.status == m.STARTED))


def test_questionnaire_round_trip_and_the_completion_redirect(server, browser):
    url, app = server
    page = browser.new_page(viewport={"width": 1280, "height": 720})
    problems = []
    page.on("pageerror", lambda e: problems.append(f"page error: {e}"))
    page.on("response", lambda r: problems.append(f"{r.status} {r.url}") if r.status >= 400 else None)
    page.on("dialog", lambda d: d.accept())

    page.goto(f"{url}/s/t?participant=q1")
    page.click("#consent-accept")
    page.wait_for_url("**/s/t/instructions")
    page.click("#to-practice")                      # waits for the device report, then goes on
    page.wait_for_url("**/s/t/play")
    page.click("#btn-scored")
    page.locator("#btn-start").wait_for(state="visible")
    page.click("#btn-start")
    page.locator("#screen-game").wait_for(state="visible")
    tok = running_token(app, "q1")
    pos, goal = start_and_goal(app, tok)
    a = min(range(8), key=lambda a: chebyshev(move(pos, a), goal))
    page.click(f".nb[data-action='{a}']")          # difficulty 1: one move reaches the goal
    page.locator("#screen-result").wait_for(state="visible")
    page.click("#btn-next")

    page.wait_for_url("**/s/t/questionnaire")
    page.locator("#q-submit").wait_for(state="visible")
    shot(page, "o1-questionnaire", ARTEFACTS)
    page.fill("textarea[name=comments]", "Hard to see the roofs")
    page.evaluate("() => document.getElementById('questionnaire-form').noValidate = true")   # the server checks too
    page.click("#q-submit")
    assert page.locator("#q-problems").is_visible() and "Please answer this question." in page.inner_text("#q-age")
    assert page.input_value("textarea[name=comments]") == "Hard to see the roofs"        # kept for the retry
    page.check("input[name=age][value='35–44']")
    page.click("#q-submit")

    page.wait_for_url("**/s/t/done")
    code = page.inner_text("#completion-code").strip()
    assert "You will be taken back" in page.inner_text("#redirecting")
    shot(page, "o2-done-redirecting", ARTEFACTS)
    page.wait_for_url(f"**/favicon.svg?cc={code}", timeout=10_000)          # by itself, after 1 s
    assert problems == [f"400 {url}/s/t/questionnaire"], problems      # only the answer left out on purpose

    rc, _ = researcher_client(app, base_url=url)
    answers = list(csv.DictReader(io.StringIO(rc.get("/researcher/studies/t/export/questionnaire.csv").text)))
    assert {a["question"]: a["answer"] for a in answers} == {"age": "35–44", "gender": "", "comments":
                                                            "Hard to see the roofs"}
    people = list(csv.DictReader(io.StringIO(rc.get("/researcher/studies/t/export/participants.csv").text)))
    assert [(p["participant"], p["status"]) for p in people] == [("q1", "completed")]
    assert (people[0]["device_viewport_w"], people[0]["device_viewport_h"], people[0]["device_ok"]) == (
        "1280", "720", "true")
    assert people[0]["device_pointer"] in ("fine", "coarse", "none") and float(people[0]["device_pixel_ratio"]) > 0
    page.close()


def test_closing_the_page_mid_game_is_abandoned(server, browser):
    url, app = server
    ctx = browser.new_context(viewport={"width": 1280, "height": 720})
    page = ctx.new_page()
    page.goto(f"{url}/s/t?participant=closer")
    page.click("#consent-accept")
    page.wait_for_url("**/s/t/instructions")
    page.click("#to-practice")
    page.wait_for_url("**/s/t/play")
    page.click("#btn-practice")
    page.click("#btn-start")
    page.locator("#screen-game").wait_for(state="visible")
    tok = running_token(app, "closer")
    page.goto("about:blank")                         # the participant leaves: pagehide sends `unload`
    for _ in range(50):
        with app.state.sessions() as db:
            play = db.scalar(select(m.Play).where(m.Play.token == tok))
            kinds = [e.kind for e in db.scalars(select(m.Event).where(m.Event.participant_id == play.participant_id))]
            deadline = play.deadline_at
        if "unload" in kinds:
            break
        page.wait_for_timeout(100)
    ctx.close()
    assert "unload" in kinds
    later = lambda: deadline.__class__.fromtimestamp(deadline.timestamp() + 30, deadline.tzinfo)  # noqa: E731
    sweep.run_committed(app.state.sessions, app.state.studies, later)
    with app.state.sessions() as db:
        assert db.scalar(select(m.Play).where(m.Play.token == tok)).outcome == "abandoned"
