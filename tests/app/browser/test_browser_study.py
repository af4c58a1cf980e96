"""The study in a real browser: headless Chromium (Debian's /usr/bin/chromium) driven by
Playwright against a real server on a free port. Consent, instructions, a practice game by
clicking, scored games by keys, a reload mid-game, the end page; then the database rows.
Screenshots go to tests/artifacts/ (look at them)."""

from __future__ import annotations

import os

import pytest
from sqlalchemy import select

from app import models as m
from app.main import create_app
from app.settings import Settings
from app.screenshot import CHROMIUM
from helpers import build_test_dataset, running_server, shot, study_toml
from model.env.grid import move
from pgtest import db_url

KEYS = {"w": 0, "e": 1, "d": 2, "c": 3, "x": 4, "z": 5, "a": 6, "q": 7}

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(not CHROMIUM.exists(), reason="/usr/bin/chromium is absent (apt-get install chromium, "
                                                      "or `make browser`)"),
]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("browser")
    ds = build_test_dataset(tmp / "data")
    f = tmp / "study.toml"
    f.write_text(study_toml(ds.path, per_difficulty={2: 1, 4: 1}))
    app = create_app(Settings(database_url=db_url(tmp), studies=[f]))
    with running_server(app) as url:
        yield url, app


def moves_left(page) -> int:
    return int(page.locator("#moves-left").inner_text())


def one_move(page, do) -> bool:
    """Make one move with `do()`; wait until the server's answer is shown. False once the game is over."""
    before = moves_left(page)
    do()
    try:
        page.wait_for_function(
            "([n]) => document.getElementById('app').dataset.busy === '0' &&"
            " Number(document.getElementById('moves-left').textContent) === n - 1", arg=[before], timeout=5000)
    except Exception:
        shot(page, "zz-failed-move")
        raise
    return page.get_attribute("#app", "data-game") == "playing"


def key_off_goal(app, external_id: str) -> str:
    """A key whose move does not reach the goal of the running game (asked of the server)."""
    with app.state.sessions() as db:
        play = db.scalar(select(m.Play).where(m.Play.actor == external_id, m.Play.status == m.STARTED))
        pos = (play.moves[-1].to_row, play.moves[-1].to_col) if play.moves else (play.game.start_row, play.game.start_col)
        goal = (play.game.goal_row, play.game.goal_col)
    return next(k for k, a in KEYS.items() if move(pos, a) != goal)


def wait_result(page):
    page.locator("#screen-result").wait_for(state="visible")


def test_study_in_the_browser(server, browser):
    url, app = server
    page = browser.new_page(viewport={"width": 1280, "height": 860})
    problems = []
    page.on("console", lambda msg: problems.append(f"console {msg.type}: {msg.text}")
            if msg.type in ("error", "warning") else None)
    page.on("pageerror", lambda e: problems.append(f"page error: {e}"))
    page.on("response", lambda r: problems.append(f"{r.status} {r.url}") if r.status >= 400 else None)
    page.on("dialog", lambda d: d.accept())

    # consent and instructions
    page.goto(f"{url}/s/t?PROLIFIC_PID=browser1&STUDY_ID=st&SESSION_ID=se")
    assert "You agree to play a few games." in page.inner_text("main")
    shot(page, "01-consent")
    page.click("#consent-accept")
    page.wait_for_url("**/s/t/instructions")
    img_ok = page.evaluate("() => { const i = document.querySelector('.screenshot img'); "
                           "return i.complete && i.naturalWidth > 600; }")
    assert img_ok, "the instructions' screenshot did not load"
    shot(page, "02-instructions")
    page.click("#to-practice")
    page.wait_for_url("**/s/t/play")

    # a practice game, by clicking the squares around the centre
    page.locator("#btn-practice").wait_for(state="visible")
    shot(page, "03-lobby")
    page.click("#btn-practice")
    page.locator("#btn-start").wait_for(state="visible")
    assert page.inner_text("#ready-title") == "Practice game"
    page.click("#btn-start")
    page.locator("#screen-game").wait_for(state="visible")
    assert moves_left(page) == 10 and page.inner_text("#phase-label") == "Practice game"
    shot(page, "04-practice-start")
    clicks = 0
    for action in [2, 3, 4, 4, 4, 4, 6, 6, 6, 6]:     # right, down-right, then down off the area...
        clicks += 1
        if not one_move(page, lambda: page.click(f".nb[data-action='{action}']")):
            break
        if clicks == 5:
            shot(page, "05-practice-midgame")
    wait_result(page)
    shot(page, "06-practice-result")
    practice_moves = clicks

    # the scored games, by keys; a reload in the middle of the first one
    page.click("#btn-scored-2")
    page.locator("#btn-start").wait_for(state="visible")
    assert page.inner_text("#ready-title") == "Game 1 of 2"
    page.keyboard.press("Space")
    page.locator("#screen-game").wait_for(state="visible")
    keys = iter("caqwezxdcqe")
    pressed = 0
    for _ in range(2):     # two moves that keep the game going, then a reload
        pressed += 1
        key = key_off_goal(app, "browser1")
        assert one_move(page, lambda: page.keyboard.press(key))
    before = (moves_left(page), page.locator(".mc.seen").count())
    page.wait_for_timeout(1100)     # the clock runs on while the page reloads
    page.reload()
    page.locator("#screen-game").wait_for(state="visible")
    after = (moves_left(page), page.locator(".mc.seen").count())
    assert after == before, "the reloaded page did not resume the same game state"
    assert int(page.inner_text("#time-left")) < 60
    shot(page, "07-scored-after-reload")
    while one_move(page, lambda: page.keyboard.press(next(keys))):
        pressed += 1
    pressed += 1
    wait_result(page)
    shot(page, "08-scored-result")
    assert page.inner_text("#btn-next").startswith("Next game")
    page.keyboard.press("Space")
    page.locator("#btn-start").wait_for(state="visible")
    assert page.inner_text("#ready-title") == "Game 2 of 2"
    page.click("#btn-start")
    page.locator("#screen-game").wait_for(state="visible")
    second = 0
    for action in [0, 0, 0, 1, 1, 1, 7, 7, 7, 7]:
        second += 1
        key = {0: "w", 1: "e", 7: "q"}[action]
        if not one_move(page, lambda: page.keyboard.press(key)):
            break
    wait_result(page)
    assert page.inner_text("#btn-next").startswith("Finish")
    page.click("#btn-next")
    page.wait_for_url("**/s/t/done")
    code = page.inner_text("#completion-code").strip()
    shot(page, "09-done")

    # a narrow screen still shows the whole game
    phone = browser.new_page(viewport={"width": 390, "height": 844})
    phone.goto(f"{url}/s/t?participant=phone1")
    phone.click("#consent-accept")
    phone.goto(f"{url}/s/t/play")
    phone.click("#btn-practice")
    phone.click("#btn-start")
    phone.locator("#screen-game").wait_for(state="visible")
    shot(phone, "10-phone-game")
    phone.close()

    assert not problems, problems

    # what the database holds
    with app.state.sessions() as db:
        p = db.scalar(select(m.Participant).where(m.Participant.external_id == "browser1"))
        assert (p.state, p.id_source, p.prolific_study_id, p.prolific_session_id) == ("finished", "prolific", "st", "se")
        assert p.completion_code == code
        plays = sorted(p.plays, key=lambda x: x.ordinal)
        assert [x.practice for x in plays] == [True, False, False]
        assert [len(x.moves) for x in plays] == [practice_moves, pressed, second]
        assert all(x.status == "finished" and x.outcome in ("success", "out_of_moves") for x in plays)
        for x in plays:
            for mv in x.moves:
                assert 0 < mv.reaction_ms < 30_000 and 0 < mv.time_left_s <= 60
        assert sorted(x.game.difficulty for x in plays[1:]) == [2, 4]
        # the practice path went off the area: it was played by the same rules as the agents'
        kinds = [e.kind for e in db.scalars(select(m.Event).where(m.Event.participant_id == p.id))]
        for k in ("consented", "page_load", "reload", "game_shown", "result_shown", "scored_started", "finished"):
            assert k in kinds, (k, kinds)
