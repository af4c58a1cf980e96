"""The Gymnasium environment: one game at a time over a prepared dataset.

Observation: the current patch, the goal patch (each C x P x P float32 in [0, 1]) and the
position (row, col), which may lie off the grid. Actions: Discrete(8) in the thesis's order.
Terminated on reaching the goal; truncated after T moves.
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from model.data.dataset import PreparedDataset
from model.env import ENV_ID, register, symmetry  # noqa: F401  (AiRLoc-v0 is registered on `import model`)
from model.env.patches import BLACK, patch_at
from model.env.render import render_game  # noqa: F401  (its old home: model.env.gym_env.render_game)
from model.env.rewards import check_reward, reward
from model.rules import N_ACTIONS, GameState, Grid, Outcome


class AirLocEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 2}

    def __init__(self, dataset: PreparedDataset | str | Path, split: str = "train", grid: Grid | None = None,
                 max_moves: int = 10, reward: str = "simple", off_area_fill=BLACK, with_mask: bool = False,
                 render_mode: str | None = "rgb_array"):
        self.dataset = dataset if isinstance(dataset, PreparedDataset) else PreparedDataset.open(dataset)
        self.split = split
        self.area_indices = self.dataset.split_indices(split)
        if not self.area_indices:
            raise ValueError(f"dataset {self.dataset.name!r} has no areas in split {split!r}")
        self.grid = grid or self.dataset.grid
        if self.grid.area_px != self.dataset.areas.shape[-1]:
            raise ValueError(f"grid is for {self.grid.area_px} px areas, the dataset's are "
                             f"{self.dataset.areas.shape[-1]} px")
        self.max_moves = max_moves
        self.reward_name = check_reward(reward)
        self.fill = tuple(float(v) for v in off_area_fill)
        self.with_mask = with_mask
        if with_mask and self.dataset.building_class is None:
            raise ValueError(f"dataset {self.dataset.name!r} has no building masks")
        self.render_mode = render_mode

        P, C = self.grid.patch, self.dataset.areas.shape[1]
        patch = spaces.Box(0.0, 1.0, (C, P, P), np.float32)
        far = max(self.grid.rows, self.grid.cols) + max_moves
        obs = {"patch": patch, "goal": patch,
               "position": spaces.Box(-far, far, (2,), np.int64)}
        if with_mask:
            obs["patch_mask"] = spaces.Box(0.0, 1.0, (1, P, P), np.float32)
            obs["goal_mask"] = spaces.Box(0.0, 1.0, (1, P, P), np.float32)
        self.observation_space = spaces.Dict(obs)
        self.action_space = spaces.Discrete(N_ACTIONS)
        self.state: GameState | None = None
        self.area_index = self.area_indices[0]
        self.flip = 0

    # -- helpers -------------------------------------------------------------------------------
    def _area(self):
        return self.dataset.areas[self.area_index]

    def _obs(self) -> dict:
        s = self.state
        o = {"patch": patch_at(self._area(), self.grid, s.position, self.fill, self.flip),
             "goal": patch_at(self._area(), self.grid, s.goal, self.fill, self.flip),
             "position": np.asarray(s.position, np.int64)}
        if self.with_mask:
            m = self.dataset.building_mask(self.area_index)[None]
            o["patch_mask"] = patch_at(m, self.grid, s.position, (0.0,), self.flip)
            o["goal_mask"] = patch_at(m, self.grid, s.goal, (0.0,), self.flip)
        return o

    def _info(self) -> dict:
        s = self.state
        return {"area_id": self.dataset.area_ids[self.area_index], "area_index": self.area_index,
                "start": s.start, "goal": s.goal, "position": s.position, "moves_left": s.moves_left,
                "outcome": s.outcome, "difficulty": s.difficulty, "flip": self.flip}

    # -- Gymnasium API -------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        area = options.pop("area", None)
        if area is None:
            self.area_index = int(self.np_random.choice(self.area_indices))
        else:
            self.area_index = self.dataset.index_of(area) if isinstance(area, str) else int(area)
        start, goal = options.pop("start", None), options.pop("goal", None)
        if (start is None) != (goal is None):
            raise ValueError("give both start and goal, or neither")
        if start is None:
            d = int(options.pop("difficulty", self.np_random.integers(1, self.grid.max_distance + 1)))
            pairs = self.grid.pairs_at_distance(d)
            start, goal = pairs[int(self.np_random.integers(len(pairs)))]
        else:
            options.pop("difficulty", None)
        self.flip = symmetry.check(options.pop("flip", 0), self.grid)
        if options:
            raise ValueError(f"unknown reset options: {sorted(options)}")
        self.state = GameState(self.grid, tuple(start), tuple(goal), self.max_moves)
        return self._obs(), self._info()

    def step(self, action):
        if self.state is None:
            raise RuntimeError("call reset() before step()")
        s = self.state
        s.step(int(action))
        success, failed = s.outcome == Outcome.SUCCESS, s.outcome == Outcome.OUT_OF_MOVES
        r = float(reward(self.reward_name, success, failed, s.difficulty))
        return self._obs(), r, success, failed, self._info()

    def render(self):
        if self.state is None:
            return None
        return render_game(self._area(), self.grid, self.state.path, self.state.goal, self.flip)
