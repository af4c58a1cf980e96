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

from dataclasses import dataclass

import torch
from torch import nn


@dataclass(frozen=True)
class EmbedderConfig:
    in_channels: int = 3     # 4 with a segmentation channel
    patch: int = 48
    latent: int = 256
    n_out: int = 8           # 8 neighbour directions; 80 relative offsets for the Global baseline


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
