"""The researcher pages in a real browser (headless Chromium driven by Playwright): login,
progress, games, the replay (stepping and playing, both paths, the probabilities), the
comparison page with its figure, exports, agents. Screenshots go to tests/artifacts/."""

from __future__ import annotations

import re
import warnings

import pytest

warnings.filterwarnings("ignore", message=".*httpx.*")
from fastapi.testclient import TestClient  # noqa: E402

from app.main import create_app  # noqa: E402
from app.settings import Settings  # noqa: E402
from app.screenshot import CHROMIUM  # noqa: E402
from helpers import (TEST_PASSWORD, agent_checkpoint, agents_toml, build_test_dataset,  # noqa: E402
                         running_server, shot, start_and_goal, study_toml, wait_for_agents)
from model.env.grid import chebyshev, move  # noqa: E402
from pgtest import db_url  # noqa: E402


pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(not CHROMIUM.exists(), reason="/usr/bin/chromium is absent (apt-get install chromium, "
                                                      "or `make browser`)"),
]


def play_all(app, who: str, styles: str) -> None:
    """A participant plays their scored games through the API: 's' heads for the goal, 'f' wanders."""
    c = TestClient(app, base_url="http://testserver")
    c.get(f"/s/t?participant={who}")
    c.post("/s/t/consent", data={"decision": "accept", "participant": who})
    sess = c.post("/api/s/t/scored").json()
    for style in styles:
        g = sess["current"]
        pos, goal = start_and_goal(app, g["game"])
        c.post(f"/api/games/{g['game']}/start")
        for step in range(10):
            options = [a for a in range(8) if move(pos, a) != goal] if style == "f" else range(8)
            a = min(options, key=lambda a: chebyshev(move(pos, a), goal) * (1 if style == "s" else -1))
            r = c.post(f"/api/games/{g['game']}/moves", json={"step": step, "action": a, "reaction_ms": 600 + 90 * step})
            pos = move(pos, a)
            if r.json()["status"] == "finished":
                break
        sess = c.get("/api/s/t/session").json()


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("rbrowser")
    ds = build_test_dataset(tmp / "data", sizes=((1520, 1010), (1020, 510), (1020, 510)))
    ck = agent_checkpoint(tmp / "ck" / "airloc.pt", seed=1)
    f = tmp / "study.toml"
    f.write_text(study_toml(ds.path, per_difficulty={1: 1, 2: 1, 3: 1, 4: 1})
                 + agents_toml(["privileged-random", f"airloc:{ck}", f"privileged-airloc:{ck}"], run_on_start=True))
    app = create_app(Settings(database_url=db_url(tmp), studies=[f], researcher_password=TEST_PASSWORD))
    for who, styles in (("alice", "sfss"), ("bob", "ffsf"), ("carol", "ssfs")):
        play_all(app, who, styles)
    with running_server(app) as url:       # its start queues the agents (run_on_start)
        wait_for_agents(app.state.runner, "t")
        yield url, app


def watch(page) -> list[str]:
    problems: list[str] = []
    page.on("console", lambda msg: problems.append(f"console {msg.type}: {msg.text}")
            if msg.type in ("error", "warning") else None)
    page.on("pageerror", lambda e: problems.append(f"page error: {e}"))
    page.on("response", lambda r: problems.append(f"{r.status} {r.url}") if r.status >= 400 else None)
    return problems


def test_researcher_pages_in_the_browser(server, browser):
    url, app = server
    page = browser.new_page(viewport={"width": 1360, "height": 900})
    problems = watch(page)
    page.on("dialog", lambda d: d.accept())

    page.goto(f"{url}/researcher/studies/t/stats")          # not logged in: the login page, then back here
    assert "/researcher/login?next=/researcher/studies/t/stats" in page.url
    page.fill("input[name=password]", "not the password")
    page.click("#login-submit")
    assert "Wrong user name or password" in page.inner_text("#login-error")
    problems.clear()                                        # the 401 of that wrong password was expected
    page.fill("input[name=password]", TEST_PASSWORD)
    shot(page, "r01-login")
    page.click("#login-submit")
    page.wait_for_url("**/researcher/studies/t/stats")

    # the comparison: the thesis's table, the paired tests, the figure
    rows = page.locator("#main-table tbody tr")
    assert rows.count() == 4 and rows.nth(0).inner_text().startswith("humans")
    assert page.locator("#paired-table tbody tr").count() == 3
    page.wait_for_function("() => { const i = document.getElementById('fig-difficulty'); "
                           "return i.complete && i.naturalWidth > 600; }")
    shot(page, "r02-comparison")

    # progress and participants
    page.goto(f"{url}/researcher/studies/t")
    assert page.locator("#participants tbody tr").count() == 3
    assert page.inner_text("[data-k='states.finished']") == "3"
    assert "8 / 8" in page.inner_text("#agents-table")
    shot(page, "r03-progress")
    page.click("#participants a >> text=bob")
    page.wait_for_url("**/participants/*")
    assert page.inner_text("h1") == "Participant bob"
    shot(page, "r03b-participant")
    page.click("#btn-delete")
    page.locator("#confirm-id").wait_for()
    shot(page, "r03c-delete-confirm")
    page.goto(f"{url}/researcher")
    assert "t" in page.inner_text("table.data tbody")
    shot(page, "r03d-dashboard")

    # games, filtered, and a replay
    page.goto(f"{url}/researcher/studies/t/games")
    assert page.locator("#games tbody tr").count() == 12
    page.select_option("select[name=participant]", "bob")
    page.click("#filters button")
    page.wait_for_url(re.compile(r".*participant=bob.*"))
    assert page.locator("#games tbody tr").count() == 4
    shot(page, "r04-games")
    page.select_option("select[name=outcome]", "success")
    page.click("#filters button")
    page.wait_for_url(re.compile(r".*outcome=success.*"))
    assert page.locator("#games tbody tr").count() == 1
    page.click(".replay-link")
    page.wait_for_url("**/replay/*")
    page.wait_for_function("() => document.getElementById('replay').dataset.loaded === '1'")
    assert page.locator("#col-human polyline.path").count() == 1
    assert page.inner_text("#step-label") .startswith("step 0 of ")
    # both compasses show 8 probabilities summing to 100 %, and the move taken next is marked
    for side in ("human", "agent"):
        assert page.locator(f"#col-{side} .compass .pc[data-action]").count() == 8
        total = page.evaluate(f"() => [...document.querySelectorAll('#col-{side} .pc[data-action]')]"
                              ".reduce((s, d) => s + parseFloat(d.title.split(': ')[1]), 0)")
        assert abs(total - 100) < 0.5, (side, total)
        assert page.locator(f"#col-{side} .pc.taken").count() == 1
    n = int(page.inner_text("#step-label").split(" of ")[1])   # a game won in one move has one step
    page.click("#btn-next")
    page.click("#btn-next")
    assert page.inner_text("#step-label").startswith(f"step {min(2, n)} of ")
    page.wait_for_function("() => [...document.querySelectorAll('.seen img')]"
                           ".every(i => i.complete && i.naturalWidth === 48)")     # the patches each saw, and the goal
    shot(page, "r05-replay-step2")
    page.keyboard.press("End")
    assert page.inner_text("#col-human .col-outcome").startswith("reached the goal")
    shot(page, "r06-replay-end")
    page.select_option("#agent-select", "privileged-airloc")
    page.wait_for_function("() => document.querySelector('#col-agent .col-title').textContent.includes('privileged-airloc')")
    page.click("#btn-play")
    page.wait_for_function("() => document.getElementById('btn-play').textContent.includes('Play')", timeout=20000)
    shot(page, "r07-replay-played")

    # exports and agents
    page.goto(f"{url}/researcher/studies/t/export")
    with page.expect_download() as dl:
        page.click("#dl-zip")
    assert dl.value.suggested_filename == "t-export.zip"
    page.check("input[name=practice]")
    assert page.get_attribute("#dl-moves", "href").endswith("/export/moves.csv?participants=completed&practice=1")
    shot(page, "r08-export")
    page.goto(f"{url}/researcher/studies/t/agents")
    assert page.locator("#agents-table tbody tr").count() == 3
    shot(page, "r09-agents")

    # a narrow screen
    phone = browser.new_page(viewport={"width": 420, "height": 900})
    phone.context.add_cookies(page.context.cookies())
    phone.goto(page.url.replace("/agents", "/stats"))
    shot(phone, "r10-comparison-narrow")
    phone.close()
    assert not problems, problems
