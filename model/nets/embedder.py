"""The pair patch embedder (Doersch-style): which of the 8 neighbours is the goal patch?

Two branches of conv3x3 + ReLU + maxpool2 units. After two units each, the branches' maps are
stacked on channels (own branch first) and each branch goes on through two more units; the
two final maps are flattened and fused into a `latent`-d vector, then an `n_out`-way head.
Widths scale with the input channels c: 2c, 3c | 12c, 18c (3 -> 6, 9 | 36, 54 for RGB).

Early fusion means the first stage depends on one patch only: `stage1` is computed once per
patch and reused for every pair it appears in (cached embeddings, the batched env).
Module names follow the original release so that its weights map key for key.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import nn


@dataclass(frozen=True)
class EmbedderConfig:
    in_channels: int = 3     # 4 with a segmentation channel
    patch: int = 48
    latent: int = 256
    n_out: int = 8           # 8 neighbour directions; 80 relative offsets for the Global baseline
    # True: a 9th output, after the 8 directions, says "the goal is not a neighbour" (2+ moves
    # away). The 8 direction logits keep their meaning; the agent and Local read those.
    far: bool = False

    def __post_init__(self):
        if self.far and self.n_out != 9:
            raise ValueError(f"an embedder with the 'not a neighbour' class has 9 outputs, not {self.n_out}")

    @property
    def directions(self) -> bool:
        """Whether the head is the 8 neighbour directions (+ "not a neighbour"): what Local plays."""
        return self.n_out == 8 + self.far


class ConvUnit(nn.Module):
    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, 3, stride=1, padding=1, bias=True)
        self.pool = nn.MaxPool2d(2, 2)

    def forward(self, x):
        return self.pool(torch.relu(self.conv(x)))


class DoubleUnit(nn.Module):
    def __init__(self, cin: int, cmid: int, cout: int):
        super().__init__()
        self.block1 = ConvUnit(cin, cmid)
        self.block2 = ConvUnit(cmid, cout)

    def forward(self, x):
        return self.block2(self.block1(x))


class PairEmbedder(nn.Module):
    def __init__(self, cfg: EmbedderConfig = EmbedderConfig()):
        super().__init__()
        self.cfg = cfg
        c = cfg.in_channels
        self.start_double_conv1 = DoubleUnit(c, 2 * c, 3 * c)
        self.goal_double_conv1 = DoubleUnit(c, 2 * c, 3 * c)
        self.start_double_conv2 = DoubleUnit(6 * c, 12 * c, 18 * c)
        self.goal_double_conv2 = DoubleUnit(6 * c, 12 * c, 18 * c)
        side = cfg.patch // 16
        if side < 1:
            raise ValueError(f"patches of {cfg.patch} px are too small for four 2x poolings")
        self.fc_int = nn.Linear(2 * 18 * c * side * side, cfg.latent)
        self.fc_out = nn.Linear(cfg.latent, cfg.n_out)

    def stage1(self, current: torch.Tensor, goal: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-patch features: the current patch through the start branch, the goal through the goal branch."""
        return self.start_double_conv1(current), self.goal_double_conv1(goal)

    def fuse(self, s1_current: torch.Tensor, s1_goal: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        s2 = self.start_double_conv2(torch.cat([s1_current, s1_goal], 1))
        g2 = self.goal_double_conv2(torch.cat([s1_goal, s1_current], 1))
        hidden = torch.relu(self.fc_int(torch.cat([s2, g2], 1).flatten(1)))
        return hidden, self.fc_out(hidden)

    def forward(self, current: torch.Tensor, goal: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(hidden [B, latent], logits [B, n_out]) for a batch of (current, goal) patch pairs."""
        return self.fuse(*self.stage1(current, goal))


GLOBAL_JUMPS = ("inside", "all")


@dataclass(frozen=True)
class EmbedderModelConfig:
    """A trained pair network as its checkpoint holds it: the network and how patches are fed to it.

    Used for the pretrained embedder (kind "embedder", n_out = 8) and the Global baseline's
    relative-offset classifier (kind "global", n_out = one class per offset of the grid)."""

    net: EmbedderConfig = field(default_factory=EmbedderConfig)
    norm_mean: tuple[float, ...] = (0.5, 0.5, 0.5)   # per RGB channel, of the training split
    norm_std: tuple[float, ...] = (0.25, 0.25, 0.25)
    seg: str = "none"               # "gt": the 4th input channel is the building mask (0/1)
    off_area_fill: tuple[float, ...] = (0.0, 0.0, 0.0)   # RGB in [0, 1] shown off the area
    grid_rows: int = 5
    grid_cols: int = 5
    grid_gap: int = 4
    # Kind "global" only: which of the offsets the Global agent may jump to. "inside": those that
    # land inside the grid from its start cell (the product's default); "all": every one of the
    # n_out offsets, most of which leave the area from most cells (the text's Global).
    jumps: str = "inside"

    def __post_init__(self):
        if self.jumps not in GLOBAL_JUMPS:
            raise ValueError(f"unknown Global jump set {self.jumps!r}: choose {' or '.join(GLOBAL_JUMPS)}")
        if self.seg not in ("none", "gt"):
            raise ValueError(f"an embedder's segmentation channel is 'none' or 'gt', not {self.seg!r}")
        want = 4 if self.seg == "gt" else 3
        if self.net.in_channels != want:
            raise ValueError(f"seg={self.seg!r} needs {want} input channels, not {self.net.in_channels}")

    def prepare(self, rgb: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """[B, 3, P, P] in [0, 1] (+ [B, 1, P, P] 0/1 mask) -> the network's input."""
        mean = torch.tensor(self.norm_mean, dtype=rgb.dtype).view(1, -1, 1, 1)
        std = torch.tensor(self.norm_std, dtype=rgb.dtype).view(1, -1, 1, 1)
        x = (rgb - mean) / std
        if self.seg == "gt":
            if mask is None:
                raise ValueError("this network needs ground-truth building masks (seg='gt')")
            x = torch.cat([x, mask.to(x.dtype)], 1)
        return x


def relative_offsets(rows: int, cols: int) -> list[tuple[int, int]]:
    """The Global baseline's classes: every (d_row, d_col) != (0, 0) between two cells of a
    rows x cols grid, in row-major order of the offset (80 for 5x5)."""
    return [(dr, dc) for dr in range(-(rows - 1), rows) for dc in range(-(cols - 1), cols) if (dr, dc) != (0, 0)]


def load_pair_network(path, kind: str | None = None) -> tuple[PairEmbedder, EmbedderModelConfig, dict]:
    """A trained embedder or Global classifier from a product checkpoint: (net in eval mode, config, meta)."""
    from model import checkpoint

    ck = checkpoint.load(path)
    want = (kind,) if kind else ("embedder", "global")
    if ck["kind"] not in want:
        raise checkpoint.CheckpointError(f"{path}: a {ck['kind']} checkpoint, not {' or '.join(want)}")
    cfg = ck["config"]
    if not isinstance(cfg, EmbedderModelConfig):
        raise checkpoint.CheckpointError(f"{path}: config is a {type(cfg).__name__}, not an EmbedderModelConfig")
    net = PairEmbedder(cfg.net)
    net.load_state_dict(ck["state_dict"])
    return net.eval(), cfg, {**ck["meta"], "kind": ck["kind"], "path": str(Path(path))}
