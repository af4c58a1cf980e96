"""Wall time of the full training pipeline on the shared Dubai data; prints JSON.

    python benchmarks/pipeline.py [--dataset dubai] [--schedule committed|default] [--embedder-iters N] [--agent-iters N] [--device cpu|cuda|auto] [--quick]

Stage 1 pretrains the embedder, stage 2 trains the AiRLoc agent with REINFORCE on it, with
the committed schedule (the defaults of `airloc train embedder` / `airloc train agent`, the
same commands that made checkpoints/dubai/, see docs/training.md), from scratch: no cached
embeddings are reused (the agent stage's time includes building them). Runs go to a fresh
folder under runs/bench-pipeline/. The dataset is datasets/dubai, imported from
../shared/data/dubai first if it is missing. Targets: the whole pipeline <= 30 min on this
2-core machine (the original research code: ~75 h for its schedule, 0.77 embedder it/s and
0.185 REINFORCE it/s measured on this CPU). The machine is shared: the load averages
(os.getloadavg(): 1, 5 and 15 minutes) before, between the stages and after are in the JSON.
--quick runs a few iterations of each stage only (a smoke test of the script, not a timing).
--device cuda (or auto) trains both stages there (docs/training.md: publish GPU numbers beside
the CPU ones, with the device named).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from model import checkpoint  # noqa: E402
from model.train import embedder as emb_train  # noqa: E402
from model.train import reinforce  # noqa: E402


# The schedule that produced checkpoints/dubai/embedder.pt and airloc.pt (docs/training.md):
#   airloc train embedder dubai --iters 6000 --lr-drop 0.75 --threads 1 ...
#   airloc train agent dubai --embedder ... --iters 30000 --lr 1e-3 --lr-drop 0.8 --reward per_step ...
COMMITTED = {"embedder": dict(iters=6000, batch=256, lr=1e-3, lr_drop=0.75),
             "agent": dict(iters=30000, batch=64, lr=1e-3, lr_drop=0.8, reward="per_step")}
# --schedule default: the agent stage on `airloc train agent`'s own defaults instead (12,000 steps,
# lr 1e-3, 10x lower after 75 %: checkpoints/dubai/airloc-12k.pt, the ablations' reference)
DEFAULT_AGENT = dict(iters=12000, batch=64, lr=1e-3, lr_drop=0.75, reward="per_step")


def ensure_dubai(name: str) -> Path:
    from model.paths import resolve_dataset

    p = resolve_dataset(name)
    if (p / "manifest.json").exists():
        return p
    from model.data import importers
    from model.data.prepare import build_dataset

    src = ROOT.parent / "shared" / "data" / "dubai"
    if not src.exists():
        raise SystemExit(f"no dataset {p} and no {src} to import it from")
    sources, info = importers.dubai(src)
    build_dataset(p, "dubai", sources, info, progress=True)
    return p


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", default="dubai")
    ap.add_argument("--embedder-iters", type=int, default=COMMITTED["embedder"]["iters"])
    ap.add_argument("--schedule", choices=["committed", "default"], default="committed",
                    help="the agent's schedule: the committed airloc.pt's 30,000 steps (default), or "
                         "airloc train agent's defaults, 12,000 steps (airloc-12k.pt)")
    ap.add_argument("--agent-iters", type=int, default=None, help="(default: the schedule's)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads per stage (default 1, as committed)")
    ap.add_argument("--device", choices=["auto", "cpu", "cuda"], default="cpu",
                    help="where both stages train (default cpu, as committed)")
    ap.add_argument("--quick", action="store_true", help="a few iterations per stage (smoke test)")
    ap.add_argument("--progress", action="store_true", help="show progress bars (stderr)")
    a = ap.parse_args()
    schedule = COMMITTED["agent"] if a.schedule == "committed" else DEFAULT_AGENT
    a.agent_iters = schedule["iters"] if a.agent_iters is None else a.agent_iters
    if a.quick:
        a.embedder_iters, a.agent_iters = 20, 20
    from model.device import resolve

    device = resolve(a.device)     # refused here, with the reason, before any work
    ds = ensure_dubai(a.dataset)
    out = ROOT / "runs" / "bench-pipeline"
    shutil.rmtree(out, ignore_errors=True)
    load0 = os.getloadavg()

    t0 = time.perf_counter()
    e_args = emb_train.EmbedderArgs(str(ds), **{**COMMITTED["embedder"], "iters": a.embedder_iters},
                                    threads=a.threads, device=a.device, run=str(out / "embedder"))
    emb = emb_train.train(e_args, progress=a.progress)
    t1 = time.perf_counter()
    load1 = os.getloadavg()
    r_args = reinforce.ReinforceArgs(str(ds), str(emb), **{**schedule, "iters": a.agent_iters},
                                     threads=a.threads, device=a.device, run=str(out / "agent"), cache_dir="off")
    agent = reinforce.train(r_args, progress=a.progress)
    t2 = time.perf_counter()

    e_log = [json.loads(x) for x in (out / "embedder" / "log.jsonl").read_text().splitlines()]
    r_log = [json.loads(x) for x in (out / "agent" / "log.jsonl").read_text().splitlines()]
    e_train_s = e_log[-1]["wall_s"]            # the training loop alone (no data loading)
    r_train_s = r_log[-1]["wall_s"]            # the REINFORCE loop alone (no cache building)
    print(json.dumps({
        "benchmark": "pipeline: embedder pretraining + REINFORCE on the Dubai train split",
        "dataset": str(ds), "quick": a.quick, "device": str(device),
        "gpu": __import__("torch").cuda.get_device_name(device) if device.type == "cuda" else None,
        "embedder": {"iters": a.embedder_iters, "batch": e_args.batch, "threads": e_args.threads,
                     "wall_s": round(t1 - t0, 1), "loop_it_per_s": round(a.embedder_iters / e_train_s, 2),
                     "best_val_acc": round(checkpoint.load(emb)["meta"]["val_acc"], 4)},
        "agent": {"schedule": a.schedule, "iters": a.agent_iters, "lr_drop": r_args.lr_drop,
                  "batch": r_args.batch, "threads": r_args.threads,
                  "wall_s": round(t2 - t1, 1), "cache_and_setup_s": round(t2 - t1 - r_train_s, 1),
                  "loop_it_per_s": round(a.agent_iters / r_train_s, 2),
                  "best_val_success": round(checkpoint.load(agent)["meta"]["val_success"], 4)},
        "total_wall_s": round(t2 - t0, 1), "total_wall_min": round((t2 - t0) / 60, 2), "target_min": 30,
        "original_code_estimate_h": 75,
        "load_avg_before": [round(x, 2) for x in load0], "load_avg_between_stages": [round(x, 2) for x in load1],
        "load_avg_after": [round(x, 2) for x in os.getloadavg()],
    }, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
