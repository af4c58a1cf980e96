"""Train the small U-Net that predicts a patch's building mask (`airloc train unet`).

The agent's optional segmentation channel (seg="unet") comes from this network, applied to
each normalised 48 px patch. Training: random patch-sized crops of the training split's areas
at any pixel position, flipped at random, with their ground-truth building masks;
cross-entropy over {background, building}; Adam. Validation: building IoU and pixel accuracy
on every grid patch of the validation split; the checkpoint with the best IoU is kept.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import torch
import torch.nn.functional as F

from model.data.dataset import PreparedDataset
from model.device import resolve as resolve_device
from model.nets.unet import SegModelConfig, UNet, UNetConfig
from model.paths import resolve_dataset
from model.train.data import channel_stats, crop, load_split
from model.train.runs import Bookkeeper, Run, command_line, run_folder, step_lr


@dataclass
class UNetArgs:
    dataset: str
    """prepared dataset (folder, or name under datasets/); trains on its train split"""
    iters: int = 2000
    """optimiser steps"""
    batch: int = 64
    """patches per step"""
    lr: float = 1e-3
    """Adam learning rate"""
    lr_drop: float = 1.0
    """after this fraction of --iters the learning rate drops 10x (1: never)"""
    base: int = 4
    """U-Net width: channels base .. 16 base (4: the original release's size)"""
    flips: bool = True
    """random flips of patch and mask (--no-flips: no flip augmentation)"""
    val_every: int = 250
    """validate every N steps"""
    save_every: int = 500
    """save resumable state every N steps"""
    seed: int = 0
    """seed of every random draw (games, pairs, initial weights)"""
    threads: int = 1
    """torch threads (1 is faster on a busy machine)"""
    device: Literal["auto", "cpu", "cuda"] = "cpu"
    """where the network and each batch live: cpu, cuda, or auto (cuda when there is one); crops
    are still cut on the CPU from one generator, checkpoints are saved on the CPU"""
    run: str = ""
    """run folder (default runs/unet-<dataset>)"""
    out: str = ""
    """also copy the best checkpoint to this path"""


def normalise(x: torch.Tensor, cfg: SegModelConfig) -> torch.Tensor:
    return (x - torch.tensor(cfg.norm_mean).view(1, -1, 1, 1)) / torch.tensor(cfg.norm_std).view(1, -1, 1, 1)


def grid_patches(data, grid):
    """Every grid patch of every area, with its mask: ([n, 3, P, P], [n, 1, P, P])."""
    boxes = [grid.box(c)[:2] for c in grid.cells()]
    which = torch.arange(len(data.areas)).repeat_interleave(len(boxes))
    top = torch.tensor([b[0] for b in boxes]).repeat(len(data.areas))
    left = torch.tensor([b[1] for b in boxes]).repeat(len(data.areas))
    return (crop(data.areas, which, top, left, grid.patch), crop(data.masks, which, top, left, grid.patch))


@torch.no_grad()
def seg_scores(net: UNet, cfg: SegModelConfig, rgb: torch.Tensor, mask: torch.Tensor, batch: int = 512) -> dict:
    inter = union = correct = 0
    dev = next(net.parameters()).device
    for i in range(0, len(rgb), batch):
        pred = net.predict_mask(normalise(rgb[i:i + batch], cfg).to(dev)).bool().cpu()
        gt = mask[i:i + batch].bool()
        inter += int((pred & gt).sum())
        union += int((pred | gt).sum())
        correct += int((pred == gt).sum())
    return {"val_iou": inter / union if union else 1.0, "val_pixel_acc": correct / mask.numel()}


def train(args: UNetArgs, resume: bool = False, overwrite: bool = False, progress: bool = True) -> Path:
    torch.set_num_threads(args.threads)
    dev = resolve_device(args.device)
    ds = PreparedDataset.open(resolve_dataset(args.dataset))
    g = ds.grid
    train_data = load_split(ds, "train", with_masks=True)
    val_data = load_split(ds, "val", with_masks=True)
    mean, std = channel_stats(train_data.areas)
    cfg = SegModelConfig(net=UNetConfig(in_channels=3, base=args.base, n_classes=2), norm_mean=mean, norm_std=std,
                         building_class=ds.classes[ds.building_class])
    run, state = Run.start(run_folder("unet", args, ds.name), args, resume=resume, overwrite=overwrite)

    torch.manual_seed(args.seed)
    net = UNet(cfg.net).to(dev)   # initialised on the CPU: the same initial weights on every device
    opt = torch.optim.Adam(net.parameters(), lr=args.lr)
    gen = torch.Generator().manual_seed(args.seed)
    val_rgb, val_mask = grid_patches(val_data, g)
    meta = {"dataset": ds.name, "dataset_hash": ds.hash, "split": "train", "command": command_line(),
            "train_args": asdict(args), "run": str(run.path)}
    book = Bookkeeper(run, "unet", cfg, net, opt, gen, meta)
    book.resume(state)

    N, A, P = len(train_data.areas), g.area_px, g.patch
    with book.loop(args.iters, "train unet", progress):
        net.train()
        while book.it < args.iters:
            book.stop_if_requested()
            step_lr(opt, args.lr, args.lr_drop, args.iters, book.it)
            which = torch.randint(N, (args.batch,), generator=gen)
            top = torch.randint(A - P + 1, (args.batch,), generator=gen)
            left = torch.randint(A - P + 1, (args.batch,), generator=gen)
            flip = torch.randint(4, (args.batch,), generator=gen) if args.flips else None
            x = normalise(crop(train_data.areas, which, top, left, P, flip), cfg).to(dev)
            y = crop(train_data.masks, which, top, left, P, flip)[:, 0].long().to(dev)
            loss = F.cross_entropy(net(x), y)
            opt.zero_grad()
            loss.backward()
            opt.step()
            book.step()
            if book.due(args.val_every):
                net.eval()
                v = seg_scores(net, cfg, val_rgb, val_mask)
                net.train()
                book.validated({"loss": loss.item()}, v, score=v["val_iou"])
                book.bar.set_postfix(loss=f"{loss.item():.3f}", iou=f"{v['val_iou']:.3f}")
            if book.due(args.save_every):
                book.save_state()
    return book.finish(args.out)
