"""Train the Global baseline's classifier (`airloc train global`): where is the goal, relative to the start?

The same pair network as the embedder with one output per relative offset of the grid
(80 for 5x5: every (d_row, d_col) != (0, 0) within +-4), self-supervised on the training
split: pairs of patches `offset` grid strides apart at random pixel positions, flipped at
random. Offsets are drawn as often as they occur between start and goal in the games
(difficulty uniform, then a uniform pair), so the classifier's prior matches the task.
It can start from the pretrained 8-way embedder's weights (--init-embedder), which it shares
its architecture with. Validation: the Global agent's own success on the validation split's
fixed games, i.e. the argmax over the offsets it may jump to: those that land inside the grid
from the start cell (--jumps inside, the default), or all 80 (--jumps all, the text's Global;
--preset thesis). The jump set is recorded in the checkpoint's config, so the Global agent
loaded from it plays the same way.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import torch

from model.data.dataset import PreparedDataset
from model.nets.embedder import EmbedderModelConfig, PairEmbedder, relative_offsets
from model.paths import resolve_dataset
from model.train import presets
from model.train.data import SplitData, crop, game_offset_weights
from model.train.embedder import train_pair_classifier


@dataclass
class GlobalArgs:
    dataset: str
    """prepared dataset (folder, or name under datasets/); trains on its train split"""
    preset: Literal["default", "thesis", "authors-code"] = "default"
    """the defaults to start from: the product's, the text's, or the authors' released code's
    (model/train/presets.py, docs/deviations.md); flags given explicitly win over it"""
    jumps: Literal["inside", "all"] = "inside"
    """the Global agent's choices: the offsets that land inside the grid from its start cell, or
    all 80 (the text's Global)"""
    seg: Literal["none", "gt"] = "none"
    """gt: add the ground-truth building mask as a 4th input channel"""
    iters: int = 3000
    """optimiser steps"""
    batch: int = 256
    """pairs per step"""
    lr: float = 1e-3
    """Adam learning rate"""
    lr_drop: float = 0.75
    """after this fraction of --iters the learning rate drops 10x (1: never)"""
    offsets: Literal["any", "grid"] = "any"
    """cut pairs at any pixel position, or on grid cells only"""
    flips: bool = True
    """random flips of both patches and the label (--no-flips: no flip augmentation)"""
    init_embedder: str = ""
    """start from this embedder checkpoint's weights (all but the output layer)"""
    val_every: int = 250
    """validate every N steps"""
    save_every: int = 500
    """save resumable state every N steps"""
    seed: int = 0
    """seed of every random draw (games, pairs, initial weights)"""
    threads: int = 1
    """torch threads (1 is faster on a busy machine)"""
    device: Literal["auto", "cpu", "cuda"] = "cpu"
    """where the network and each batch live: cpu, cuda, or auto (cuda when there is one); pairs
    are still cut on the CPU from one generator, checkpoints are saved on the CPU"""
    run: str = ""
    """run folder (default runs/global-<dataset>[-seg])"""
    out: str = ""
    """also copy the best checkpoint to this path"""


def inside_mask(offsets: list[tuple[int, int]], start: torch.Tensor, rows: int, cols: int) -> torch.Tensor:
    """[B, K]: offset k from start[b] lands on the grid."""
    off = torch.tensor(offsets)
    to = start[:, None, :] + off[None]
    return (to[..., 0] >= 0) & (to[..., 0] < rows) & (to[..., 1] >= 0) & (to[..., 1] < cols)


def fixed_game_pairs(ds: PreparedDataset, val: SplitData, split: str = "val"):
    """(current, goal, true offset index, start cells, masks...) of a split's fixed games."""
    g = val.grid
    offsets = relative_offsets(g.rows, g.cols)
    index = {o: k for k, o in enumerate(offsets)}
    local = {i: k for k, i in enumerate(val.indices)}
    games = ds.games(split)
    which = torch.tensor([local[ds.index_of(x.area_id)] for x in games])
    start = torch.tensor([x.start for x in games])
    goal = torch.tensor([x.goal for x in games])
    label = torch.tensor([index[(x.goal[0] - x.start[0], x.goal[1] - x.start[1])] for x in games])
    box = lambda c: torch.tensor([g.box(tuple(v))[:2] for v in c.tolist()])  # noqa: E731
    sb, gb = box(start), box(goal)
    cur = crop(val.areas, which, sb[:, 0], sb[:, 1], g.patch)
    gl = crop(val.areas, which, gb[:, 0], gb[:, 1], g.patch)
    cm = gm = None
    if val.masks is not None:
        cm = crop(val.masks, which, sb[:, 0], sb[:, 1], g.patch)
        gm = crop(val.masks, which, gb[:, 0], gb[:, 1], g.patch)
    return cur, gl, label, start, cm, gm


def train(args: GlobalArgs, resume: bool = False, overwrite: bool = False, progress: bool = True) -> Path:
    ds = PreparedDataset.open(resolve_dataset(args.dataset))
    g = ds.grid
    offsets = relative_offsets(g.rows, g.cols)
    weights = game_offset_weights(g, offsets)
    cache: dict = {}

    def validate(net: PairEmbedder, cfg: EmbedderModelConfig, val: SplitData) -> dict:
        if "games" not in cache:
            cache["games"] = fixed_game_pairs(ds, val)
        cur, goal, label, start, cm, gm = cache["games"]
        dev = next(net.parameters()).device
        with torch.no_grad():
            _, logits = net(cfg.prepare(cur, cm).to(dev), cfg.prepare(goal, gm).to(dev))
        logits = logits.cpu()
        masked = logits.masked_fill(~inside_mask(offsets, start, g.rows, g.cols), float("-inf"))
        inside = float((masked.argmax(1) == label).float().mean())
        unmasked = float((logits.argmax(1) == label).float().mean())
        # val_acc, which chooses the checkpoint, is the agent's own success with its jump set
        return {"val_acc": inside if args.jumps == "inside" else unmasked, "val_acc_unmasked": unmasked}

    if args.jumps not in ("inside", "all"):
        raise ValueError(f"unknown Global jump set {args.jumps!r}: choose inside or all")
    return train_pair_classifier(args, "global", offsets, weights, validate, resume, overwrite, progress,
                                 init_from=args.init_embedder, jumps=args.jumps,
                                 meta_extra={"preset": presets.record(args)})
