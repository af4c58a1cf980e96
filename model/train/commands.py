"""`airloc train ...`: pretrain the embedder, train the agent (REINFORCE), the Global classifier, the U-Net.

Every command writes a run folder under runs/ (args, log.jsonl, resumable state, best.pt and
final.pt checkpoints), can be resumed with --resume after an interruption, and copies its
best checkpoint to --out when given.
"""

from __future__ import annotations

import argparse
import json


def _common(p: argparse.ArgumentParser, iters: int, batch: int, lr: float, threads: int, lr_drop: float) -> None:
    p.add_argument("dataset", help="prepared dataset (folder, or name under datasets/); trains on its train split")
    p.add_argument("--iters", type=int, default=iters, help=f"optimiser steps (default {iters})")
    p.add_argument("--batch", type=int, default=batch, help=f"batch size (default {batch})")
    p.add_argument("--lr", type=float, default=lr, help=f"Adam learning rate (default {lr:g})")
    p.add_argument("--lr-drop", type=float, default=lr_drop,
                   help=f"after this fraction of --iters the learning rate drops 10x (default {lr_drop:g}; 1: never)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=threads,
                   help=f"torch threads (default {threads}; 1 is faster on a busy machine)")
    p.add_argument("--val-every", type=int, default=250, help="validate every N steps (default 250)")
    p.add_argument("--save-every", type=int, default=500, help="save resumable state every N steps (default 500)")
    p.add_argument("--run", default="", help="run folder (default runs/<kind>-<dataset>[-<name>])")
    p.add_argument("--out", default="", help="also copy the best checkpoint to this path")
    p.add_argument("--resume", action="store_true", help="continue an interrupted run (same settings; --iters may grow)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing run folder")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def _finish(path) -> int:
    from model import checkpoint

    ck = checkpoint.load(path)
    m = ck["meta"]
    shown = {k: m[k] for k in m if k.startswith("val_") or k in ("iter", "wall_s")}
    print(f"best checkpoint: {path}  {json.dumps(shown)}")
    return 0


def cmd_embedder(a: argparse.Namespace) -> int:
    from model.train.embedder import EmbedderArgs, train

    args = EmbedderArgs(a.dataset, seg=a.seg, iters=a.iters, batch=a.batch, lr=a.lr, lr_drop=a.lr_drop, offsets=a.offsets,
                        flips=not a.no_flips, val_every=a.val_every, save_every=a.save_every, seed=a.seed,
                        threads=a.threads, run=a.run, out=a.out)
    return _finish(train(args, resume=a.resume, overwrite=a.overwrite, progress=not a.quiet))


def cmd_global(a: argparse.Namespace) -> int:
    from model.train.global_offsets import GlobalArgs, train

    args = GlobalArgs(a.dataset, seg=a.seg, iters=a.iters, batch=a.batch, lr=a.lr, lr_drop=a.lr_drop, offsets=a.offsets,
                      flips=not a.no_flips, init_embedder=a.init_embedder, val_every=a.val_every,
                      save_every=a.save_every, seed=a.seed, threads=a.threads, run=a.run, out=a.out)
    return _finish(train(args, resume=a.resume, overwrite=a.overwrite, progress=not a.quiet))


def cmd_unet(a: argparse.Namespace) -> int:
    from model.train.unet import UNetArgs, train

    args = UNetArgs(a.dataset, iters=a.iters, batch=a.batch, lr=a.lr, lr_drop=a.lr_drop, base=a.base, flips=not a.no_flips,
                    val_every=a.val_every, save_every=a.save_every, seed=a.seed, threads=a.threads,
                    run=a.run, out=a.out)
    return _finish(train(args, resume=a.resume, overwrite=a.overwrite, progress=not a.quiet))


def cmd_agent(a: argparse.Namespace) -> int:
    from model.train.reinforce import ReinforceArgs, train

    args = ReinforceArgs(a.dataset, a.embedder, unet=a.unet, reward=a.reward, iters=a.iters, batch=a.batch,
                         lr=a.lr, lr_drop=a.lr_drop, gamma=a.gamma, max_moves=a.max_moves, entropy=a.entropy,
                         norm_group=a.norm_group, difficulty=a.difficulty, freeze_embedder=not a.fine_tune,
                         residual=not a.no_residual, use_lstm=not a.no_lstm, use_position=not a.no_position,
                         use_rgb=not a.no_rgb, logits_in_input=not a.no_logits_input, seg=a.seg,
                         off_area_fill=a.off_area_fill, init=a.init, val_every=a.val_every, val_flips=a.val_flips,
                         save_every=a.save_every, seed=a.seed, threads=a.threads, cache_dir=a.cache_dir,
                         name=a.name, run=a.run, out=a.out)
    return _finish(train(args, resume=a.resume, overwrite=a.overwrite, progress=not a.quiet))


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train the embedder, the agent (REINFORCE), the Global classifier, the U-Net")
    tsub = p.add_subparsers(dest="train_cmd", required=True)

    e = tsub.add_parser("embedder", help="pretrain the pair embedder (8-way neighbour classification)")
    _common(e, iters=6000, batch=256, lr=1e-3, threads=1, lr_drop=0.75)
    e.add_argument("--seg", choices=["none", "gt"], default="none",
                   help="gt: add the ground-truth building mask as a 4th input channel")
    e.add_argument("--offsets", choices=["any", "grid"], default="any",
                   help="cut pairs at any pixel position (default) or on grid cells only")
    e.add_argument("--no-flips", action="store_true", help="no flip augmentation")
    e.set_defaults(func=cmd_embedder)

    g = tsub.add_parser("global", help="train the Global baseline's relative-offset classifier")
    _common(g, iters=3000, batch=256, lr=1e-3, threads=1, lr_drop=0.75)
    g.add_argument("--seg", choices=["none", "gt"], default="none")
    g.add_argument("--offsets", choices=["any", "grid"], default="any")
    g.add_argument("--no-flips", action="store_true")
    g.add_argument("--init-embedder", default="", help="start from this embedder checkpoint's weights")
    g.set_defaults(func=cmd_global)

    u = tsub.add_parser("unet", help="train the U-Net that predicts building masks (seg=unet)")
    _common(u, iters=2000, batch=64, lr=1e-3, threads=1, lr_drop=1.0)
    u.add_argument("--base", type=int, default=4, help="U-Net width (default 4, as the original release)")
    u.add_argument("--no-flips", action="store_true")
    u.set_defaults(func=cmd_unet)

    ag = tsub.add_parser("agent", help="train the AiRLoc agent with REINFORCE")
    _common(ag, iters=6000, batch=64, lr=1e-4, threads=1, lr_drop=1.0)
    ag.add_argument("--embedder", required=True, help="pretrained embedder checkpoint (airloc train embedder)")
    ag.add_argument("--unet", default="", help="U-Net checkpoint, for --seg unet (airloc train unet)")
    ag.add_argument("--reward", choices=["simple", "complex", "per_step"], default="simple")
    ag.add_argument("--gamma", type=float, default=0.9, help="discount (default 0.9)")
    ag.add_argument("--max-moves", type=int, default=10, help="T, moves per training game (default 10)")
    ag.add_argument("--entropy", type=float, default=0.0, help="entropy bonus coefficient (default 0)")
    ag.add_argument("--norm-group", choices=["initial", "current", "none"], default="initial",
                    help="return normalisation groups: the game's initial distance (default), the "
                         "distance at each move (the original code), or no normalisation")
    ag.add_argument("--difficulty", choices=["uniform", "pairs"], default="uniform",
                    help="training games: uniform difficulty then pair (default), or uniform over pairs")
    ag.add_argument("--fine-tune", action="store_true", help="train the embedder too (slower: no cache)")
    ag.add_argument("--no-residual", action="store_true", help="do not add the embedder's logits to the head's")
    ag.add_argument("--no-lstm", action="store_true", help="feed-forward core, no memory")
    ag.add_argument("--no-position", action="store_true", help="no position encoding")
    ag.add_argument("--no-rgb", action="store_true", help="RGB input replaced by zeros (with --seg)")
    ag.add_argument("--no-logits-input", action="store_true", help="do not feed the embedder's logits to the core")
    ag.add_argument("--seg", choices=["none", "gt", "unet"], default="none",
                    help="segmentation channel: none, ground truth, or predicted by --unet")
    ag.add_argument("--off-area-fill", choices=["black", "mean"], default="black",
                    help="what an off-area cell shows (default black)")
    ag.add_argument("--init", default="", help="start from this agent checkpoint (e.g. to fine-tune it)")
    ag.add_argument("--cache-dir", default="", help="keep cached embeddings here (default runs/cache; 'off': nowhere)")
    ag.add_argument("--val-flips", type=int, default=4, choices=[1, 2, 3, 4],
                    help="choose the best checkpoint by val success over the val games under this many "
                         "flip codes (default 4: 4x the games, less noise; 1: the fixed list only)")
    ag.add_argument("--name", default="airloc", help="the agent's name in tables (default airloc)")
    ag.set_defaults(func=cmd_agent)
