"""The batched training environment: many games stepped at once on tensors.

It follows the same rules as the Gymnasium environment (tested to give identical trajectories
for identical actions). Patches are gathered from a bank of every area's on-grid patches plus
one fill patch, so a step is index arithmetic; the pixels are only gathered when asked for.
Every tensor lives on the bank's device (`bank.to("cuda")` runs the games there); the games
given to `reset` may come from anywhere and are moved to it.
"""

from __future__ import annotations

import functools

import numpy as np
import torch

from model.env import symmetry
from model.env.patches import BLACK
from model.env.rewards import check_reward, reward
from model.rules import ACTIONS, Grid, Outcome


def _one_thread(fn):
    """Run on one torch thread: these are small, memory-bound ops, and on a busy machine two
    OpenMP threads waiting for each other make them 10-100x slower (see
    benchmarks/env_throughput.py). Switching costs well under a microsecond; the caller's
    thread count is restored."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        n = torch.get_num_threads()
        if n == 1:
            return fn(*args, **kwargs)
        torch.set_num_threads(1)
        try:
            return fn(*args, **kwargs)
        finally:
            torch.set_num_threads(n)
    return wrapper


def patch_bank(areas, grid: Grid, fill=BLACK) -> torch.Tensor:
    """[N, n_cells + 1, C, P, P]: each area's patches in row-major cell order, then the fill."""
    a = areas if isinstance(areas, torch.Tensor) else np.asarray(areas)   # memmaps stay on disk
    N, C = a.shape[:2]
    P = grid.patch
    bank = torch.empty(N, grid.n_cells + 1, C, P, P)
    for i, cell in enumerate(grid.cells()):
        top, left, h, w = grid.box(cell)
        crop = a[:, :, top:top + h, left:left + w]
        bank[:, i] = crop if isinstance(crop, torch.Tensor) else torch.from_numpy(np.array(crop, np.float32))
    bank[:, -1] = torch.as_tensor(fill, dtype=torch.float32).reshape(-1, 1, 1)[:C]
    return bank


class BatchedEnv:
    """Episodes b = 0..B-1 over areas `area[b]`; call reset() with the games, then step()."""

    def __init__(self, bank: torch.Tensor, grid: Grid, max_moves: int = 10, reward: str = "simple",
                 mask_bank: torch.Tensor | None = None):
        self.bank, self.grid, self.max_moves = bank.contiguous(), grid, max_moves
        self.mask_bank = None if mask_bank is None else mask_bank.contiguous()
        self.reward_name = check_reward(reward)
        self.device = self.bank.device
        if self.mask_bank is not None and self.mask_bank.device != self.device:
            raise ValueError(f"the mask bank is on {self.mask_bank.device}, the patch bank on {self.device}")
        self.moves = torch.tensor(ACTIONS, dtype=torch.long, device=self.device)

    @_one_thread
    def reset(self, area: torch.Tensor, start: torch.Tensor, goal: torch.Tensor,
              flip: torch.Tensor | None = None) -> None:
        dev = self.device
        self.area = area.long().to(dev)
        self.pos = start.long().to(dev).clone()
        self.start = start.long().to(dev).clone()
        self.goal = goal.long().to(dev).clone()
        B = len(area)
        self.flip = torch.zeros(B, dtype=torch.long, device=dev) if flip is None else flip.long().to(dev)
        if len(self.flip) and not bool(((self.flip >= 0) & (self.flip < symmetry.N_SYMMETRIES)).all()):
            raise ValueError(f"flip codes are 0..{symmetry.N_SYMMETRIES - 1}, got {sorted(set(self.flip.tolist()))}")
        self.t = torch.zeros(B, dtype=torch.long, device=dev)
        self.done = torch.zeros(B, dtype=torch.bool, device=dev)
        self.success = torch.zeros(B, dtype=torch.bool, device=dev)
        self.difficulty = (self.start - self.goal).abs().max(1).values
        self._flip_groups = None   # episodes by flip code, found on the first gather

    @_one_thread
    def step(self, action: torch.Tensor):
        """Apply one move to every unfinished game. Returns (reward, terminated, truncated, active):
        `active` says which games moved; finished games stay as they are and get reward 0."""
        active = ~self.done
        delta = self.moves[action.long()] * active[:, None]
        self.pos = self.pos + delta
        self.t = self.t + active.long()
        reached = active & (self.pos == self.goal).all(1)
        out = active & ~reached & (self.t >= self.max_moves)
        r = reward(self.reward_name, reached.float(), out.float(), self.difficulty.float()) * active.float()
        self.success |= reached
        self.done |= reached | out
        return r, reached, out, active

    def outcomes(self) -> list[Outcome]:
        """Each game's outcome under the rules (model/rules.py): what GameState would say."""
        out_of_moves = self.done & ~self.success
        return [Outcome.SUCCESS if s else Outcome.OUT_OF_MOVES if o else Outcome.PLAYING
                for s, o in zip(self.success.tolist(), out_of_moves.tolist())]

    # -- observations --------------------------------------------------------------------------
    def cell_index(self, cell: torch.Tensor) -> torch.Tensor:
        """Bank index of each (flipped-grid) cell: its unflipped row-major index, or the fill."""
        g = self.grid
        r, c = cell[:, 0], cell[:, 1]
        inside = (r >= 0) & (r < g.rows) & (c >= 0) & (c < g.cols)
        r, c = symmetry.to_source(r, c, self.flip, g.rows, g.cols)
        return torch.where(inside, r * g.cols + c, torch.full_like(r, g.n_cells))

    def current_index(self) -> torch.Tensor:
        """Bank index of each game's current cell (the fill patch's when it is off the area)."""
        return self.cell_index(self.pos)

    def goal_index(self) -> torch.Tensor:
        """Bank index of each game's goal cell."""
        return self.cell_index(self.goal)

    def _gather(self, bank: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        # index_select on the rows of a flat view copies whole patches (advanced indexing on the
        # 5-D bank is an order of magnitude slower); each flip code's episodes are gathered and
        # transformed in one pass.
        N, K = bank.shape[:2]
        flat = bank.reshape(N * K, -1)
        rows = self.area * K + idx
        if self._flip_groups is None:
            groups = [(torch.nonzero(self.flip == f).squeeze(1), f) for f in range(symmetry.N_SYMMETRIES)]
            self._flip_groups = [(sel, f) for sel, f in groups if len(sel)]
        if len(self._flip_groups) == 1 and self._flip_groups[0][1] == 0:
            return torch.index_select(flat, 0, rows).view(-1, *bank.shape[2:])
        out = torch.empty(len(rows), *bank.shape[2:], dtype=bank.dtype, device=bank.device)
        for sel, f in self._flip_groups:
            p = torch.index_select(flat, 0, rows[sel]).view(-1, *bank.shape[2:])
            out.index_copy_(0, sel, symmetry.transform(p, f) if f else p)
        return out

    @_one_thread
    def patches(self) -> torch.Tensor:
        return self._gather(self.bank, self.current_index())

    @_one_thread
    def goal_patches(self) -> torch.Tensor:
        return self._gather(self.bank, self.goal_index())

    @_one_thread
    def mask_patches(self) -> tuple[torch.Tensor, torch.Tensor]:
        if self.mask_bank is None:
            raise ValueError("this environment was built without building masks")
        return (self._gather(self.mask_bank, self.current_index()),
                self._gather(self.mask_bank, self.goal_index()))
