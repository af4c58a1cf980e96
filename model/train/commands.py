"""`airloc train ...`: pretrain the embedder, train the agent (REINFORCE), the Global classifier, the U-Net.

Every command writes a run folder under runs/ (args, log.jsonl, resumable state, best.pt and
final.pt checkpoints), can be resumed with --resume after an interruption, and copies its
best checkpoint to --out when given. `--seeds 0-4 --jobs N` trains those seeds of the same
command as parallel processes, each its own resumable run (model/train/seeds.py).
"""

from __future__ import annotations

import argparse
import importlib
import json

from model.train.cli import add_arguments, from_namespace, given

# `airloc train NAME`: (trainer module, its Args dataclass, help). Every option of a trainer
# comes from its Args (model/train/cli.py), plus the run options below.
TRAINERS = {
    "embedder": ("model.train.embedder", "EmbedderArgs", "pretrain the pair embedder (8-way neighbour classification)"),
    "global": ("model.train.global_offsets", "GlobalArgs", "train the Global baseline's relative-offset classifier"),
    "unet": ("model.train.unet", "UNetArgs", "train the U-Net that predicts building masks (seg=unet)"),
    "agent": ("model.train.reinforce", "ReinforceArgs", "train the AiRLoc agent with REINFORCE"),
}


def _run_options(p: argparse.ArgumentParser) -> None:
    """How to run a trainer; not hyperparameters, so not in its Args."""
    p.add_argument("--resume", action="store_true", help="continue an interrupted run (same settings; --iters may grow)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing run folder")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--seeds", metavar="LIST",
                   help="train these seeds (e.g. 0-4 or 0,2,5), each as a process and a run of its own: run folder "
                        "<run>-seed<k>, --out FILE-seed<k>.pt, name <name>-seed<k>; with --resume the unfinished "
                        "ones go on and the finished ones are skipped; a summary over the seeds at the end")
    p.add_argument("--jobs", type=int, default=1, metavar="N",
                   help="with --seeds: how many seeds run at the same time (default 1)")


def _train(module: str, args_class: str):
    """The command that builds `args_class` from the parsed line and runs `module.train`."""
    def cmd(a: argparse.Namespace) -> int:
        mod = importlib.import_module(module)
        cls = getattr(mod, args_class)
        if a.seeds is not None:
            from model.train.seeds import parse_seeds, run_seeds

            kind = next(k for k, v in TRAINERS.items() if v[0] == module)
            return run_seeds(kind, cls, given(cls, a), parse_seeds(a.seeds), a.jobs, a.resume, a.overwrite)
        if a.jobs != 1:
            raise ValueError("--jobs goes with --seeds (one run is one process)")
        args = from_namespace(cls, a)
        return _finish(mod.train(args, resume=a.resume, overwrite=a.overwrite, progress=not a.quiet))
    return cmd


def _finish(path) -> int:
    from model import checkpoint

    ck = checkpoint.load(path)
    m = ck["meta"]
    shown = {k: m[k] for k in m if k.startswith("val_") or k in ("iter", "wall_s")}
    print(f"best checkpoint: {path}  {json.dumps(shown)}")
    return 0


def _deviations(a: argparse.Namespace) -> int:
    from model.train import deviations

    return deviations.run(a.out, check=a.check)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train the embedder, the agent (REINFORCE), the Global classifier, the U-Net")
    tsub = p.add_subparsers(dest="train_cmd", required=True)
    for name, (module, args_class, help_) in TRAINERS.items():
        t = tsub.add_parser(name, help=help_)
        add_arguments(t, getattr(importlib.import_module(module), args_class))
        _run_options(t)
        t.set_defaults(func=_train(module, args_class))
    d = tsub.add_parser("deviations", help="the table of where the product's defaults differ from the text and "
                                           "from the authors' code (docs/deviations.md), from the presets")
    d.add_argument("--out", help="write it to this file (default: print it)")
    d.add_argument("--check", action="store_true", help="with --out: only compare, exit 1 if the file differs")
    d.set_defaults(func=_deviations)
