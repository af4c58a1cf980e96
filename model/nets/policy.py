"""The AiRLoc policy: pair embedding + 2-D position encoding -> LSTM -> linear -> softmax.

Per move: the embedder sees (current patch, goal patch) and gives a hidden vector e and 8
direction logits l; x = e + PE(position); the recurrent core reads x (and l, when
`logits_in_input`); the head's 8 outputs (+ l's 8 direction logits, when `residual`, times a
learnt weight with `residual_weight = "learnt"`) are the move logits. An embedder with the "not a
neighbour" class (EmbedderConfig.far) gives 9 logits: the core reads all 9, the residual adds the
8 directions. With `symmetric_logits`, l is the mean of the embedder's logits over the 8 symmetric
views of the pair (model/nets/views.py); e stays the pair's own.
Every option of the thesis's ablations is a switch in `AgentConfig`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from model.nets.embedder import EmbedderConfig, PairEmbedder
from model.nets.position import PositionConfig, encode
from model.nets.unet import UNet, UNetConfig
from model.nets.views import first_view, mean_over_views, stack_views, view_index

SEG_MODES = ("none", "gt", "unet")


@dataclass(frozen=True)
class AgentConfig:
    embedder: EmbedderConfig = field(default_factory=EmbedderConfig)
    position: PositionConfig = field(default_factory=PositionConfig)
    hidden: int = 256
    use_lstm: bool = True           # False: a feed-forward layer with no memory
    use_position: bool = True
    use_rgb: bool = True            # False: RGB input replaced by zeros
    residual: bool = True           # add the embedder's own logits to the head output
    # "fixed": head + l; "learnt": head + w * l, one weight w learnt from 1 with the head (so the
    # policy may learn how far to trust the embedder's direction, e.g. next to the goal)
    residual_weight: str = "fixed"
    logits_in_input: bool = True    # feed the embedder's logits to the recurrent core too
    # l averaged over the pair's 8 symmetric views (test-time augmentation of the embedder, in
    # training and in play; 8x the embedder's work per move; model/nets/views.py)
    symmetric_logits: bool = False
    # How one move runs the LSTM (AirLocPolicy.core): "fused" = nn.LSTM (the reference,
    # bit-identical to the original release); "cell" = the gates written out, ~4x faster for one
    # game on a CPU and what the product's REINFORCE trains with. Same weights either way;
    # outputs equal to rounding.
    lstm_step: str = "fused"
    freeze_embedder: bool = True
    seg: str = "none"               # "gt": ground-truth building mask as a 4th channel; "unet": predicted
    unet: UNetConfig | None = None
    norm_mean: tuple[float, float, float] = (0.5, 0.5, 0.5)
    norm_std: tuple[float, float, float] = (0.25, 0.25, 0.25)
    # Environment settings the agent was trained with (the checkpoint carries them).
    off_area_fill: tuple[float, ...] = (0.0, 0.0, 0.0)   # RGB in [0, 1] shown off the area
    grid_rows: int = 5
    grid_cols: int = 5
    grid_gap: int = 4

    def __post_init__(self):
        if self.seg not in SEG_MODES:
            raise ValueError(f"unknown segmentation mode {self.seg!r}: choose one of {', '.join(SEG_MODES)}")
        want = 4 if self.seg != "none" else 3
        if self.embedder.in_channels != want:
            raise ValueError(f"seg={self.seg!r} needs an embedder with {want} input channels, "
                             f"not {self.embedder.in_channels}")
        if self.residual_weight not in ("fixed", "learnt"):
            raise ValueError(f"unknown residual_weight {self.residual_weight!r}: choose fixed or learnt")
        if self.lstm_step not in ("fused", "cell"):
            raise ValueError(f"unknown lstm_step {self.lstm_step!r}: choose fused or cell")
        if self.use_position and self.position.dim != self.embedder.latent:
            raise ValueError(f"position encoding has {self.position.dim} dims but the embedding {self.embedder.latent}")


class AirLocPolicy(nn.Module):
    def __init__(self, cfg: AgentConfig = AgentConfig()):
        super().__init__()
        self.cfg = cfg
        self.patch_emb = PairEmbedder(cfg.embedder)
        n_in = cfg.embedder.latent + (cfg.embedder.n_out if cfg.logits_in_input else 0)
        if cfg.use_lstm:
            self.rnn = nn.LSTM(n_in, cfg.hidden, batch_first=True)
        else:
            self.ff = nn.Sequential(nn.Linear(n_in, cfg.hidden), nn.ReLU())
        self.fc = nn.Linear(cfg.hidden, 8)
        if cfg.residual and cfg.residual_weight == "learnt":
            self.residual_w = nn.Parameter(torch.ones(()))
        self.seg_net = UNet(cfg.unet or UNetConfig()) if cfg.seg == "unet" else None
        self.register_buffer("mean", torch.tensor(cfg.norm_mean, dtype=torch.float32).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(cfg.norm_std, dtype=torch.float32).view(1, 3, 1, 1), persistent=False)
        if cfg.symmetric_logits:
            self.register_buffer("view_index", view_index(cfg.embedder.n_out), persistent=False)

    # -- input ---------------------------------------------------------------------------------
    def prepare(self, rgb: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """[B, 3, P, P] in [0, 1] (+ [B, 1, P, P] building mask) -> the embedder's input."""
        x = (rgb - self.mean) / self.std
        if self.cfg.seg == "unet":
            mask = self.seg_net.predict_mask(x)
        elif self.cfg.seg == "gt" and mask is None:
            raise ValueError("this agent needs ground-truth building masks (seg='gt')")
        if not self.cfg.use_rgb:
            x = torch.zeros_like(x)
        return torch.cat([x, mask], 1) if self.cfg.seg != "none" else x

    def _views(self, x: torch.Tensor, views: bool | None = None) -> torch.Tensor:
        """The embedder's input for each pair: its 8 views with `symmetric_logits` (or `views`), else itself."""
        return stack_views(x) if (self.cfg.symmetric_logits if views is None else views) else x

    def _reduce(self, e: torch.Tensor, l: torch.Tensor, views: bool | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(e, l) of the pairs from the embedder's outputs on `_views` of them."""
        if not (self.cfg.symmetric_logits if views is None else views):
            return e, l
        return first_view(e), mean_over_views(l, self.view_index)

    def embed(self, cur, goal, cur_mask=None, goal_mask=None):
        """(e [B, latent], l [B, n_out]): the pair embedding of current and goal patches (the
        reference; `embed_goal` and `embed_current` compute the same in two parts)."""
        return self._reduce(*self.patch_emb(self._views(self.prepare(cur, cur_mask)),
                                            self._views(self.prepare(goal, goal_mask))))

    def embed_goal(self, goal, goal_mask=None, views: bool | None = None) -> torch.Tensor:
        """The goal patches' features: everything of the embedding that depends on the goal alone
        (the goal branch's first stage; early fusion: the branches meet only after it). Constant
        over a game, so computed once per game (the players in model/agents/airloc.py, the
        training embeddings in model/train/cache.py); `embed_current` takes them. With
        `symmetric_logits`: of the goals' 8 views, view-major ([8B, ...]). `views=False`: of the
        goals alone whatever the config (the embedding cache averages the views itself)."""
        return self.patch_emb.goal_double_conv1(self._views(self.prepare(goal, goal_mask), views))


    def embed_current(self, cur, goal_feats: torch.Tensor, cur_mask=None,
                      pairs: tuple[torch.Tensor, torch.Tensor] | None = None, views: bool | None = None):
        """(e, l) of current patches against goals given by their `embed_goal` features, row b
        against row b: the operations of `embed`, so the same values.

        `pairs` = (i, j): of every pair (cur[i[k]], goal_feats[j[k]]) instead, each current
        patch's own first stage computed once however many pairs it is in; the pairs are fused in
        channels_last memory format (2-3x faster convolutions on a CPU for the many pairs of the
        embedding cache, model/train/cache.py)."""
        emb = self.patch_emb
        s1 = emb.start_double_conv1(self._views(self.prepare(cur, cur_mask), views))
        if pairs is None:
            return self._reduce(*emb.fuse(s1, goal_feats), views)
        i, j = pairs
        if self.cfg.symmetric_logits if views is None else views:     # pair k of view v: rows i[k], j[k] of view v
            nc, ng = len(cur), len(goal_feats) // len(self.view_index)
            i = torch.cat([i + v * nc for v in range(len(self.view_index))])
            j = torch.cat([j + v * ng for v in range(len(self.view_index))])
        cl = torch.channels_last
        return self._reduce(*emb.fuse(s1[i].contiguous(memory_format=cl), goal_feats[j].contiguous(memory_format=cl)), views)

    def embedding_state(self) -> dict[str, torch.Tensor]:
        """The weights the embedding depends on (the pair embedder's, and the U-Net's with
        seg="unet"), by name in sorted order: what cached embeddings are keyed by."""
        sd = self.state_dict()
        return {k: sd[k] for k in sorted(sd) if k.startswith(("patch_emb.", "seg_net."))}

    # -- one move ------------------------------------------------------------------------------
    def core(self, e: torch.Tensor, l: torch.Tensor, position: torch.Tensor, state=None,
             position_code: torch.Tensor | None = None):
        """One move of a batch of games: from the embedding (e [B, latent], l [B, n_out]) at
        `position` ([B, 2] cells) to (move logits, head output, new state). `state` is the LSTM's
        (h, c), each [1, B, hidden] as nn.LSTM keeps them, or None at the start of a game;
        `position_code`: encode(position) computed beforehand (players keep it per cell), None
        computes it here. Training (model/train/reinforce.py) and play run this same method.

        One LSTM, its step run one of two ways (`AgentConfig.lstm_step`, the same weights):
        "fused" calls the nn.LSTM module, the reference (bit-identical to the original release,
        which converted checkpoints replay); "cell" is its gates written out (`_lstm_cell`), what
        trained agents use: a fused single-layer LSTM is slow to backpropagate one step at a time
        on a CPU, and ~4x slower for one game. Equal to float rounding (tests/model/test_nets.py)."""
        x = e
        if self.cfg.use_position:
            x = x + (position_code if position_code is not None else encode(position, self.cfg.position))
        if self.cfg.logits_in_input:
            x = torch.cat([x, l], -1)
        if not self.cfg.use_lstm:
            h = self.ff(x)
        elif self.cfg.lstm_step == "fused":
            h, state = self.rnn(x[:, None], state)
            h = h[:, 0]
        else:
            h, state = self._lstm_cell(x, state)
        head = self.fc(h)
        if not self.cfg.residual:
            return head, head, state
        l8 = l[..., :8]
        return head + (self.residual_w * l8 if self.cfg.residual_weight == "learnt" else l8), head, state

    def _lstm_cell(self, x: torch.Tensor, state):
        """nn.LSTM's step for one layer, written out with its weights and gate order."""
        r = self.rnn
        if state is None:
            h = c = x.new_zeros(len(x), self.cfg.hidden)
        else:
            h, c = state[0][0], state[1][0]
        gates = F.linear(x, r.weight_ih_l0, r.bias_ih_l0) + F.linear(h, r.weight_hh_l0, r.bias_hh_l0)
        i, f, g, o = gates.chunk(4, 1)   # PyTorch's gate order
        c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
        h = torch.sigmoid(o) * torch.tanh(c)
        return h, (h[None], c[None])

    def step(self, cur, goal, position, state=None, cur_mask=None, goal_mask=None):
        e, l = self.embed(cur, goal, cur_mask, goal_mask)
        logits, head, state = self.core(e, l, position, state)
        return logits, state, {"embedder_logits": l, "head": head}

    # -- one game, move by move (inference) --------------------------------------------------------
    def step_with_goal(self, cur, goal_s1: torch.Tensor, position, state=None, cur_mask=None,
                       position_code: torch.Tensor | None = None):
        """`step` with the goal's features from `embed_goal` (and, optionally, the position's
        code): the same operations on the same values, so the same outputs bit for bit (tested).

        The embedder's layers are called as the functions their modules call (`_units`), with the
        2x2 max-pool computed without max_pool2d's index search: at batch 1 on a CPU every call and
        operator costs microseconds of its own (docs/training.md, "Inference")."""
        emb = self.patch_emb
        s1 = _units(emb.start_double_conv1, self._views(self.prepare(cur, cur_mask)))
        s2 = _units(emb.start_double_conv2, torch.cat([s1, goal_s1], 1))
        g2 = _units(emb.goal_double_conv2, torch.cat([goal_s1, s1], 1))
        e = torch.relu(F.linear(torch.cat([s2, g2], 1).flatten(1), emb.fc_int.weight, emb.fc_int.bias))
        e, l = self._reduce(e, F.linear(e, emb.fc_out.weight, emb.fc_out.bias))
        logits, head, state = self.core(e, l, position, state, position_code)
        return logits, state, {"embedder_logits": l, "head": head}


def _units(double, x: torch.Tensor) -> torch.Tensor:
    """DoubleUnit.forward (model/nets/embedder.py: conv, ReLU, max-pool, twice) as functions, with
    the modules' settings and the same values bit for bit (tested), without six module calls."""
    for unit in (double.block1, double.block2):
        c = unit.conv
        x = _relu_max_pool(F.conv2d(x, c.weight, c.bias, c.stride, c.padding, c.dilation, c.groups), unit.pool)
    return x


def _relu_max_pool(y: torch.Tensor, pool: nn.MaxPool2d) -> torch.Tensor:
    """The values of pool(relu(y)). For the 2x2, stride-2 pool of the embedder (on even sizes): the elementwise
    maximum of the four strided quarter views, then the ReLU. A maximum picks one of its inputs
    and the ReLU is monotone, so the values are the same; max_pool2d's CPU kernel tracks the
    index of each maximum with data-dependent branches and costs 2-6x more at batch 1."""
    k, s = pool.kernel_size, pool.stride
    if (k in (2, (2, 2)) and s in (2, (2, 2)) and pool.padding in (0, (0, 0)) and pool.dilation in (1, (1, 1))
            and not pool.ceil_mode and y.shape[-1] % 2 == 0 and y.shape[-2] % 2 == 0):
        top = torch.maximum(y[..., 0::2, 0::2], y[..., 0::2, 1::2])
        return torch.relu_(torch.maximum(top, torch.maximum(y[..., 1::2, 0::2], y[..., 1::2, 1::2])))
    return F.max_pool2d(torch.relu(y), k, s, pool.padding, pool.dilation, pool.ceil_mode)
