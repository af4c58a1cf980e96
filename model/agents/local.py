"""The Local baseline: the pretrained pair embedder applied at every step.

At each state the embedder sees (current patch, goal patch) and its 8-way head says which
neighbour the goal is; the agent moves that way (argmax, or a sample of the softmax when
played stochastically). It has no memory and no position. Privileged Local is this agent
inside `baselines.Privileged`. `symmetric=True` (the kind "symmetric-local"): the embedder's
logits averaged over the pair's 8 symmetric views (model/nets/views.py), as an AiRLoc agent
trained with `--symmetric-logits` reads them.
"""

from __future__ import annotations

import dataclasses
import numpy as np
import torch

from model import checkpoint
from model.agents.base import Agent, Observation
from model.rules import N_ACTIONS
from model.nets.embedder import EmbedderConfig, PairEmbedder
from model.nets.policy import AgentConfig
from model.nets.views import view_index, view_mean_logits

_DEFAULTS = AgentConfig()   # the product's normalisation and fill, unless the checkpoint says otherwise


def _setting(name: str, cfg, meta: dict):
    """A preprocessing setting from the checkpoint's config or meta, else the product default."""
    if hasattr(cfg, name):
        return tuple(getattr(cfg, name))
    if name in meta:
        return tuple(meta[name])
    return tuple(getattr(_DEFAULTS, name))


def embedder_config(cfg) -> EmbedderConfig:
    """The EmbedderConfig inside an embedder checkpoint's config (the config itself, or a field)."""
    if isinstance(cfg, EmbedderConfig):
        return cfg
    for f in dataclasses.fields(cfg) if dataclasses.is_dataclass(cfg) else ():
        v = getattr(cfg, f.name)
        if isinstance(v, EmbedderConfig):
            return v
    raise checkpoint.CheckpointError(f"embedder checkpoint config {type(cfg).__name__} holds no EmbedderConfig")


class LocalAgent(Agent):
    def __init__(self, embedder: PairEmbedder, name: str = "local", norm_mean=_DEFAULTS.norm_mean,
                 norm_std=_DEFAULTS.norm_std, off_area_fill=_DEFAULTS.off_area_fill, meta: dict | None = None,
                 symmetric: bool = False):
        if not embedder.cfg.directions:
            raise ValueError(f"the Local agent needs an 8-way embedder (+ the 'not a neighbour' class), "
                             f"this one has {embedder.cfg.n_out} outputs")
        if embedder.cfg.in_channels not in (3, 4):
            raise ValueError(f"embedder has {embedder.cfg.in_channels} input channels; expected 3 (RGB) "
                             f"or 4 (RGB + building mask)")
        self.embedder = embedder.eval()
        self.name = name
        self.meta = meta or {}
        self.mean = torch.tensor(norm_mean, dtype=torch.float32).view(1, 3, 1, 1)
        self.std = torch.tensor(norm_std, dtype=torch.float32).view(1, 3, 1, 1)
        self.off_area_fill = tuple(off_area_fill)
        self.needs_masks = embedder.cfg.in_channels == 4
        self.views = view_index(embedder.cfg.n_out) if symmetric else None

    @classmethod
    def from_checkpoint(cls, path, name: str | None = None, symmetric: bool = False) -> "LocalAgent":
        ck = checkpoint.load(path)
        if ck["kind"] != "embedder":
            raise checkpoint.CheckpointError(f"{path}: a {ck['kind']} checkpoint; the Local agent needs an embedder")
        cfg, meta = ck["config"], ck["meta"]
        net = PairEmbedder(embedder_config(cfg))
        state = ck["state_dict"]
        if any(k.startswith("patch_emb.") for k in state):   # an embedder saved inside a wrapper
            state = {k.removeprefix("patch_emb."): v for k, v in state.items() if k.startswith("patch_emb.")}
        net.load_state_dict(state)
        return cls(net, name or "local", _setting("norm_mean", cfg, meta), _setting("norm_std", cfg, meta),
                   _setting("off_area_fill", cfg, meta), {**meta, "path": str(path)}, symmetric)

    def _prepare(self, rgb: np.ndarray, mask: np.ndarray | None) -> torch.Tensor:
        x = (torch.from_numpy(np.ascontiguousarray(rgb[:3]))[None] - self.mean) / self.std
        if self.needs_masks:
            x = torch.cat([x, torch.from_numpy(np.ascontiguousarray(mask))[None]], 1)
        return x

    @torch.inference_mode()
    def logits(self, obs: Observation) -> torch.Tensor:
        cur, goal = self._prepare(obs.patch, obs.patch_mask), self._prepare(obs.goal, obs.goal_mask)
        if self.views is None:
            _, logits = self.embedder(cur, goal)
        else:
            logits = view_mean_logits(self.embedder, cur, goal, self.views)
        return logits[0, :N_ACTIONS]   # the directions (an embedder's 9th class, "not a neighbour", is no move)

    def probs(self, obs: Observation) -> np.ndarray:
        return torch.softmax(self.logits(obs).double(), -1).numpy()

    def describe(self) -> dict:
        return {"name": self.name, "kind": self.kind, "checkpoint": self.meta}
