"""A study on a larger grid (issue 11): a study definition can point at a 7x7 dataset, and the web
game's API serves it: the 7x7 grid, difficulties up to 6, T = 14, patches at every cell."""

from __future__ import annotations

import warnings

import pytest

warnings.filterwarnings("ignore", message=".*httpx.*", category=DeprecationWarning)
from fastapi.testclient import TestClient  # noqa: E402

from app.main import create_app  # noqa: E402
from app.settings import Settings  # noqa: E402
from helpers import FakeClock, build_test_dataset, start_and_goal, study_toml  # noqa: E402
from model.env.grid import chebyshev, move  # noqa: E402
from pgtest import db_url  # noqa: E402


@pytest.fixture(scope="module")
def dataset7(tmp_path_factory):
    """One 700 px area per split, prepared to 360 px: 7 x 7 patches of 48 px, 4 px apart."""
    return build_test_dataset(tmp_path_factory.mktemp("data7"), sizes=((710, 705),) * 3, grid=7)


def test_the_helper_makes_a_7x7_dataset(dataset7):
    g = dataset7.grid
    assert (g.rows, g.cols, g.patch, g.gap, g.area_px) == (7, 7, 48, 4, 360)
    assert dataset7.areas.shape[1:] == (3, 360, 360)
    assert sorted({x.difficulty for x in dataset7.games("test", 14)}) == [1, 2, 3, 4, 5, 6]


def test_a_study_on_a_7x7_dataset_plays_through_the_api(dataset7, tmp_path):
    clock = FakeClock()
    f = tmp_path / "study.toml"
    f.write_text(study_toml(dataset7.path, per_difficulty={6: 1}).replace(
        "time_limit_s = 60", "time_limit_s = 60\nmax_moves = 14"))
    app = create_app(Settings(database_url=db_url(tmp_path), studies=[f]), clock=clock)
    c = TestClient(app, base_url="http://testserver")
    assert c.get("/s/t?participant=p1").status_code == 200
    assert c.post("/s/t/consent", data={"decision": "accept", "participant": "p1"},
                  follow_redirects=False).status_code == 303
    s = c.post("/api/s/t/scored").json()
    assert s["scored_total"] == 1
    token = c.get("/api/s/t/session").json()["current"]["game"]
    g = c.post(f"/api/games/{token}/start").json()
    assert g["grid"] == {"rows": 7, "cols": 7} and g["max_moves"] == 14 and g["moves_left"] == 14
    start, goal = start_and_goal(app, token)
    assert chebyshev(start, goal) == 6   # corner to corner: only a 7x7 grid has it
    while g["status"] == "playing":
        a = min(range(8), key=lambda a: chebyshev(move(tuple(g["position"]), a), goal))
        r = c.post(f"/api/games/{token}/moves", json={"step": g["moves_made"], "action": a, "reaction_ms": 300.0})
        assert r.status_code == 200, r.text
        g = r.json()
        assert g["on_area"]
        png = c.get(g["current_image"])
        assert png.status_code == 200 and png.headers["content-type"] == "image/png"
        clock.advance(1.0)
    assert g["outcome"] == "success" and g["moves_made"] == 6 and tuple(g["position"]) == goal
