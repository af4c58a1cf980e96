"""The pair embedder's direction logits averaged over the 8 symmetric views of a pair.

Turning or mirroring both patches of a (current, goal) pair turns the goal's direction with
them: under symmetry s the pair's class k (move k) shows as class `action_to_view(k, s)`. The
embedder was trained on flipped pairs, so each of the 8 views is a fair second look; averaging
its logits over the views, each read back in the original frame, is test-time augmentation. On
the Dubai validation neighbour pairs it lifts the 8-way accuracy from 0.441 to 0.485
(embedder-12k) and from 0.467 to 0.506 (embedder-24k) (`airloc inspect embedder`;
docs/training.md, "Levers").

Only the logits are averaged: the hidden vector is not equivariant, so the identity view's is
kept. Classes past the 8 directions (the "not a neighbour" class) do not turn and are averaged
as they are. A batch of B pairs is run as one batch of 8B, view-major: rows s*B .. s*B + B - 1
are view s.
"""

from __future__ import annotations

import torch

from model.env import symmetry
from model.rules import N_ACTIONS

N_VIEWS = symmetry.N_SYMMETRIES


def view_index(n_out: int, n_views: int = N_VIEWS) -> torch.Tensor:
    """[n_views, n_out]: where class k of a pair sits among view s's logits (views 0..n_views-1;
    4: the flips alone)."""
    table = torch.arange(n_out).repeat(n_views, 1)
    for s in range(n_views):
        for k in range(min(n_out, N_ACTIONS)):
            table[s, k] = symmetry.action_to_view(k, s)
    return table


def stack_views(x: torch.Tensor, n_views: int = N_VIEWS) -> torch.Tensor:
    """[B, C, P, P] square patches -> [n_views B, C, P, P], view-major."""
    return torch.cat([symmetry.transform(x, s) for s in range(n_views)], 0)


def mean_over_views(logits: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """[VB, n_out] view-major logits of V views -> [B, n_out]: each view's logits read back in
    the original frame (`index` from `view_index`, [V, n_out]), then their mean."""
    n = logits.shape[-1]
    per_view = logits.view(len(index), -1, n)
    back = torch.gather(per_view, 2, index.to(logits.device)[:, None, :].expand(-1, per_view.shape[1], -1))
    return back.mean(0)


def first_view(x: torch.Tensor) -> torch.Tensor:
    """The identity view's rows of a view-major [8B, ...] tensor."""
    return x[: len(x) // N_VIEWS]


def view_mean_logits(net, cur: torch.Tensor, goal: torch.Tensor, index: torch.Tensor,
                     memory_format: torch.memory_format | None = None) -> torch.Tensor:
    """A pair network's logits for (cur, goal) pairs (inputs prepared, [B, C, P, P]) averaged over
    the len(index) views of `view_index`: [B, n_out]. `memory_format`: the stacked views' (e.g.
    channels_last, the faster convolutions of a big batch on a CPU)."""
    c, g = stack_views(cur, len(index)), stack_views(goal, len(index))
    if memory_format is not None:
        c, g = c.contiguous(memory_format=memory_format), g.contiguous(memory_format=memory_format)
    _, logits = net(c, g)
    return mean_over_views(logits, index)
