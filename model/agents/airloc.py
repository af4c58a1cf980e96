"""AiRLoc (and its ablations) behind the agent interface, loaded from a checkpoint.

One move costs one pass of the policy at batch 1 (benchmarks/inference.py). Two things are
computed once per game instead of at every move, with the same operations on the same values
(so the probabilities are the same bit for bit, tested):
- the goal branch's first stage (`AirLocPolicy.goal_features`): the pair embedder fuses its two
  branches only after their first stage, so that stage of the goal patch is a constant of the game
  (computed at the first move after `reset`, like the LSTM memory it is per game);
- the position code of each cell (`encode`), kept per cell.
The rest of a move is `AirLocPolicy.step_with_goal` (the embedder's layers as plain functions, the
2x2 max-pool as a branch-free maximum), under torch.inference_mode.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from model import checkpoint
from model.agents.base import Agent, GameContext, Observation
from model.device import resolve as resolve_device
from model.nets.policy import AgentConfig, AirLocPolicy
from model.nets.position import encode


class AirLocAgent(Agent):
    def __init__(self, policy: AirLocPolicy, name: str = "airloc", meta: dict | None = None,
                 device: str | torch.device = "cpu"):
        self.policy = policy.eval()
        self.cfg: AgentConfig = policy.cfg
        self.name = name
        self.meta = meta or {}
        self.off_area_fill = tuple(self.cfg.off_area_fill)
        self.needs_masks = self.cfg.seg == "gt"
        self._codes: dict[tuple[int, int], tuple[torch.Tensor, torch.Tensor | None]] = {}
        self.to(device)

    @classmethod
    def from_checkpoint(cls, path, name: str | None = None, device: str | torch.device = "cpu") -> "AirLocAgent":
        ck = checkpoint.load(path)
        if ck["kind"] != "agent":
            raise checkpoint.CheckpointError(f"{path}: a {ck['kind']} checkpoint, not an agent")
        policy = AirLocPolicy(ck["config"])
        policy.load_state_dict(ck["state_dict"])
        return cls(policy, name or ck["meta"].get("name") or Path(path).stem, ck["meta"], device)

    def to(self, device: str | torch.device) -> "AirLocAgent":
        """Play on `device` ("auto", "cpu", "cuda"; model/device.py)."""
        self.device = resolve_device(device)
        self.policy.to(self.device)
        self._codes.clear()
        self.state = self._pending = self._goal_s1 = None   # a game goes on where it started
        return self

    def reset(self, ctx: GameContext, rng: np.random.Generator) -> None:
        super().reset(ctx, rng)
        self.state = None
        self._pending = None
        self._goal_s1 = None   # the goal's features, computed at the game's first move

    def _tensor(self, a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(a))[None].to(self.device)

    def _goal_features(self, obs: Observation) -> torch.Tensor:
        """The goal branch's first stage: once per game (the goal does not change within one)."""
        if self._goal_s1 is None:
            mask = self._tensor(obs.goal_mask) if self.needs_masks else None
            self._goal_s1 = self.policy.goal_features(self._tensor(obs.goal), mask)
        return self._goal_s1

    def _position(self, position) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The cell as a [1, 2] tensor and its position code, kept per cell."""
        key = (int(position[0]), int(position[1]))
        got = self._codes.get(key)
        if got is None:
            if len(self._codes) > 4096:
                self._codes.clear()
            cell = torch.tensor([key])
            code = encode(cell, self.cfg.position).to(self.device) if self.cfg.use_position else None
            got = self._codes[key] = (cell.to(self.device), code)
        return got

    @torch.inference_mode()
    def probs(self, obs: Observation) -> np.ndarray:
        goal_s1 = self._goal_features(obs)
        cur_mask = self._tensor(obs.patch_mask) if self.needs_masks else None
        cell, code = self._position(obs.position)
        logits, state, _ = self.policy.step_with_goal(self._tensor(obs.patch), goal_s1, cell, self.state,
                                                      cur_mask, code)
        self._pending = state
        return torch.softmax(logits[0].double(), -1).cpu().numpy()

    def commit(self, action: int) -> None:
        self.state = self._pending   # the LSTM memory moves on whatever move was taken

    def describe(self) -> dict:
        return {"name": self.name, "kind": self.kind, "checkpoint": self.meta}
