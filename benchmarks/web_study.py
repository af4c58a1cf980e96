"""Web study timings: one move's round trip (request -> rules -> committed to SQLite -> answer),
a patch image, and assigning a participant's scored games. Prints JSON.

    python benchmarks/web_study.py [--moves 300] [--participants 40]

Uses the embedded default dataset when it is there (datasets/synth), else a small generated one.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import sys
import time
import warnings
from pathlib import Path

warnings.filterwarnings("ignore")

from fastapi.testclient import TestClient  # noqa: E402

from app.main import create_app  # noqa: E402
from app.settings import Settings  # noqa: E402
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))  # the tests' helpers
from helpers import build_test_dataset, study_toml  # noqa: E402
from model.paths import datasets_dir  # noqa: E402


def ms(xs):
    xs = sorted(xs)
    return {"median_ms": round(statistics.median(xs) * 1000, 2),
            "p95_ms": round(xs[int(0.95 * (len(xs) - 1))] * 1000, 2), "n": len(xs)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--moves", type=int, default=300)
    ap.add_argument("--participants", type=int, default=40)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        synth = datasets_dir() / "synth"
        ds_path = synth if (synth / "manifest.json").exists() else build_test_dataset(tmp / "data").path
        mix = {1: 3, 2: 3, 3: 3, 4: 3} if ds_path == synth else {1: 1, 2: 1, 3: 1, 4: 1}
        f = tmp / "s.toml"
        f.write_text(study_toml(ds_path, per_difficulty=mix))
        app = create_app(Settings(database_url=f"sqlite:///{tmp}/db.sqlite", studies=[f]))
        c = TestClient(app)
        c.post("/s/t/consent", data={"decision": "accept", "participant": "bench"})
        move_t, image_t = [], []
        while len(move_t) < a.moves:
            g = c.post("/api/s/t/practice").json()
            g = c.post(f"/api/games/{g['game']}/start").json()
            while g["status"] == "playing" and len(move_t) < a.moves:
                t0 = time.perf_counter()
                r = c.post(f"/api/games/{g['game']}/moves", json={"step": g["moves_made"], "action": len(move_t) % 8})
                move_t.append(time.perf_counter() - t0)
                g = r.json()
                t0 = time.perf_counter()
                c.get(g["current_image"])
                image_t.append(time.perf_counter() - t0)
            if g["status"] == "playing":
                break
        assign_t = []
        for i in range(a.participants):
            p = TestClient(app)
            p.post("/s/t/consent", data={"decision": "accept", "participant": f"p{i}"})
            t0 = time.perf_counter()
            p.post("/api/s/t/scored")
            assign_t.append(time.perf_counter() - t0)
    print(json.dumps({"dataset": str(ds_path), "scored_games": sum(mix.values()),
                      "move_round_trip": ms(move_t), "patch_image": ms(image_t),
                      "assign_scored_games": ms(assign_t)}, indent=1))


if __name__ == "__main__":
    main()
