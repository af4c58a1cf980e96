"""The picture of the game screen on the instructions page: a real screenshot of the game,
taken in headless Chromium from a throwaway server and database (`airloc study screenshot`)."""

from __future__ import annotations

import tempfile
from pathlib import Path

from sqlalchemy import select

from app import models as m
from app.local_server import running_server
from model.io import atomic_write_bytes

CHROMIUM = Path("/usr/bin/chromium")
BROWSER_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking"]
SIZE = (1200, 760)   # the browser window; the picture leaves out the study's title bar


def tour(start, goal, grid, n: int = 3) -> list[int]:
    """A few moves that stay on the area, see new cells and keep off the goal (the game goes
    on in the picture): toward the centre, then around it."""
    from model.env.grid import chebyshev, move

    centre, pos, seen, out = (grid.rows // 2, grid.cols // 2), tuple(start), {tuple(start), tuple(goal)}, []
    for _ in range(n):
        options = [a for a in range(8) if grid.inside(move(pos, a)) and move(pos, a) not in seen]
        a = min(options, key=lambda a: (chebyshev(move(pos, a), centre), a))
        pos = move(pos, a)
        seen.add(pos)
        out.append(a)
    return out


def game_screenshot(study_file: Path, out: Path, n_moves: int = 3, executable: Path = CHROMIUM) -> Path:
    """Play a practice game of `study_file` a few moves in, and save the game screen as PNG."""
    from playwright.sync_api import sync_playwright

    from app.main import create_app
    from app.settings import Settings

    if not executable.exists():
        raise FileNotFoundError(f"{executable} is absent: install Debian's chromium (make browser)")
    with tempfile.TemporaryDirectory() as tmp:
        app = create_app(Settings(database_url=f"sqlite:///{tmp}/shot.sqlite", studies=[Path(study_file)]))
        study = next(iter(app.state.studies))
        grid = app.state.studies[study].grid
        with running_server(app) as url, sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(executable), args=BROWSER_ARGS, headless=True)
            page = browser.new_page(viewport={"width": SIZE[0], "height": SIZE[1]})
            page.goto(f"{url}/s/{study}?participant=screenshot")
            page.click("#consent-accept")
            page.goto(f"{url}/s/{study}/play")
            page.click("#btn-practice")
            page.click("#btn-start")
            page.locator("#screen-game").wait_for(state="visible")
            start = page.evaluate(f"fetch('/api/s/{study}/session').then(r => r.json())")["current"]["start"]
            with app.state.sessions() as db:    # the server side knows the goal: avoid it
                g = db.scalar(select(m.Play).where(m.Play.status == m.STARTED)).game
                goal = (g.goal_row, g.goal_col)
            for a in tour(start, goal, grid, n_moves):
                n = page.locator("#moves-left").inner_text()
                page.click(f".nb[data-action='{a}']")
                page.wait_for_function("([n]) => document.getElementById('moves-left').textContent !== n"
                                       " || !document.getElementById('screen-result').hidden", arg=[n])
            page.wait_for_timeout(300)
            page.mouse.move(0, 0)
            top = page.locator("header.topbar").bounding_box()["height"]
            png = page.screenshot(clip={"x": 0, "y": top, "width": SIZE[0], "height": SIZE[1] - top})
            browser.close()
    atomic_write_bytes(out, png)
    return Path(out)
