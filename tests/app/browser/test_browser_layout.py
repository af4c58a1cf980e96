"""The game screen fits the window, in headless Chromium, at laptop, desktop, tablet and phone
sizes (portrait and landscape): for each size a participant starts a practice game and every
game element (the current and goal patches, the map, the 8 move buttons, the clock, the status
box) lies inside the window with nothing to scroll, before and after wandering 5 cells off the
area and with a message shown, and the ring and map keep their place. Screenshots go to tests/artifacts/ (or
$AIRLOC_ARTEFACTS): look at them."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from app.main import create_app
from app.screenshot import CHROMIUM
from app.settings import Settings
from helpers import ARTIFACTS, build_test_dataset, running_server, shot, start_and_goal, study_toml
from model.env.grid import ACTIONS, move
from pgtest import db_url

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(not CHROMIUM.exists(), reason="/usr/bin/chromium is absent (apt-get install chromium, "
                                                      "or `make browser`)"),
]

ARTEFACTS = Path(os.environ.get("AIRLOC_ARTEFACTS") or ARTIFACTS)
# (width, height, touch): the window's inside, as a page sees it (1280x633 is a 1280x720 window)
VIEWPORTS = [(1280, 633, False), (1366, 768, False), (1920, 1080, False), (1024, 768, False),
             (390, 844, True), (844, 390, True)]
ELEMENTS = {"current": "#current", "goal": "#goal", "map": ".mapview", "timer": "#timer",
            "moves": ".hud-item", "status": "#status", "ring": ".ring"}

MEASURE = """(sel) => {
  const box = (el) => { const r = el.getBoundingClientRect(); return [r.left, r.top, r.right, r.bottom]; };
  const out = {};
  for (const [k, s] of Object.entries(sel)) out[k] = box(document.querySelector(s));
  out.nb = [...document.querySelectorAll('.nb')].map(box);
  const keys = document.querySelector('.game .keys');
  return { boxes: out, w: innerWidth, h: innerHeight, sw: document.scrollingElement.scrollWidth,
           sh: document.scrollingElement.scrollHeight, keys: keys.offsetParent !== null,
           live: document.getElementById('status').getAttribute('aria-live') };
}"""


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("layout")
    ds = build_test_dataset(tmp / "data")
    f = tmp / "study.toml"
    f.write_text(study_toml(ds.path, per_difficulty={2: 1, 4: 1}))
    app = create_app(Settings(database_url=db_url(tmp), studies=[f]))
    with running_server(app) as url:
        yield url, app


def inside(b, w, h) -> bool:
    return b[0] >= 0 and b[1] >= 0 and b[2] <= w + 0.5 and b[3] <= h + 0.5 and b[2] > b[0] and b[3] > b[1]


def overlap(a, b) -> bool:
    return min(a[2], b[2]) - max(a[0], b[0]) > 0.5 and min(a[3], b[3]) - max(a[1], b[1]) > 0.5


def check_fits(page, touch: bool) -> dict:
    m = page.evaluate(MEASURE, ELEMENTS)
    w, h, boxes = m["w"], m["h"], m["boxes"]
    assert m["sh"] <= h and m["sw"] <= w, f"the page scrolls: {m['sw']}x{m['sh']} in {w}x{h}"
    for name, b in list(boxes.items()):
        for one in (b if name == "nb" else [b]):
            assert inside(one, w, h), f"{name} {one} is not inside the {w}x{h} window"
    for b in boxes["nb"]:
        assert b[2] - b[0] >= 44 and b[3] - b[1] >= 44, f"a move button is smaller than 44 px: {b}"
    parts = ["ring", "goal", "map", "status", "timer"]
    for i, a in enumerate(parts):
        for b in parts[i + 1:]:
            assert not overlap(boxes[a], boxes[b]), (a, boxes[a], b, boxes[b])
    if w > h:   # landscape: everything in one row, beside the ring
        ring = boxes["ring"]
        for k in ("goal", "map", "status", "timer"):
            assert boxes[k][0] >= ring[2] and boxes[k][1] < ring[3], (k, boxes[k], ring)
    assert m["keys"] is (not touch), "the keyboard legend shows on a touch screen, or not with a mouse"
    assert m["live"] == "polite"
    return boxes


def one_move(page, action: int, touch: bool) -> None:
    before = int(page.inner_text("#moves-left"))
    (page.tap if touch else page.click)(f".nb[data-action='{action}']")
    page.wait_for_function(
        "([n]) => document.getElementById('app').dataset.busy === '0' &&"
        " Number(document.getElementById('moves-left').textContent) === n - 1", arg=[before], timeout=5000)


def wander(start, goal, rows: int, cols: int, max_moves: int, off: int = 5) -> list[int]:
    """The fewest moves in one straight direction that end `off` cells outside the area without
    passing the goal, and leave the game running."""
    best = None
    for a in range(len(ACTIONS)):
        pos, path = tuple(start), []
        while len(path) < max_moves - 1:
            pos = move(pos, a)
            path.append(a)
            if pos == tuple(goal):
                break
            dr = max(-pos[0], pos[0] - rows + 1, 0)
            dc = max(-pos[1], pos[1] - cols + 1, 0)
            if max(dr, dc) >= off:
                if best is None or len(path) < len(best):
                    best = path
                break
    assert best is not None, (start, goal)
    return best


@pytest.fixture(scope="module")
def server7(tmp_path_factory):
    """A study on a 7 x 7 grid (T = 14): one 700 px area per split, prepared to 360 px."""
    tmp = tmp_path_factory.mktemp("layout7")
    ds = build_test_dataset(tmp / "data", sizes=((710, 705),) * 3, grid=7)
    f = tmp / "study.toml"
    f.write_text(study_toml(ds.path, per_difficulty={2: 1, 6: 1}).replace(
        "time_limit_s = 60", "time_limit_s = 60\nmax_moves = 14"))
    app = create_app(Settings(database_url=db_url(tmp), studies=[f]))
    with running_server(app) as url:
        yield url, app


@pytest.mark.parametrize("width,height,touch", VIEWPORTS, ids=[f"{w}x{h}" for w, h, _ in VIEWPORTS])
def test_game_fits_the_window(server, browser, width, height, touch):
    play_and_check(*server, browser, width, height, touch, f"layout-{width}x{height}")


@pytest.mark.parametrize("width,height,touch", [VIEWPORTS[0], VIEWPORTS[4]], ids=["1280x633", "390x844"])
def test_a_7x7_game_fits_the_window(server7, browser, width, height, touch):
    """The map draws the study's grid (7 x 7 here) in the same box, at a laptop and a phone size."""
    url, app = server7
    play_and_check(url, app, browser, width, height, touch, f"layout7-{width}x{height}")


def play_and_check(url, app, browser, width: int, height: int, touch: bool, name: str) -> None:
    ctx = browser.new_context(viewport={"width": width, "height": height}, has_touch=touch, is_mobile=touch)
    page = ctx.new_page()
    problems = []
    page.on("pageerror", lambda e: problems.append(f"page error: {e}"))
    page.on("console", lambda msg: problems.append(msg.text) if msg.type == "error" else None)
    page.goto(f"{url}/s/t?participant={name}")
    page.click("#consent-accept")
    page.wait_for_url("**/s/t/instructions")
    shot(page, f"{name}-0-instructions", ARTEFACTS)
    page.goto(f"{url}/s/t/play")
    page.click("#btn-practice")
    page.click("#btn-start")
    page.locator("#screen-game").wait_for(state="visible")
    page.wait_for_function("() => document.getElementById('current').complete")
    shot(page, f"{name}-1-start", ARTEFACTS)
    first = check_fits(page, touch)

    game = page.evaluate("() => fetch('/api/s/t/session').then(r => r.json()).then(s => s.current)")
    start, goal = start_and_goal(app, game["game"])
    for a in wander(start, goal, game["grid"]["rows"], game["grid"]["cols"], game["max_moves"]):
        one_move(page, a, touch)
    assert page.get_attribute("#app", "data-game") == "playing"
    assert page.is_visible("#offarea")
    shot(page, f"{name}-2-wandered", ARTEFACTS)
    later = check_fits(page, touch)
    for k in ("ring", "current", "goal", "map", "status", "timer"):
        assert max(abs(x - y) for x, y in zip(first[k], later[k])) < 0.5, f"{k} moved: {first[k]} -> {later[k]}"

    # Back mid-game: the game stays, and says so beside the board (one of the longest messages)
    page.go_back()
    page.wait_for_function("() => document.getElementById('status').textContent.includes('still running')")
    shot(page, f"{name}-3-message", ARTEFACTS)
    check_fits(page, touch)
    assert not problems, problems
    ctx.close()
