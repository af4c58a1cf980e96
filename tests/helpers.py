"""Helpers for the tests and the benchmarks that run the study app: a settable clock, a study
file for any prepared dataset, a small generated dataset, researcher logins, agent checkpoints
and screenshots (for browser tests). A real server on a free local port: app/local_server.py."""

from __future__ import annotations

import time
from datetime import datetime, timedelta, timezone
from pathlib import Path

from app.local_server import free_port, running_server  # noqa: F401  (the tests import them from here)


ARTIFACTS = Path(__file__).resolve().parent / "artifacts"   # the browser tests' screenshots


def shot(page, name: str, folder: Path = ARTIFACTS) -> Path:
    """A full-page screenshot of a Playwright page, to look at after the tests."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{name}.png"
    page.screenshot(path=str(path), full_page=True)
    return path

class FakeClock:
    """A clock that moves only when told (tests of deadlines and release times)."""

    def __init__(self, start: datetime | None = None):
        self.now = start or datetime(2030, 1, 1, 12, 0, tzinfo=timezone.utc)

    def __call__(self) -> datetime:
        return self.now

    def advance(self, seconds: float) -> None:
        self.now += timedelta(seconds=seconds)


def study_toml(dataset: Path | str, study_id: str = "t", per_difficulty: dict[int, int] | None = None,
               time_limit_s: float = 60, release_after_min: float = 30, code: str = "",
               redirect_url: str = "", split: str = "test", practice_split: str = "train",
               auto_redirect: bool = False, redirect_delay_s: int = 5, store_practice: bool = True,
               extra: str = "") -> str:
    """A study file for tests; `extra` is appended (more sections: [device], [questionnaire]...)."""
    mix = per_difficulty or {1: 1, 2: 1, 3: 1, 4: 1}
    mix_s = ", ".join(f"{d} = {n}" for d, n in mix.items())
    return f'''id = "{study_id}"
title = "Test study {study_id}"
dataset = "{Path(dataset).as_posix()}"
split = "{split}"
practice_split = "{practice_split}"
[games]
per_difficulty = {{ {mix_s} }}
time_limit_s = {time_limit_s}
store_practice = {str(store_practice).lower()}
[assignment]
release_after_min = {release_after_min}
[completion]
code = "{code}"
redirect_url = "{redirect_url}"
auto_redirect = {str(auto_redirect).lower()}
redirect_delay_s = {redirect_delay_s}
[text]
consent = "You agree to play a few games."
instructions = """Find the goal.

- Q W E, A D, Z X C move you."""
''' + extra


def build_test_dataset(root: Path, sizes: tuple[tuple[int, int], ...] = ((1020, 510), (520, 510), (520, 510)),
                       fractions: tuple[float, float, float] = (0.34, 0.33, 0.33), seed: int = 0,
                       grid: int = 5):
    """A small prepared dataset of random images (one source image per split by default):
    sizes are (width, height) of the source images, each 500 px of which makes one area.
    `grid` n > 5: an n x n grid at the same ground scale as the 5x5 default (areas of 100*n source
    px, prepared to n*48 + (n-1)*4 px: 700 -> 360 px for 7x7), so the sizes must be at least
    100*n px."""
    import numpy as np
    from PIL import Image

    from model.data import importers
    from model.data.dataset import PreparedDataset
    from model.data.prepare import ImportOptions, build_dataset

    src = Path(root) / "src"
    src.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    for i, (w, h) in enumerate(sizes):
        Image.fromarray(rng.integers(20, 235, (h, w, 3), dtype=np.uint8)).save(src / f"img{i}.png")
    sources, info = importers.folder(src)
    out = Path(root) / "prepared"
    opt = ImportOptions(fractions=fractions)
    if grid != 5:
        opt = ImportOptions(fractions=fractions, world=100.0 * grid, area_px=grid * 48 + (grid - 1) * 4,
                            grid_rows=grid, grid_cols=grid)
    build_dataset(out, "testdata", sources, info, opt, progress=False)
    return PreparedDataset.open(out)


def start_and_goal(app, token: str) -> tuple[tuple[int, int], tuple[int, int]]:
    """The start and goal cells of the game behind a participant's game token (what a scripted
    player needs to choose its moves; the browser is never told the goal)."""
    from sqlalchemy import select

    from app import models as m

    with app.state.sessions() as db:
        g = db.scalar(select(m.Play).where(m.Play.token == token)).game
        return (g.start_row, g.start_col), (g.goal_row, g.goal_col)


# ---- the researcher area (issue 5) ------------------------------------------------------------
TEST_PASSWORD = "correct horse battery staple"


def researcher_client(app, password: str = TEST_PASSWORD, base_url: str = "http://testserver"):
    """A TestClient logged in to the researcher area; returns (client, csrf token)."""
    import re
    import warnings

    warnings.filterwarnings("ignore", message=".*httpx.*")
    from fastapi.testclient import TestClient

    c = TestClient(app, base_url=base_url)
    page = c.get("/researcher/login")
    token = re.search(r'name="login_token" value="([^"]+)"', page.text).group(1)
    r = c.post("/researcher/login", data={"login_token": token, "username": "researcher", "password": password,
                                          "next": "/researcher"}, follow_redirects=False)
    if r.status_code != 303:
        raise RuntimeError(f"researcher login failed: {r.status_code} {r.text[:200]}")
    return c, csrf_of(c.get("/researcher").text)


def csrf_of(html: str) -> str:
    import re

    return re.search(r'<meta name="csrf-token" content="([^"]+)"', html).group(1)


def agent_checkpoint(path: Path, seed: int = 0, **config) -> Path:
    """An untrained AiRLoc checkpoint (seeded weights): enough for the mechanics of the model server."""
    import torch

    from model import checkpoint
    from model.nets.policy import AgentConfig, AirLocPolicy

    torch.manual_seed(seed)
    cfg = AgentConfig(**config)
    return checkpoint.save(path, "agent", cfg, AirLocPolicy(cfg).state_dict())


def agents_toml(specs: list[str], run_on_start: bool = False, eval_list: bool = True, seed: int = 0) -> str:
    listed = ", ".join(f'"{s}"' for s in specs)
    return (f"\n[agents]\ncompare = [{listed}]\nrun_on_start = {str(run_on_start).lower()}\n"
            f"eval_list = {str(eval_list).lower()}\nseed = {seed}\n")


def wait_for_agents(runner, study_id: str, timeout: float = 60.0) -> None:
    """Until every agent job of the study has finished (raises on a failed job or a timeout)."""
    deadline = time.monotonic() + timeout
    while True:
        jobs = runner.jobs_for(study_id)
        failed = [j for j in jobs if j.status == "failed"]
        if failed:
            raise RuntimeError(f"agent job failed: {failed[0].to_dict()}")
        if all(j.status == "done" for j in jobs):
            return
        if time.monotonic() > deadline:
            raise TimeoutError(f"agents still running: {[j.to_dict() for j in jobs]}")
        time.sleep(0.05)
