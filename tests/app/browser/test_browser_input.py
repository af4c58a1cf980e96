"""Input on the game page, in headless Chromium: key presses during a pending move are queued
(two fast presses make two moves, in order), keys follow the letter on the key (`e.key`: AZERTY's
A moves left) with the key's place (`e.code`) only for the number pad and other alphabets,
labels come from the rules' action table, focus stays on the ring after a click, Back mid-game
stays in the game, and two tabs on one game agree: the stale one catches up and says so in
plain words, never the server's text; a game that ends in one tab ends in the other."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from sqlalchemy import select

from app import models as m
from app.main import create_app
from app.screenshot import CHROMIUM
from app.settings import Settings
from helpers import ARTIFACTS, build_test_dataset, running_server, shot, start_and_goal, study_toml
from model.env.grid import ACTION_TABLE, action_table, chebyshev, move
from pgtest import db_url

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(not CHROMIUM.exists(), reason="/usr/bin/chromium is absent (apt-get install chromium, "
                                                      "or `make browser`)"),
]

ARTEFACTS = Path(os.environ.get("AIRLOC_ARTEFACTS") or ARTIFACTS)
MOVED = "This game moved on in another tab; showing where it is now."
ENDED = "This game ended in another tab; here is how it went."
RAW = ("already played", "step ", "this request", "action ", "request failed")


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("input")
    ds = build_test_dataset(tmp / "data")
    f = tmp / "study.toml"
    f.write_text(study_toml(ds.path, per_difficulty={2: 1, 4: 1}))
    app = create_app(Settings(database_url=db_url(tmp), studies=[f]))
    with running_server(app) as url:
        yield url, app


class Tab:
    """One browser tab of a participant, with what the server knows of its game."""

    def __init__(self, page, app):
        self.page, self.app = page, app
        self.problems = []
        page.on("pageerror", lambda e: self.problems.append(f"page error: {e}"))

    def start_practice(self, url: str, name: str) -> "Tab":
        p = self.page
        p.goto(f"{url}/s/t?participant={name}")
        p.click("#consent-accept")
        p.wait_for_url("**/s/t/instructions")
        p.goto(f"{url}/s/t/play")
        p.click("#btn-practice")
        p.click("#btn-start")
        return self.wait_game()

    def wait_game(self) -> "Tab":
        self.page.locator("#screen-game").wait_for(state="visible")
        self.token = self.page.evaluate("() => fetch('/api/s/t/session').then(r => r.json()).then(s => s.current.game)")
        self.start, self.goal = start_and_goal(self.app, self.token)
        return self

    def server(self) -> dict:
        return self.page.evaluate("(t) => fetch('/api/games/' + t).then(r => r.json())", self.token)

    def pos(self) -> tuple[int, int]:
        return tuple(self.server()["position"])

    def shown_moves_left(self) -> int:
        return int(self.page.inner_text("#moves-left"))

    def wait_moves_left(self, n: int) -> None:
        self.page.wait_for_function(
            "([n]) => document.getElementById('app').dataset.busy !== '1' &&"
            " Number(document.getElementById('moves-left').textContent) === n", arg=[n], timeout=5000)

    def keydowns(self, *events: dict) -> None:
        """Key events dispatched in one task: every one after the first arrives while a move is pending."""
        self.page.evaluate("(evs) => { for (const e of evs) document.dispatchEvent("
                           "new KeyboardEvent('keydown', Object.assign({bubbles: true, cancelable: true}, e))); }",
                           list(events))

    def status(self) -> str:
        return self.page.inner_text("#status").strip()

    def safe(self, pos, n: int = 1, avoid=()) -> list[int]:
        """n different actions, none of whose moves (made in turn from pos) reaches the goal."""
        out, here = [], tuple(pos)
        for _ in range(n):
            a = next(a for a in range(8) if a not in out and a not in avoid and move(here, a) != self.goal)
            out.append(a)
            here = move(here, a)
        return out


def key(a: int) -> str:
    return ACTION_TABLE[a].key.lower()


def test_fast_presses_are_queued_and_keys_follow_the_letter(server, browser):
    url, app = server
    ctx = browser.new_context(viewport={"width": 1280, "height": 633})
    tab = Tab(ctx.new_page(), app).start_practice(url, "keys1")
    page = tab.page

    # the labels on the ring and in the legend are the rules' table, served into the page
    assert json.loads(page.get_attribute("#app", "data-actions")) == action_table()
    for a in ACTION_TABLE:
        assert page.inner_text(f".nb[data-action='{a.id}'] kbd") == a.key
        assert page.get_attribute(f".nb[data-action='{a.id}']", "aria-label").startswith(f"Move {a.name} ({a.key})")
    assert page.locator(".keys kbd").all_inner_texts() == ["Q", "W", "E", "A", "D", "Z", "X", "C"]

    # two real key presses in quick succession: two moves, in order
    left = tab.shown_moves_left()
    pos = tab.pos()
    a1, a2 = tab.safe(pos, 2)
    page.keyboard.press(key(a1))
    page.keyboard.press(key(a2))
    tab.wait_moves_left(left - 2)
    path = [tuple(c) for c in tab.server()["path"]]
    assert path[-3:] == [pos, move(pos, a1), move(move(pos, a1), a2)]

    # two key events in one task: the second certainly arrives while the first move is pending
    pos = path[-1]
    a1, a2 = tab.safe(pos, 2)
    tab.keydowns({"key": key(a1), "code": ACTION_TABLE[a1].codes[0]}, {"key": key(a2), "code": ACTION_TABLE[a2].codes[0]})
    tab.wait_moves_left(left - 4)
    path = [tuple(c) for c in tab.server()["path"]]
    assert path[-3:] == [pos, move(pos, a1), move(move(pos, a1), a2)]

    # AZERTY: the key labelled A (where QWERTY has Q) types "a" and moves left; Q (QWERTY's A) up-left.
    # A letter of another alphabet and the number pad go by the key's place.
    probes = [({"key": "a", "code": "KeyQ"}, 6), ({"key": "q", "code": "KeyA"}, 7),
              ({"key": "ц", "code": "KeyW"}, 0), ({"key": "8", "code": "Numpad8"}, 0)]
    n = left - 4
    for ev, want in probes:
        pos = tab.pos()
        if move(pos, want) == tab.goal:        # keep the game going: step aside first
            page.keyboard.press(key(tab.safe(pos, avoid=(want,))[0]))
            n -= 1
            tab.wait_moves_left(n)
            pos = tab.pos()
        tab.keydowns(ev)
        n -= 1
        tab.wait_moves_left(n)
        assert tab.pos() == move(pos, want), (ev, want)
    assert page.get_attribute("#app", "data-game") == "playing"

    with app.state.sessions() as db:
        play = db.scalar(select(m.Play).where(m.Play.token == tab.token))
        assert all(0 <= mv.reaction_ms < 30_000 for mv in play.moves)
    assert not tab.problems, tab.problems
    ctx.close()


def test_focus_stays_on_the_ring_and_back_stays_in_the_game(server, browser):
    url, app = server
    ctx = browser.new_context(viewport={"width": 1366, "height": 768})
    tab = Tab(ctx.new_page(), app).start_practice(url, "focus1")
    page = tab.page
    left = tab.shown_moves_left()
    a = tab.safe(tab.pos())[0]
    page.click(f".nb[data-action='{a}']")
    tab.wait_moves_left(left - 1)
    assert page.evaluate("() => document.activeElement.dataset.action") == str(a)
    # a key press after the click still moves, and focus is still on the ring
    b = tab.safe(tab.pos())[0]
    page.keyboard.press(key(b))
    tab.wait_moves_left(left - 2)
    assert page.evaluate("() => document.activeElement.classList.contains('nb')")

    page.go_back()
    page.wait_for_function("() => document.getElementById('status').textContent.includes('still running')")
    assert page.url.endswith("/s/t/play") and page.is_visible("#screen-game")
    shot(page, "input-back-mid-game", ARTEFACTS)
    c = tab.safe(tab.pos())[0]
    page.keyboard.press(key(c))
    tab.wait_moves_left(left - 3)
    assert not tab.problems, tab.problems
    ctx.close()


def test_two_tabs_on_one_game_agree(server, browser):
    url, app = server
    ctx = browser.new_context(viewport={"width": 1280, "height": 633})
    a = Tab(ctx.new_page(), app).start_practice(url, "tabs1")
    b = Tab(ctx.new_page(), app)
    b.page.goto(f"{url}/s/t/play")
    b.wait_game()
    assert b.token == a.token
    left = a.shown_moves_left()
    assert b.shown_moves_left() == left

    # a move in one tab: the other catches up at once, and says why its board changed
    a.page.keyboard.press(key(a.safe(a.pos())[0]))
    a.wait_moves_left(left - 1)
    b.wait_moves_left(left - 1)
    assert b.status() == MOVED

    # a move neither tab has heard of; then a key press in the stale tab: refused by the
    # server (step_taken), and the tab shows the game as it is, in plain words
    pos = a.pos()
    behind, other = a.safe(pos, 2)
    step = a.server()["moves_made"]
    r = a.page.evaluate("([t, s, x]) => fetch('/api/games/' + t + '/moves', {method: 'POST', headers: {'content-type':"
                        " 'application/json'}, body: JSON.stringify({step: s, action: x})}).then(r => r.status)",
                        [a.token, step, behind])
    assert r == 200
    b.page.keyboard.press(key(other))
    b.wait_moves_left(left - 2)
    assert b.status() == MOVED
    assert [tuple(c) for c in b.server()["path"]][-1] == move(pos, behind)
    shot(b.page, "input-stale-tab", ARTEFACTS)
    # the other stale tab catches up when it gets the focus back
    a.page.evaluate("() => window.dispatchEvent(new Event('focus'))")
    a.wait_moves_left(left - 2)
    assert a.status() == MOVED

    # the game ends in tab a (walking to the goal): tab b ends it too, and its clock stops
    while a.page.get_attribute("#app", "data-game") == "playing":
        here = a.pos()
        step_to = next(x for x in range(8) if chebyshev(move(here, x), a.goal) < chebyshev(here, a.goal))
        n = a.shown_moves_left()
        a.page.keyboard.press(key(step_to))
        a.page.wait_for_function("([n]) => document.getElementById('app').dataset.busy === '0' && "
                                 "Number(document.getElementById('moves-left').textContent) === n - 1", arg=[n])
    a.page.locator("#screen-result").wait_for(state="visible")
    b.page.locator("#screen-result").wait_for(state="visible")
    assert b.page.inner_text("#result-note") == ENDED
    clock = b.page.inner_text("#time-left")
    b.page.wait_for_timeout(1200)
    assert b.page.inner_text("#time-left") == clock, "the clock runs on in the other tab"
    text = a.page.inner_text("#result-text")
    assert b.page.inner_text("#result-text") == text and "You reached the goal" in text
    assert " 1 moves" not in text and " 1 seconds" not in text
    shot(b.page, "input-ended-in-other-tab", ARTEFACTS)
    for t in (a, b):
        body = t.page.inner_text("body")
        assert not any(raw in body for raw in RAW), body
        assert not t.problems, t.problems
    ctx.close()


def test_a_move_needs_no_image_request(server, browser):
    """The new patch comes inline with the move's answer; the map and the move buttons reuse it:
    after the first screen, a move is one request, not two."""
    url, app = server
    ctx = browser.new_context(viewport={"width": 1280, "height": 633})
    page = ctx.new_page()
    tab = Tab(page, app).start_practice(url, "img-count")
    images: list[str] = []
    page.on("request", lambda r: images.append(r.url) if "/api/img/" in r.url else None)
    here, left = tab.pos(), tab.shown_moves_left()
    for a in tab.safe(here, 4):
        tab.keydowns({"key": key(a)})
        left -= 1
        tab.wait_moves_left(left)
    assert images == [], f"a move fetched patch images: {images}"
    src = page.get_attribute("#current", "src")
    assert src.startswith("data:image/png;base64,") and tab.problems == []
    ctx.close()
