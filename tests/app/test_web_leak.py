"""Fairness: over whole games, the browser receives only what the participant may see.

Every response (pages, static files, JSON, images; bodies and headers) is recorded and checked
against what the server knows: no area id, dataset hash, game key or goal cell; only cells
on the game's own path; only images of the goal and of visited cells, under random tokens."""

from __future__ import annotations

import io
import json
import re
import warnings

import numpy as np
import pytest
from PIL import Image
from sqlalchemy import select

warnings.filterwarnings("ignore", message=".*httpx.*")
from fastapi.testclient import TestClient  # noqa: E402

from app import models as m  # noqa: E402
from app.main import create_app  # noqa: E402
from app.schemas import GameOut, GridOut, SeenOut, SessionOut  # noqa: E402
from app.settings import Settings  # noqa: E402
from helpers import FakeClock, build_test_dataset, study_toml  # noqa: E402
from model.env.grid import chebyshev, move  # noqa: E402
from model.env.patches import patch_at  # noqa: E402
from pgtest import db_url  # noqa: E402

ALLOWED_KEYS = (set(GameOut.model_fields) | set(SessionOut.model_fields) | set(SeenOut.model_fields)
                | set(GridOut.model_fields) | {"error", "detail"})


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return build_test_dataset(tmp_path_factory.mktemp("data"))


def int_pairs(x, out):
    if isinstance(x, list) and len(x) == 2 and all(isinstance(v, int) and not isinstance(v, bool) for v in x):
        out.append(tuple(x))
    elif isinstance(x, list):
        for v in x:
            int_pairs(v, out)
    elif isinstance(x, dict):
        for v in x.values():
            int_pairs(v, out)
    return out


def keys(x, out):
    if isinstance(x, dict):
        out |= set(x)
        for v in x.values():
            keys(v, out)
    elif isinstance(x, list):
        for v in x:
            keys(v, out)
    return out


def test_whole_games_leak_nothing(dataset, tmp_path):
    clock = FakeClock()
    f = tmp_path / "s.toml"
    f.write_text(study_toml(dataset.path, per_difficulty={3: 1}))
    app = create_app(Settings(database_url=db_url(tmp_path), studies=[f]), clock=clock)
    seen_responses = []
    c = TestClient(app, base_url="http://testserver")

    def record(r):
        r.read()
        seen_responses.append(r)

    c.event_hooks = {"response": [record]}

    def goal_of(token):
        with app.state.sessions() as db:
            p = db.scalar(select(m.Play).where(m.Play.token == token))
            return p.game.goal_row, p.game.goal_col

    def wander(token):
        """Play a whole game without ever reaching the goal, stepping off the area once."""
        goal = goal_of(token)
        g = c.get(f"/api/games/{token}").json()
        while g["status"] == "playing":
            pos = tuple(g["position"])
            options = [a for a in range(8) if move(pos, a) != goal]
            # head away from the goal, and off the area when possible (it shows black there)
            a = max(options, key=lambda a: chebyshev(move(pos, a), goal) + 10 * (not app.state.studies["t"].grid.inside(move(pos, a))))
            g = c.post(f"/api/games/{token}/moves", json={"step": g["moves_made"], "action": a, "reaction_ms": 1}).json()
            for s in g["seen"]:
                c.get(s["image"])
            c.get(g["goal_image"])
            c.get("/api/s/t/session")          # as a reloaded page does
            clock.advance(1)
        return g

    # pages and static files too
    c.get("/s/t?participant=leaktest")
    c.post("/s/t/consent", data={"decision": "accept", "participant": "leaktest"})
    c.get("/s/t/instructions")
    c.get("/s/t/play")
    c.get("/static/js/game.js")
    c.get("/static/css/app.css")
    tokens = []
    for phase in ("practice", "scored"):
        if phase == "practice":
            g = c.post("/api/s/t/practice").json()
        else:
            g = c.post("/api/s/t/scored").json()["current"]
        assert set(g) <= {"game", "practice", "status", "grid", "max_moves", "time_limit_s", "number", "of"}
        c.post(f"/api/games/{g['game']}/start")
        end = wander(g["game"])
        assert end["outcome"] == "out_of_moves"
        tokens.append(g["game"])

    # what the server knows and the browser must not
    with app.state.sessions() as db:
        plays = {p.token: p for p in db.scalars(select(m.Play))}
        for p in plays.values():
            p.game, p.moves
        patch_tokens = db.scalars(select(m.PatchToken)).all()
    secrets = set(dataset.area_ids) | {dataset.hash, dataset.hash[:12], str(dataset.path)}
    secrets |= {p.game_key for p in plays.values()}
    paths = {t: {(p.game.start_row, p.game.start_col)} | {(x.to_row, x.to_col) for x in p.moves}
             for t, p in plays.items()}
    goals = {t: (p.game.goal_row, p.game.goal_col) for t, p in plays.items()}
    allowed_images = {f"/api/img/{pt.token}": pt for pt in patch_tokens}

    assert len(seen_responses) > 60
    n_images = 0
    for r in seen_responses:
        assert r.status_code < 400, (r.request.url, r.status_code, r.text[:200])
        head = "\n".join(f"{k}: {v}" for k, v in r.headers.items())
        for s in secrets:
            assert s not in head, (r.request.url, s)
        assert "etag" not in r.headers and "last-modified" not in r.headers or r.request.url.path.startswith("/static/")
        if "set-cookie" in r.headers:
            assert re.fullmatch(r"airloc_t=[A-Za-z0-9_-]{43};.*", r.headers["set-cookie"])
        ctype = r.headers.get("content-type", "")
        if ctype.startswith("image/png"):
            n_images += 1
            pt = allowed_images[r.request.url.path]
            play = next(p for p in plays.values() if p.id == pt.play_id)
            cell = (pt.row, pt.col)
            assert cell in paths[play.token] or (pt.role == "goal" and cell == goals[play.token])
            png = Image.open(io.BytesIO(r.content))
            assert png.size == (48, 48) and not png.text              # one patch, no metadata
            i = dataset.index_of(play.game.area_id)
            want = np.rint(patch_at(dataset.areas[i], dataset.grid, cell).transpose(1, 2, 0) * 255)
            assert np.array_equal(np.asarray(png.convert("RGB")), want.astype(np.uint8))
            continue
        body = r.text
        for s in secrets:
            assert s not in body, (r.request.url, s)
        if ctype.startswith("application/json") and body:
            data = json.loads(body)
            assert keys(data, set()) <= ALLOWED_KEYS, (r.request.url, keys(data, set()) - ALLOWED_KEYS)
            games = [data] if "game" in data else [data["current"]] if data.get("current") else []
            for g in games:
                for pair in int_pairs({k: v for k, v in g.items() if k != "grid"}, []):
                    assert pair in paths[g["game"]], (r.request.url, pair)
                assert goals[g["game"]] not in int_pairs(g, [])
                for url in re.findall(r"/api/img/[A-Za-z0-9_-]+", json.dumps(g)):
                    pt = allowed_images[url]
                    assert plays[g["game"]].id == pt.play_id
    assert n_images > 20

    # every image token is random and used once; a game's tokens: the goal and each cell visited
    assert all(len(pt.token) >= 24 for pt in patch_tokens)
    assert len({pt.token for pt in patch_tokens}) == len(patch_tokens)
    for t in tokens:
        mine = [pt for pt in patch_tokens if pt.play_id == plays[t].id]
        assert {(pt.row, pt.col) for pt in mine if pt.role == "seen"} == paths[t]
        assert [pt.role for pt in mine].count("goal") == 1
        assert any(not app.state.studies["t"].grid.inside(c) for c in paths[t])   # black patch served too
