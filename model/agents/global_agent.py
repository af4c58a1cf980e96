"""The Global baseline: one jump to where a relative-offset classifier says the goal is.

It sees the start patch and the goal patch once, scores every offset between two cells of the
grid (80 for 5x5; model/train/global_offsets.py trains it), and jumps to the best-scoring
offset. Which offsets it may choose from is its checkpoint's `jumps` setting: "inside" (the
product's default) only those that land inside the grid from its start cell (it knows the grid,
as every agent knows its own position); "all" (the text's Global, `airloc train global --jumps
all` or `--preset thesis`) every one of the 80, so from most cells most jumps leave the area and
fail. One move: success if that cell is the goal.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from model.agents.base import Agent, Observation
from model.rules import Cell, Grid
from model.nets.embedder import EmbedderModelConfig, PairEmbedder, load_pair_network, relative_offsets


class GlobalAgent(Agent):
    kind = "jump"

    def __init__(self, net: PairEmbedder, cfg: EmbedderModelConfig, name: str = "global", meta: dict | None = None):
        self.net, self.cfg, self.name = net.eval(), cfg, name
        self.meta = meta or {}
        self.offsets = relative_offsets(cfg.grid_rows, cfg.grid_cols)
        if cfg.net.n_out != len(self.offsets):
            raise ValueError(f"a Global classifier for a {cfg.grid_rows}x{cfg.grid_cols} grid has "
                             f"{len(self.offsets)} outputs, this one {cfg.net.n_out}")
        self.off_area_fill = tuple(cfg.off_area_fill)
        self.needs_masks = cfg.seg == "gt"
        self.jumps = cfg.jumps

    @classmethod
    def from_checkpoint(cls, path, name: str | None = None) -> "GlobalAgent":
        net, cfg, meta = load_pair_network(path, "global")
        return cls(net, cfg, name or meta.get("name") or Path(path).stem, meta)

    def check_grid(self, grid: Grid) -> None:
        """Refuse a game on another grid: the classifier's classes are the offsets of its own grid
        (80 for 5x5), so on a larger grid it could not name the farther offsets, and its "inside"
        mask would be the wrong grid's; it would play, silently wrong."""
        if (grid.rows, grid.cols) != (self.cfg.grid_rows, self.cfg.grid_cols):
            raise ValueError(f"{self.name}: a Global classifier for a {self.cfg.grid_rows}x{self.cfg.grid_cols} grid "
                             f"({len(self.offsets)} offsets) cannot play a {grid.rows}x{grid.cols} grid; "
                             f"train one on a dataset with that grid (airloc train global DATASET)")

    @torch.no_grad()
    def offset_probs(self, obs: Observation) -> np.ndarray:
        """float64 [n offsets]: the distribution over the offsets it may jump to (with jumps
        "inside", those that land inside the grid; with "all", every offset)."""
        t = lambda a: torch.from_numpy(np.ascontiguousarray(a))[None]  # noqa: E731
        cm = t(obs.patch_mask) if self.needs_masks else None
        gm = t(obs.goal_mask) if self.needs_masks else None
        _, logits = self.net(self.cfg.prepare(t(obs.patch), cm), self.cfg.prepare(t(obs.goal), gm))
        scores = logits[0].double()
        if self.jumps == "inside":
            r, c = obs.position
            inside = torch.tensor([0 <= r + dr < self.cfg.grid_rows and 0 <= c + dc < self.cfg.grid_cols
                                   for dr, dc in self.offsets])
            scores = scores.masked_fill(~inside, float("-inf"))
        return torch.softmax(scores, -1).numpy()

    def jump(self, obs: Observation) -> Cell:
        dr, dc = self.offsets[int(np.argmax(self.offset_probs(obs)))]
        return obs.position[0] + dr, obs.position[1] + dc

    def probs(self, obs: Observation) -> np.ndarray:
        raise NotImplementedError(f"{self.name} is a jump agent: it makes one move with jump(), "
                                  f"it has no distribution over the 8 moves")

    def describe(self) -> dict:
        return {"name": self.name, "kind": self.kind, "jumps": self.jumps, "checkpoint": self.meta}
