"""Reward schemes of the thesis, shared by the Gymnasium and batched environments.

simple:   +3 on the move that reaches the goal, -1 on the last move of a failed game.
complex:  +3 + d on success (d = the game's difficulty), -1 on failure.
per_step: -1 for every move, +3 instead on the move that reaches the goal.
per_step_goal: -1 for every move, and +3 on top of it on the move that reaches the goal (+2 net):
          what the authors' released code does (its config: RL_reward_step = -1, RL_reward_goal = 3,
          RL_reward_failed = 0; the goal bonus is added to the step reward).
"""

from __future__ import annotations

REWARDS = ("simple", "complex", "per_step", "per_step_goal")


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
    if name == "per_step_goal":
        return 3.0 * success - 1.0
    raise ValueError(f"unknown reward {name!r}")
