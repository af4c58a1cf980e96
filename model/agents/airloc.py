"""AiRLoc (and its ablations) behind the agent interface, loaded from a checkpoint.

One move costs one pass of the policy at batch 1 (benchmarks/inference.py). Two things are
computed once per game instead of at every move, with the same operations on the same values
(so the probabilities are the same bit for bit, tested):
- the goal branch's first stage (`AirLocPolicy.goal_features`): the pair embedder fuses its two
  branches only after their first stage, so that stage of the goal patch is a constant of the game;
- the position code of each cell (`encode`), kept per cell.
Moves run under torch.inference_mode.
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
        self._codes: dict[tuple[int, int], torch.Tensor] = {}
        self.to(device)
        self.state = self._pending = None
        self._goal = self._goal_s1 = None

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
        self._goal = self._goal_s1 = None
        return self

    def reset(self, ctx: GameContext, rng: np.random.Generator) -> None:
        super().reset(ctx, rng)
        self.state = None
        self._pending = None
        self._goal = self._goal_s1 = None   # the goal's features, computed at the game's first move

    def _tensor(self, a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(a))[None].to(self.device)

    def _goal_features(self, obs: Observation) -> torch.Tensor:
        """The goal branch's first stage, once per game (again only if the goal patch changes)."""
        goal = (obs.goal, obs.goal_mask if self.needs_masks else None)
        if self._goal is None or not all(a is b or (a is not None and b is not None and np.array_equal(a, b))
                                         for a, b in zip(goal, self._goal)):
            mask = self._tensor(goal[1]) if self.needs_masks else None
            self._goal_s1 = self.policy.goal_features(self._tensor(goal[0]), mask)
            self._goal = tuple(None if a is None else np.array(a, copy=True) for a in goal)
        return self._goal_s1

    def _position_code(self, position) -> torch.Tensor | None:
        if not self.cfg.use_position:
            return None
        key = (int(position[0]), int(position[1]))
        code = self._codes.get(key)
        if code is None:
            if len(self._codes) > 4096:
                self._codes.clear()
            code = self._codes[key] = encode(torch.tensor([key]), self.cfg.position).to(self.device)
        return code

    @torch.inference_mode()
    def probs(self, obs: Observation) -> np.ndarray:
        goal_s1 = self._goal_features(obs)
        cur_mask = self._tensor(obs.patch_mask) if self.needs_masks else None
        position = torch.tensor([obs.position], device=self.device)
        logits, state, _ = self.policy.step_with_goal(self._tensor(obs.patch), goal_s1, position, self.state,
                                                      cur_mask, self._position_code(obs.position))
        self._pending = state
        return torch.softmax(logits[0].double(), -1).cpu().numpy()

    def commit(self, action: int) -> None:
        self.state = self._pending   # the LSTM memory moves on whatever move was taken

    def describe(self) -> dict:
        return {"name": self.name, "kind": self.kind, "checkpoint": self.meta}
