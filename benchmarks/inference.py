"""Time per action of the AiRLoc agent playing one game at a time on one CPU core; prints JSON.

    python benchmarks/inference.py [--checkpoint checkpoints/dubai/airloc.pt] [--dataset dubai] [--games 88]

It plays fixed test games through the same code path evaluation uses (model/agents/play.py:
patch cut, AirLocAgent.probs + commit) with torch.set_num_threads(1), and reports the agents'
own per-move think time (what `Step.think_ms` records) plus the policy step alone, both as a
player runs it (`step_with_goal`: the goal's features and position codes computed once per
game, docs/training.md "Inference") and as one full `AirLocPolicy.step` on the pair. The target
is <= 1 ms per action (the thesis reports 14 ms on a V100). The machine is shared: the load
averages before and after are in the JSON (os.getloadavg()); compare numbers taken at similar load.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from model.agents.airloc import AirLocAgent  # noqa: E402
from model.agents.base import GameContext  # noqa: E402
from model.agents.play import context_for, play  # noqa: E402
from model.env.grid import Grid  # noqa: E402
from model.nets.policy import AgentConfig, AirLocPolicy  # noqa: E402
from model.nets.position import encode  # noqa: E402
from model.records import GameSpec  # noqa: E402


def games_and_contexts(dataset: str | None, n: int):
    if dataset:
        from model.data.dataset import PreparedDataset
        from model.paths import resolve_dataset

        p = resolve_dataset(dataset)
        if (p / "manifest.json").exists():
            ds = PreparedDataset.open(p)
            games = ds.games("test")[:n]
            return [(g, context_for(ds, g)) for g in games], f"{ds.name} test split"
    rng = np.random.default_rng(0)   # no dataset: random areas, same network cost
    grid = Grid()
    out = []
    for i in range(n):
        d = 1 + i % 4
        pairs = grid.pairs_at_distance(d)
        s, g = pairs[rng.integers(len(pairs))]
        spec = GameSpec("random", f"random-{i}", s, g)
        out.append((spec, GameContext(rng.random((3, 256, 256), dtype=np.float32), grid, s, g)))
    return out, "random areas"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default_ck = ROOT / "checkpoints" / "dubai" / "airloc.pt"
    ap.add_argument("--checkpoint", default=str(default_ck) if default_ck.exists() else "")
    ap.add_argument("--dataset", default="dubai")
    ap.add_argument("--games", type=int, default=88)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    load0 = os.getloadavg()

    if a.checkpoint:
        agent = AirLocAgent.from_checkpoint(a.checkpoint)
        source = a.checkpoint
    else:
        agent = AirLocAgent(AirLocPolicy(AgentConfig(lstm_step="cell")), "untrained")
        source = "untrained AgentConfig(lstm_step='cell') (same cost as a trained one)"
    games, where = games_and_contexts(a.dataset, a.games)

    for g, ctx in games[:3]:   # warm-up
        play(agent, ctx, g)
    think, t0, moves = [], time.perf_counter(), 0
    for g, ctx in games:
        tr = play(agent, ctx, g)
        think += [s.think_ms for s in tr.steps]
        moves += len(tr.steps)
    wall = time.perf_counter() - t0

    # The policy step alone (embedder on the pair, position code, LSTM, head), batch 1: as a
    # player runs it (goal features and position code of the game computed once, the traced step
    # where there is one: AIRLOC_AGENT_JIT=0 times the eager one), and in full on the pair.
    pol = agent.policy
    cur, goal, pos = torch.rand(1, 3, 48, 48), torch.rand(1, 3, 48, 48), torch.tensor([[2, 2]])
    with torch.inference_mode():
        goal_s1 = pol.embed_goal(goal)
        code = encode(pos, pol.cfg.position) if pol.cfg.use_position else None
        step = agent.frozen or agent._eager     # what a move runs: the traced step on the CPU
        timed = {"goal": lambda: step(cur, goal_s1, pos, None, None, code),
                 "full": lambda: pol.step(cur, goal, pos)}
        step_ms = {}
        for k, f in timed.items():
            for _ in range(20):
                f()
            t = time.perf_counter()
            for _ in range(500):
                f()
            step_ms[k] = (time.perf_counter() - t) / 500 * 1000

    think = np.asarray(think)
    print(json.dumps({
        "benchmark": "inference: time per action, one game at a time",
        "checkpoint": source, "lstm_step": pol.cfg.lstm_step, "games": len(games), "on": where,
        "step": "torchscript (frozen trace)" if agent.frozen is not None else "eager",
        "actions": int(moves), "threads": torch.get_num_threads(),
        "ms_per_action_mean": round(float(think.mean()), 3),
        "ms_per_action_median": round(float(np.median(think)), 3),
        "ms_per_action_p95": round(float(np.percentile(think, 95)), 3),
        "ms_per_action_incl_patch_cut": round(wall / moves * 1000, 3),
        "ms_policy_step_only": round(step_ms["goal"], 3),
        "ms_policy_full_step_on_the_pair": round(step_ms["full"], 3),
        "target_ms": 1.0,
        "load_avg_before_1_5_15": [round(x, 2) for x in load0],
        "load_avg_1_5_15": [round(x, 2) for x in os.getloadavg()],
        "cpu": platform.processor() or platform.machine(), "torch": torch.__version__,
    }, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
