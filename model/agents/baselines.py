"""Baselines that need no training of their own, and the privileged wrapper.

Privileged agents know two things a real drone would not: where the area's border is and
which cells they have already visited. They never leave the area and avoid revisits
(falling back to revisits when every inside neighbour is visited).
"""

from __future__ import annotations

import numpy as np

from model.agents.base import Agent, GameContext, Observation
from model.rules import N_ACTIONS, Grid, privileged_mask


def masked(p: np.ndarray, allowed: list[bool]) -> np.ndarray:
    q = np.where(allowed, p, 0.0)
    s = q.sum()
    if s <= 0:   # the policy put no mass on any allowed move: uniform over them
        q = np.asarray(allowed, np.float64)
        s = q.sum()
    return q / s


class PrivilegedRandom(Agent):
    """Uniform over the allowed moves; seeded through the rng `play` hands it. Play it
    stochastically (deterministic argmax would always pick the first allowed move)."""

    name = "privileged-random"
    always_stochastic = True

    def probs(self, obs: Observation) -> np.ndarray:
        return masked(np.ones(N_ACTIONS), privileged_mask(self.ctx.grid, obs.position, obs.visited))


class Privileged(Agent):
    """Any walking agent, restricted to the privileged moves."""

    def __init__(self, inner: Agent, name: str | None = None):
        self.inner = inner
        self.name = name or f"privileged-{inner.name}"
        self.off_area_fill = inner.off_area_fill
        self.needs_masks = inner.needs_masks

    def check_grid(self, grid: Grid) -> None:
        self.inner.check_grid(grid)

    def reset(self, ctx: GameContext, rng: np.random.Generator) -> None:
        super().reset(ctx, rng)
        self.inner.reset(ctx, rng)

    def probs(self, obs: Observation) -> np.ndarray:
        return masked(self.inner.probs(obs), privileged_mask(self.ctx.grid, obs.position, obs.visited))

    def commit(self, action: int) -> None:
        self.inner.commit(action)

    def describe(self) -> dict:
        return {**self.inner.describe(), "name": self.name, "privileged": True}
