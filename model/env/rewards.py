"""Reward schemes of the thesis, shared by the Gymnasium and batched environments.

simple:   +3 on the move that reaches the goal, -1 on the last move of a failed game.
complex:  +3 + d on success (d = the game's difficulty), -1 on failure.
per_step: -1 for every move, +3 instead on the move that reaches the goal.
"""

from __future__ import annotations

REWARDS = ("simple", "complex", "per_step")


def check_reward(name: str) -> str:
    if name not in REWARDS:
        raise ValueError(f"unknown reward {name!r}: choose one of {', '.join(REWARDS)}")
    return name


def reward(name: str, success: bool, failed: bool, difficulty: int):
    """Works on Python scalars and elementwise on torch tensors alike."""
    if name == "simple":
        return 3.0 * success - 1.0 * failed
    if name == "complex":
        return (3.0 + difficulty) * success - 1.0 * failed
    if name == "per_step":
        return 3.0 * success - 1.0 * (1 - success)
    raise ValueError(f"unknown reward {name!r}")
