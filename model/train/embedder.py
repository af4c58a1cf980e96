"""Pretrain the pair patch embedder: which of the 8 neighbours is the goal patch? (`airloc train embedder`)

Self-supervised on the training split: a batch of (current, goal) pairs one grid stride apart
in a random direction (with --far F, a fraction F of the pairs lie 2+ strides apart instead and
form a 9th class, "not a neighbour"), cut at random pixel positions (see model/train/data.py), randomly
flipped; cross-entropy on the direction; Adam. Validation accuracy is measured on every
grid-aligned neighbour pair of the validation split's areas (no flips), and the checkpoint
with the best validation accuracy is kept. The same loop trains the Global baseline's
relative-offset classifier (model/train/global_offsets.py) with other classes and validation.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import torch
import torch.nn.functional as F

from model.data.dataset import PreparedDataset
from model.device import resolve as resolve_device
from model.rules import ACTIONS
from model.nets.embedder import EmbedderConfig, EmbedderModelConfig, PairEmbedder, load_pair_network, relative_offsets
from model.nets.views import view_index, view_mean_logits
from model.paths import resolve_dataset
from model.train.data import PairSampler, SplitData, channel_stats, grid_pairs, load_split
from model.train.runs import Bookkeeper, Run, command_line, run_folder, step_lr


@dataclass
class EmbedderArgs:
    dataset: str
    """prepared dataset (folder, or name under datasets/); trains on its train split"""
    seg: Literal["none", "gt"] = "none"
    """gt: add the ground-truth building mask as a 4th input channel"""
    iters: int = 6000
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
    far: float = 0.0
    """fraction of training pairs whose goal is 2+ grid strides away (any such offset inside the
    grid, uniformly), labelled with a 9th class "not a neighbour" (0: the 8-way embedder). Validation
    then selects on the balanced accuracy over the 9 classes"""
    distill: str = ""
    """an 8-way embedder checkpoint (the teacher): start from its weights and learn, beside the
    labels, its logits averaged over the 8 symmetric views of each pair (model/nets/views.py), so
    that one view of the pair gives what eight gave the teacher"""
    distill_weight: float = 0.5
    """with --distill: the weight of the teacher's term in the loss, (1 - w) CE(labels) + w KL"""
    distill_temp: float = 1.0
    """with --distill: the softmax temperature of both sides of the KL term (scaled by its square)"""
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
    """run folder (default runs/embedder-<dataset>[-seg])"""
    out: str = ""
    """also copy the best checkpoint to this path"""


def neighbour_offsets() -> list[tuple[int, int]]:
    """The 8 classes, in the action order: class k means the goal is one move `k` away."""
    return list(ACTIONS)


def far_offsets(rows: int, cols: int) -> list[tuple[int, int]]:
    """Every offset between two cells of the grid that is not a neighbour's (Chebyshev distance 2+):
    the pairs of the "not a neighbour" class."""
    return [o for o in relative_offsets(rows, cols) if max(abs(o[0]), abs(o[1])) >= 2]


def init_weights(net: PairEmbedder) -> None:
    """He initialisation (zero biases, a small output layer). With PyTorch's default init the
    activations shrink layer by layer and the 8-way loss sits at chance (ln 8) for many
    hundreds of steps before it starts to fall; with this one it falls within a few hundred."""
    for m in net.modules():
        if isinstance(m, (torch.nn.Conv2d, torch.nn.Linear)):
            torch.nn.init.kaiming_normal_(m.weight, nonlinearity="relu")
            torch.nn.init.zeros_(m.bias)
    torch.nn.init.normal_(net.fc_out.weight, std=0.01)


def _batched_logits(net: PairEmbedder, cfg: EmbedderModelConfig, pairs, batch: int):
    """(slice, logits) for each batch of validation `pairs`, no gradients, logits on the net's device."""
    cur, goal, label, cm, gm = pairs
    dev = next(net.parameters()).device
    with torch.no_grad():
        for i in range(0, len(label), batch):
            s = slice(i, i + batch)
            _, logits = net(cfg.prepare(cur[s], cm[s] if cm is not None else None).to(dev),
                            cfg.prepare(goal[s], gm[s] if gm is not None else None).to(dev))
            yield s, logits


def accuracy_on(net: PairEmbedder, cfg: EmbedderModelConfig, pairs, batch: int = 2048) -> dict:
    label = pairs[2]
    correct, loss = 0, 0.0
    for s, logits in _batched_logits(net, cfg, pairs, batch):
        y = label[s].to(logits.device)
        correct += int((logits.argmax(1) == y).sum())
        loss += float(F.cross_entropy(logits, y, reduction="sum"))
    return {"val_acc": correct / len(label), "val_loss": loss / len(label)}


def far_accuracy_on(net: PairEmbedder, cfg: EmbedderModelConfig, pairs, batch: int = 2048) -> dict:
    """Validation of a 9-class embedder (labels 0-7 directions, 8 "not a neighbour"): `val_acc` the
    balanced accuracy over the 9 classes (what selects the checkpoint); `val_acc8` the 8-way
    accuracy of the direction logits on the neighbour pairs (the 8-way embedder's `val_acc`);
    `val_near` / `val_far`: neighbour pairs not called far / far pairs called far."""
    label = pairs[2]
    pred, pred8, loss = [], [], 0.0
    for s, logits in _batched_logits(net, cfg, pairs, batch):
        loss += float(F.cross_entropy(logits, label[s].to(logits.device), reduction="sum"))
        pred.append(logits.argmax(1).cpu())
        pred8.append(logits[:, :8].argmax(1).cpu())
    pred, pred8 = torch.cat(pred), torch.cat(pred8)
    near = label < 8
    recall = [float((pred[label == k] == k).float().mean()) for k in range(9) if (label == k).any()]
    return {"val_acc": sum(recall) / len(recall), "val_loss": loss / len(label),
            "val_acc8": float((pred8[near] == label[near]).float().mean()),
            "val_near": float((pred[near] < 8).float().mean()), "val_far": float((pred[~near] == 8).float().mean())}


def train_pair_classifier(args, kind: str, offsets: list[tuple[int, int]], weights: torch.Tensor | None,
                          validate: Callable[[PairEmbedder, EmbedderModelConfig, SplitData], dict],
                          resume: bool = False, overwrite: bool = False, progress: bool = True,
                          init_from: str = "", jumps: str = "inside", meta_extra: dict | None = None,
                          classes: torch.Tensor | None = None, teacher: Callable | None = None,
                          init_head: bool = False) -> Path:
    """The shared loop. Returns the path of the best checkpoint (by validation `val_acc`).
    `classes`: the class of each offset (several offsets may share one: the 9-class embedder's
    "not a neighbour"); None: one class per offset;
    `init_from`: start from another pair network's weights (all but the output layer, unless
    `init_head`: a student starting as its teacher);
    `jumps`: the Global agent's jump set, recorded in the config (kind "global" only);
    `meta_extra`: more entries for the checkpoints' meta (the preset);
    `teacher`: (current, goal) network inputs -> the soft-target logits of knowledge distillation
    (`args.distill_weight`, `args.distill_temp`), called without gradients.
    `validate` gets the network on its device and the validation split on the CPU."""
    torch.set_num_threads(args.threads)
    dev = resolve_device(args.device)
    ds = PreparedDataset.open(resolve_dataset(args.dataset))
    train = load_split(ds, "train", with_masks=args.seg == "gt")
    val = load_split(ds, "val", with_masks=args.seg == "gt")
    g = ds.grid
    other = ocfg = None
    if init_from:
        other, ocfg, _ = load_pair_network(init_from)
    # A warm start keeps the normalisation its weights were trained with (a 5x5 embedder's, on
    # a 7x7 import of the same images, say); a cold start takes this training split's.
    mean, std = (ocfg.norm_mean, ocfg.norm_std) if ocfg is not None else channel_stats(train.areas)
    n_out = len(offsets) if classes is None else int(classes.max()) + 1
    far = kind == "embedder" and n_out == len(neighbour_offsets()) + 1
    cfg = EmbedderModelConfig(net=EmbedderConfig(in_channels=4 if args.seg == "gt" else 3, patch=g.patch,
                                                 n_out=n_out, far=far),
                              norm_mean=mean, norm_std=std, seg=args.seg,
                              grid_rows=g.rows, grid_cols=g.cols, grid_gap=g.gap, jumps=jumps)
    run, state = Run.start(run_folder(kind, args, ds.name), args, resume=resume, overwrite=overwrite)

    torch.manual_seed(args.seed)
    net = PairEmbedder(cfg.net)
    init_weights(net)
    if other is not None:
        if ocfg.net.in_channels != cfg.net.in_channels or ocfg.seg != cfg.seg:
            raise ValueError(f"{init_from} takes {ocfg.net.in_channels} input channels (seg {ocfg.seg!r}), "
                             f"this run {cfg.net.in_channels} (seg {cfg.seg!r})")
        net.load_state_dict({k: v for k, v in other.state_dict().items()
                             if init_head or not k.startswith("fc_out.")}, strict=False)
    net.to(dev)   # initialised on the CPU: the same initial weights on every device
    opt = torch.optim.Adam(net.parameters(), lr=args.lr)
    gen = torch.Generator().manual_seed(args.seed)
    sampler = PairSampler(train, offsets, weights, aligned=args.offsets == "grid", flips=args.flips, classes=classes)
    meta = {"dataset": ds.name, "dataset_hash": ds.hash, "split": "train", "command": command_line(),
            "train_args": asdict(args), "run": str(run.path), **(meta_extra or {})}
    book = Bookkeeper(run, kind, cfg, net, opt, gen, meta)
    book.resume(state)

    if book.it == 0:   # the untrained start, for the curve
        run.log({"iter": 0, **validate(net.eval(), cfg, val), "wall_s": 0.0})
        net.train()
    with book.loop(args.iters, f"train {kind}", progress):
        while book.it < args.iters:
            book.stop_if_requested()
            step_lr(opt, args.lr, args.lr_drop, args.iters, book.it)
            cur, goal, label, cm, gm = sampler.sample(args.batch, gen)   # on the CPU, from the one generator
            label = label.to(dev)
            cl = torch.channels_last   # 2x faster convolutions on a CPU
            x_cur = cfg.prepare(cur, cm).contiguous(memory_format=cl).to(dev)
            x_goal = cfg.prepare(goal, gm).contiguous(memory_format=cl).to(dev)
            _, logits = net(x_cur, x_goal)
            loss = F.cross_entropy(logits, label)
            if teacher is not None:
                w, temp = args.distill_weight, args.distill_temp
                with torch.no_grad():
                    target = teacher(x_cur, x_goal)
                kl = F.kl_div(F.log_softmax(logits / temp, 1), F.log_softmax(target / temp, 1), log_target=True,
                              reduction="batchmean")
                loss = (1 - w) * loss + w * temp * temp * kl
            opt.zero_grad()
            loss.backward()
            opt.step()
            book.step()
            if book.due(args.val_every):
                net.eval()
                v = validate(net, cfg, val)
                net.train()
                train = {"loss": loss.item(), "train_acc": float((logits.detach().argmax(1) == label).float().mean())}
                book.validated(train, v, score=v["val_acc"])
                book.bar.set_postfix(loss=f"{train['loss']:.3f}", val=f"{v['val_acc']:.3f}")
            if book.due(args.save_every):
                book.save_state()
    return book.finish(args.out)


def train(args: EmbedderArgs, resume: bool = False, overwrite: bool = False, progress: bool = True) -> Path:
    offsets = neighbour_offsets()
    weights = classes = None
    if not 0.0 <= args.far < 1.0:
        raise ValueError(f"--far is a fraction of the training pairs in [0, 1), not {args.far}")
    if args.far:
        g = PreparedDataset.open(resolve_dataset(args.dataset)).grid
        far = far_offsets(g.rows, g.cols)
        weights = torch.tensor([(1 - args.far) / len(offsets)] * len(offsets) + [args.far / len(far)] * len(far))
        classes = torch.tensor(list(range(len(offsets))) + [len(offsets)] * len(far))
        offsets = offsets + far
    teacher = None
    if args.distill:
        if args.far:
            raise ValueError("--distill trains an 8-way embedder; it does not go with --far")
        if not 0.0 <= args.distill_weight <= 1.0 or args.distill_temp <= 0:
            raise ValueError(f"--distill-weight is in [0, 1] and --distill-temp above 0, not "
                             f"{args.distill_weight} and {args.distill_temp}")
        teacher = view_mean_teacher(args.distill, args.seg, args.device)
    cache: dict = {}

    def validate(net, cfg, val):
        if "pairs" not in cache:   # every grid-aligned pair of every validation area whose offset is a class
            cur, goal, label, cm, gm = grid_pairs(val, offsets)
            cache["pairs"] = (cur, goal, label if classes is None else classes[label], cm, gm)
        return (accuracy_on if classes is None else far_accuracy_on)(net, cfg, cache["pairs"])

    return train_pair_classifier(args, "embedder", offsets, weights, validate, resume, overwrite, progress,
                                 classes=classes, init_from=args.distill, teacher=teacher, init_head=bool(args.distill))


def view_mean_teacher(path: str, seg: str, device: str) -> Callable:
    """The --distill teacher: an 8-way embedder whose logits, averaged over the pair's 8 symmetric
    views, are the soft target (the student is fed the teacher's normalisation: it starts from it)."""
    net, cfg, _ = load_pair_network(path, "embedder")
    if not cfg.net.directions or cfg.net.far:
        raise ValueError(f"--distill {path}: an 8-way embedder is needed, this one has {cfg.net.n_out} outputs")
    if cfg.seg != seg:
        raise ValueError(f"--distill {path}: trained with seg {cfg.seg!r}, this run has seg {seg!r}")
    net.to(resolve_device(device))
    index = view_index(cfg.net.n_out)

    return lambda x_cur, x_goal: view_mean_logits(net, x_cur, x_goal, index, torch.channels_last)
