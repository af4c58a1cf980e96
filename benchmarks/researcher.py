"""Researcher tools timings. Prints JSON.

    python benchmarks/researcher.py [--participants 20] [--checkpoint PATH]

- the web app's answers (a participant's move, the researcher's progress page) while idle and
  while the model server plays AiRLoc, Privileged AiRLoc and Privileged Random on the whole
  evaluation list in its worker thread;
- the agents' time per game in the worker;
- the comparison report (2000 participant resamples) and the CSV exports.

Uses the embedded default dataset (datasets/synth) when it is there, else a small generated
one; the AiRLoc checkpoint is the committed synth one when present, else an untrained one
(inference costs the same).
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import threading
import sys
import time
import warnings
from pathlib import Path

warnings.filterwarnings("ignore")

from fastapi.testclient import TestClient  # noqa: E402

from app.main import create_app  # noqa: E402
from app.services import exports as ex  # noqa: E402
from app.services import statistics as stats  # noqa: E402
from app.settings import Settings  # noqa: E402
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))  # the tests' helpers
from helpers import (TEST_PASSWORD, agent_checkpoint, agents_toml, build_test_dataset,  # noqa: E402
                         researcher_client, start_and_goal, study_toml, wait_for_agents)
from model.env.grid import chebyshev, move  # noqa: E402
from model.paths import CHECKPOINTS_DIR, datasets_dir  # noqa: E402


def ms(xs):
    xs = sorted(xs)
    return {"median_ms": round(statistics.median(xs) * 1000, 2),
            "p95_ms": round(xs[int(0.95 * (len(xs) - 1))] * 1000, 2), "n": len(xs)}


def participant(app, who: str) -> None:
    c = TestClient(app)
    c.post("/s/t/consent", data={"decision": "accept", "participant": who})
    sess = c.post("/api/s/t/scored").json()
    while sess.get("current"):
        g = sess["current"]
        pos, goal = start_and_goal(app, g["game"])
        c.post(f"/api/games/{g['game']}/start")
        for step in range(10):
            a = min(range(8), key=lambda a: (chebyshev(move(pos, a), goal), (a + step + len(who)) % 8))
            r = c.post(f"/api/games/{g['game']}/moves", json={"step": step, "action": a, "reaction_ms": 800})
            pos = move(pos, a)
            if r.json()["status"] == "finished":
                break
        sess = c.get("/api/s/t/session").json()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--participants", type=int, default=20)
    ap.add_argument("--checkpoint", help="an AiRLoc agent checkpoint (default: checkpoints/synth/airloc.pt or untrained)")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        synth = datasets_dir() / "synth"
        ds_path = synth if (synth / "manifest.json").exists() else build_test_dataset(tmp / "data").path
        mix = {1: 3, 2: 3, 3: 3, 4: 3} if ds_path == synth else {1: 1, 2: 1, 3: 1, 4: 1}
        committed = CHECKPOINTS_DIR / "synth" / "airloc.pt"
        ck = Path(a.checkpoint) if a.checkpoint else committed if committed.exists() else \
            agent_checkpoint(tmp / "airloc.pt")
        f = tmp / "s.toml"
        f.write_text(study_toml(ds_path, per_difficulty=mix)
                     + agents_toml(["privileged-random", f"airloc:{ck}=airloc", f"privileged-airloc:{ck}=privileged-airloc"]))
        app = create_app(Settings(database_url=f"sqlite:///{tmp}/db.sqlite", studies=[f],
                                  researcher_password=TEST_PASSWORD, agent_threads=1))
        st = app.state.studies["t"]
        t0 = time.perf_counter()
        for i in range(a.participants):
            participant(app, f"p{i}")
        sim_s = time.perf_counter() - t0
        rc, _ = researcher_client(app)
        player = TestClient(app)
        player.post("/s/t/consent", data={"decision": "accept", "participant": "bench"})

        def probe_requests(n: int, stop: threading.Event | None = None):
            move_t, page_t = [], []
            while (stop is None and len(move_t) < n) or (stop is not None and not stop.is_set()):
                g = player.post("/api/s/t/practice").json()
                g = player.post(f"/api/games/{g['game']}/start").json()
                while g["status"] == "playing":
                    t0 = time.perf_counter()
                    g = player.post(f"/api/games/{g['game']}/moves", json={"step": g["moves_made"],
                                                                           "action": len(move_t) % 8}).json()
                    move_t.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                rc.get("/researcher/api/studies/t/progress").raise_for_status()
                page_t.append(time.perf_counter() - t0)
            return move_t, page_t

        idle_moves, idle_pages = probe_requests(100)
        t0 = time.perf_counter()
        jobs = app.state.runner.ensure_study(st)
        games = sum(j.total for j in jobs)
        stop = threading.Event()
        busy: dict = {}

        def load():
            busy["moves"], busy["pages"] = probe_requests(0, stop)

        th = threading.Thread(target=load)
        th.start()
        wait_for_agents(app.state.runner, "t", timeout=3600)
        agents_s = time.perf_counter() - t0
        stop.set()
        th.join()
        with app.state.sessions() as db:
            t0 = time.perf_counter()
            rep = stats.report(stats.load(db, st), 2000, 0)
            report_s = time.perf_counter() - t0
            t0 = time.perf_counter()
            files = ex.csv_files(db, st)
            export_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        stats.figures(rep, tmp / "fig")
        figure_s = time.perf_counter() - t0
        print(json.dumps({
            "dataset": str(ds_path), "checkpoint": str(ck), "participants": a.participants,
            "human_games": rep["humans"]["games"], "eval_list_games": len(st.eval_list()),
            "simulating_participants_s": round(sim_s, 2),
            "agents": {"games_played": games, "wall_s": round(agents_s, 2),
                       "ms_per_game": round(1000 * agents_s / max(games, 1), 2)},
            "idle": {"move": ms(idle_moves), "progress_api": ms(idle_pages)},
            "while_agents_run": {"move": ms(busy["moves"]), "progress_api": ms(busy["pages"])},
            "report_with_2000_resamples_s": round(report_s, 3), "figure_s": round(figure_s, 3),
            "exports_s": round(export_s, 3), "moves_csv_rows": files["moves.csv"].count("\n") - 1,
        }, indent=1))


if __name__ == "__main__":
    main()
