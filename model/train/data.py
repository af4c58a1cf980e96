"""Training data for the supervised networks: a split in memory, its statistics, patch pairs.

Pairs are cut at arbitrary pixel positions inside an area (not only on the game grid): the
goal patch lies one grid stride (or several, for the Global classifier) away from the current
patch in one of the classes' directions. With only ~150 training areas this multiplies the
distinct training pairs by thousands, and the grid-aligned pairs of the game are among them.
Flips mirror both patches and the offset together, as the game's flip augmentation does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from model.data.dataset import DatasetError, PreparedDataset
from model.env import symmetry
from model.rules import Grid


@dataclass
class SplitData:
    areas: torch.Tensor                 # [N, 3, A, A] float32 in [0, 1]
    masks: torch.Tensor | None          # [N, 1, A, A] float32 0/1 building masks, or None
    indices: list[int]                  # dataset indices of the areas
    grid: Grid


def load_split(ds: PreparedDataset, split: str, with_masks: bool = False) -> SplitData:
    idx = ds.split_indices(split)
    if not idx:
        raise DatasetError(f"dataset {ds.name!r} has no areas in split {split!r}")
    areas = torch.from_numpy(np.ascontiguousarray(ds.areas[idx], dtype=np.float32))
    masks = None
    if with_masks:
        if ds.masks is None or ds.building_class is None:
            raise DatasetError(f"dataset {ds.name!r} has no building masks")
        m = np.asarray(ds.masks[idx]) == ds.building_class
        masks = torch.from_numpy(m.astype(np.float32))[:, None]
    return SplitData(areas, masks, idx, ds.grid)


def channel_stats(areas: torch.Tensor) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Per-channel mean and (population) std over every pixel of the areas, in float64."""
    x = areas.double().transpose(0, 1).reshape(areas.shape[1], -1)
    return tuple(float(v) for v in x.mean(1)), tuple(float(v) for v in x.std(1, unbiased=False))


def crop(images: torch.Tensor, which: torch.Tensor, top: torch.Tensor, left: torch.Tensor, size: int,
         flip: torch.Tensor | None = None) -> torch.Tensor:
    """[n, C, size, size] crops of images[which] at (top, left), each shown under its flip code
    (model/env/symmetry.py: bit 2 transposes, bit 0 mirrors left-right, bit 1 top-bottom), as a
    flipped area shows it.

    Sliced one by one and flipped per code group: the same values as one advanced-indexing gather
    over [n, C, size, size] index tensors, 2.6x faster (12.4 -> 4.8 ms for 256 RGB patches of 48 px;
    two per embedder training step)."""
    out = torch.stack([images[w, :, t:t + size, l:l + size]
                       for w, t, l in zip(which.tolist(), top.tolist(), left.tolist())])
    if flip is not None:
        for f in range(1, symmetry.N_SYMMETRIES):     # (training flips use 1..3; a square crop takes all 8)
            sel = (flip == f).nonzero()[:, 0]
            if len(sel):
                out[sel] = symmetry.transform(out[sel], f)
    return out


def flip_offsets(offsets: list[tuple[int, int]]) -> torch.Tensor:
    """[4, K]: the class index that class k becomes under each flip code."""
    index = {o: k for k, o in enumerate(offsets)}
    table = torch.empty(symmetry.N_FLIPS, len(offsets), dtype=torch.long)
    for f in range(symmetry.N_FLIPS):
        for k, o in enumerate(offsets):
            table[f, k] = index[symmetry.delta_to_view(o, f)]
    return table


def game_offset_weights(grid: Grid, offsets: list[tuple[int, int]]) -> torch.Tensor:
    """How often each offset occurs between start and goal when games are drawn as in training
    (difficulty uniform, then a uniform pair at that difficulty)."""
    w = torch.zeros(len(offsets), dtype=torch.float64)
    index = {o: k for k, o in enumerate(offsets)}
    for d in range(1, grid.max_distance + 1):
        pairs = grid.pairs_at_distance(d)
        for s, g in pairs:
            w[index[(g[0] - s[0], g[1] - s[1])]] += 1.0 / len(pairs)
    return w / w.sum()


class PairSampler:
    """Random (current, goal) patch pairs whose goal lies `offsets[label]` grid strides away.

    `aligned=False`: the current patch's top-left is any pixel that keeps both patches inside
    the area; `aligned=True`: only grid cells (the game's own pairs). `classes`: the label of
    each offset (offsets may share one, if a flip maps them all into one class); None: the
    offset's index."""

    def __init__(self, data: SplitData, offsets: list[tuple[int, int]], weights: torch.Tensor | None = None,
                 aligned: bool = False, flips: bool = True, classes: torch.Tensor | None = None):
        self.data, self.offsets, self.aligned, self.flips = data, offsets, aligned, flips
        g = data.grid
        self.P, self.stride, self.A = g.patch, g.stride, g.area_px
        self.off = torch.tensor(offsets, dtype=torch.long)
        self.weights = (torch.full((len(offsets),), 1.0 / len(offsets), dtype=torch.float64)
                        if weights is None else weights.double())
        self.flip_table = flip_offsets(offsets)
        if classes is not None:
            if len(classes) != len(offsets):
                raise ValueError(f"{len(classes)} classes for {len(offsets)} offsets: each offset needs one")
            flipped = classes[self.flip_table]      # [4, K]: the class that offset k's pair shows under each flip
            for c in classes.unique():              # one class's offsets must all land in one class under a flip
                of_c = flipped[:, classes == c]
                if (of_c != of_c[:, :1]).any():
                    raise ValueError("each offset needs one class, and a flip must map a class's offsets into one class")
            self.flip_table = flipped
        self.grid_tops = torch.tensor([g.box((r, 0))[0] for r in range(g.rows)])
        self.grid_lefts = torch.tensor([g.box((0, c))[1] for c in range(g.cols)])

    def _position(self, d: torch.Tensor, n_cells: int, firsts: torch.Tensor, gen: torch.Generator):
        """A start coordinate along one axis with the goal `d` strides away, both inside."""
        s = self.stride
        if self.aligned:
            lo = torch.clamp(-d, min=0)              # first cell index that keeps the goal inside
            hi = n_cells - 1 - torch.clamp(d, min=0)
            i = lo + (torch.rand(len(d), generator=gen, dtype=torch.float64) * (hi - lo + 1)).long()
            return firsts[i]
        lo = torch.clamp(-d * s, min=0) + int(firsts[0])
        hi = self.A - self.P - torch.clamp(d * s, min=0) - int(firsts[0])
        return lo + (torch.rand(len(d), generator=gen, dtype=torch.float64) * (hi - lo + 1)).long()

    def sample(self, n: int, gen: torch.Generator):
        """(current [n,C,P,P], goal [n,C,P,P], label [n], current mask, goal mask) in [0, 1]."""
        N = len(self.data.areas)
        which = torch.randint(N, (n,), generator=gen)
        label = torch.multinomial(self.weights, n, replacement=True, generator=gen)
        dr, dc = self.off[label, 0], self.off[label, 1]
        g = self.data.grid
        top = self._position(dr, g.rows, self.grid_tops, gen)
        left = self._position(dc, g.cols, self.grid_lefts, gen)
        flip = torch.randint(4, (n,), generator=gen) if self.flips else torch.zeros(n, dtype=torch.long)
        gtop, gleft = top + dr * self.stride, left + dc * self.stride
        cur = crop(self.data.areas, which, top, left, self.P, flip)
        goal = crop(self.data.areas, which, gtop, gleft, self.P, flip)
        cm = gm = None
        if self.data.masks is not None:
            cm = crop(self.data.masks, which, top, left, self.P, flip)
            gm = crop(self.data.masks, which, gtop, gleft, self.P, flip)
        return cur, goal, self.flip_table[flip, label], cm, gm


def grid_pairs(data: SplitData, offsets: list[tuple[int, int]]):
    """Every grid-aligned pair of every area whose offset is a class, unflipped (validation):
    (current, goal, label, current mask, goal mask)."""
    g = data.grid
    which, tops, lefts, gtops, glefts, labels = [], [], [], [], [], []
    for k, (dr, dc) in enumerate(offsets):
        for cell in g.cells():
            other = (cell[0] + dr, cell[1] + dc)
            if not g.inside(other):
                continue
            t, l, _, _ = g.box(cell)
            gt, gl, _, _ = g.box(other)
            for a in range(len(data.areas)):
                which.append(a); tops.append(t); lefts.append(l); gtops.append(gt); glefts.append(gl); labels.append(k)
    T = lambda v: torch.tensor(v, dtype=torch.long)  # noqa: E731
    which, tops, lefts, gtops, glefts = T(which), T(tops), T(lefts), T(gtops), T(glefts)
    cur = crop(data.areas, which, tops, lefts, g.patch)
    goal = crop(data.areas, which, gtops, glefts, g.patch)
    cm = gm = None
    if data.masks is not None:
        cm = crop(data.masks, which, tops, lefts, g.patch)
        gm = crop(data.masks, which, gtops, glefts, g.patch)
    return cur, goal, T(labels), cm, gm
