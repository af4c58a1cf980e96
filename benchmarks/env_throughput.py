"""Throughput of the environments, in episode-steps per second (one move of one game).

    python benchmarks/env_throughput.py [--dataset PATH] [--seconds 2] [--batch 64 256 1024 4096] [--threads N]

BatchedEnv is timed stepping indices only (what training needs to advance games) and with the
patches gathered every step (current and goal patches, what the policy reads), over whole
episodes of random games and random moves (T = 10; finished games stop counting). The
Gymnasium environment is timed the same way for comparison. Prints one JSON object.
Without --dataset, a small dataset is imported from random images in a temporary folder
(throughput does not depend on the pixels).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from model.data.dataset import PreparedDataset  # noqa: E402
from model.env.batched import BatchedEnv, patch_bank  # noqa: E402
from model.env.gym_env import AirLocEnv  # noqa: E402


def _random_dataset(root: Path) -> PreparedDataset:
    from PIL import Image

    from model.data import importers
    from model.data.prepare import build_dataset

    src = root / "imgs"
    src.mkdir()
    rng = np.random.default_rng(0)
    for i in range(4):
        Image.fromarray(rng.integers(0, 256, (1000, 1000, 3), dtype=np.uint8)).save(src / f"r{i}.png")
    sources, info = importers.folder(src)
    build_dataset(root / "ds", "random", sources, info, progress=False)
    return PreparedDataset.open(root / "ds")


def _games(rng, grid, n_areas, B):
    area = torch.as_tensor(rng.integers(0, n_areas, B))
    pairs = [grid.pairs_at_distance(d) for d in range(1, grid.max_distance + 1)]
    chosen = [pairs[d][rng.integers(len(pairs[d]))] for d in rng.integers(0, len(pairs), B)]
    start = torch.as_tensor([s for s, _ in chosen])
    goal = torch.as_tensor([g for _, g in chosen])
    flip = torch.as_tensor(rng.integers(0, 4, B))
    return area, start, goal, flip


def bench_batched(bank, grid, B, seconds, gather, T=10) -> dict:
    rng = np.random.default_rng(B)
    env = BatchedEnv(bank, grid, max_moves=T)
    steps, t0, episodes = 0, time.perf_counter(), 0
    while time.perf_counter() - t0 < seconds:
        env.reset(*_games(rng, grid, bank.shape[0], B))
        actions = torch.randint(0, 8, (T, B))
        if gather:
            env.goal_patches()
            env.patches()
        for t in range(T):
            _, _, _, active = env.step(actions[t])
            steps += int(active.sum())
            if gather:
                env.patches()
            if bool(env.done.all()):
                break
        episodes += B
    dt = time.perf_counter() - t0
    return {"batch": B, "episode_steps_per_s": round(steps / dt), "episodes": episodes, "seconds": round(dt, 2)}


def bench_gym(ds, seconds, T=10) -> dict:
    env = AirLocEnv(ds, split="train", max_moves=T)
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    steps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        env.reset()
        done = False
        while not done:
            _, _, term, trunc, _ = env.step(int(rng.integers(8)))
            steps += 1
            done = term or trunc
    dt = time.perf_counter() - t0
    return {"episode_steps_per_s": round(steps / dt), "seconds": round(dt, 2)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dataset", help="prepared dataset (default: random images imported to a temp folder)")
    p.add_argument("--seconds", type=float, default=2.0, help="time per measurement")
    p.add_argument("--batch", type=int, nargs="+", default=[64, 256, 1024, 4096])
    p.add_argument("--threads", type=int, help="torch threads (default: torch's choice, one per core); "
                                               "on a loaded machine 1 is much faster")
    a = p.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    with tempfile.TemporaryDirectory() as tmp:
        ds = PreparedDataset.open(a.dataset) if a.dataset else _random_dataset(Path(tmp))
        grid = ds.grid
        bank = patch_bank(np.asarray(ds.areas), grid)
        out = {
            "machine": {"cpus": os.cpu_count(), "torch_threads": torch.get_num_threads(),
                        "load_1min": round(os.getloadavg()[0], 2), "python": platform.python_version(),
                        "torch": torch.__version__},
            "dataset": {"name": ds.name, "areas": int(bank.shape[0])},
            "grid": f"{grid.rows}x{grid.cols}", "max_moves": 10,
            "batched_index_only": [bench_batched(bank, grid, B, a.seconds, gather=False) for B in a.batch],
            "batched_with_patches": [bench_batched(bank, grid, B, a.seconds, gather=True) for B in a.batch],
            "gymnasium": bench_gym(ds, a.seconds),
        }
        out["machine"]["load_1min_after"] = round(os.getloadavg()[0], 2)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
