"""AiRLoc (and its ablations) behind the agent interface, loaded from a checkpoint."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from model import checkpoint
from model.agents.base import Agent, GameContext, Observation
from model.nets.policy import AgentConfig, AirLocPolicy


class AirLocAgent(Agent):
    def __init__(self, policy: AirLocPolicy, name: str = "airloc", meta: dict | None = None):
        self.policy = policy.eval()
        self.cfg: AgentConfig = policy.cfg
        self.name = name
        self.meta = meta or {}
        self.off_area_fill = tuple(self.cfg.off_area_fill)
        self.needs_masks = self.cfg.seg == "gt"

    @classmethod
    def from_checkpoint(cls, path, name: str | None = None) -> "AirLocAgent":
        ck = checkpoint.load(path)
        if ck["kind"] != "agent":
            raise checkpoint.CheckpointError(f"{path}: a {ck['kind']} checkpoint, not an agent")
        policy = AirLocPolicy(ck["config"])
        policy.load_state_dict(ck["state_dict"])
        return cls(policy, name or ck["meta"].get("name") or Path(path).stem, ck["meta"])

    def reset(self, ctx: GameContext, rng: np.random.Generator) -> None:
        super().reset(ctx, rng)
        self.state = None
        self._pending = None

    @torch.no_grad()
    def probs(self, obs: Observation) -> np.ndarray:
        t = lambda a: torch.from_numpy(np.ascontiguousarray(a))[None]  # noqa: E731
        masks = (t(obs.patch_mask), t(obs.goal_mask)) if self.needs_masks else (None, None)
        logits, state, _ = self.policy.step(t(obs.patch), t(obs.goal), torch.tensor([obs.position]),
                                            self.state, *masks)
        self._pending = state
        return torch.softmax(logits[0].double(), -1).numpy()

    def commit(self, action: int) -> None:
        self.state = self._pending   # the LSTM memory moves on whatever move was taken

    def describe(self) -> dict:
        return {"name": self.name, "kind": self.kind, "checkpoint": self.meta}
