"""The agent interface, shared by evaluation, inspection and the web study's model server.

An agent plays a game move by move: `reset` with the game, then repeatedly `probs` (the
distribution over the 8 moves at the current state) and `commit` (the move actually taken,
which advances the agent's memory). A jump agent (the Global baseline) instead names the
cell it believes is the goal, in one move.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np

from model.rules import Cell, Grid


@dataclass
class GameContext:
    """Everything an agent may use about a game. `visited` only matters to privileged agents."""

    area: np.ndarray                 # C x A x A float32 in [0, 1]
    grid: Grid
    start: Cell
    goal: Cell
    max_moves: int = 10
    building_mask: np.ndarray | None = None   # A x A 0/1 float32, when the dataset has masks
    off_area_fill: tuple[float, ...] | None = None   # None: the agent's own setting


@dataclass
class Observation:
    patch: np.ndarray                # C x P x P
    goal: np.ndarray                 # C x P x P
    position: Cell
    visited: frozenset[Cell] = field(default_factory=frozenset)
    patch_mask: np.ndarray | None = None   # 1 x P x P
    goal_mask: np.ndarray | None = None
    t: int = 0


class Agent(ABC):
    name: str = "agent"
    kind: str = "walk"               # "walk": 8-way moves; "jump": one move to a predicted cell
    off_area_fill: tuple[float, ...] = (0.0, 0.0, 0.0)
    needs_masks: bool = False

    def check_grid(self, grid: Grid) -> None:
        """Raise ValueError where this agent cannot play games on `grid` (every agent can,
        unless it says otherwise); a study calls it at start, `reset` at every game."""

    def reset(self, ctx: GameContext, rng: np.random.Generator) -> None:
        self.check_grid(ctx.grid)
        self.ctx, self.rng = ctx, rng

    @abstractmethod
    def probs(self, obs: Observation) -> np.ndarray:
        """float64 [8] summing to 1: the distribution over moves at this state."""

    def commit(self, action: int) -> None:
        """The move taken at the state last given to `probs`."""

    def jump(self, obs: Observation) -> Cell:
        raise NotImplementedError(f"{self.name} is not a jump agent")

    def describe(self) -> dict:
        return {"name": self.name, "kind": self.kind}
