"""What an actor sees at a cell: the patch of an on-grid cell, or the fill patch off the area.

Flip augmentation mirrors the grid of patches: cells are mirrored and each patch is flipped.
Flip codes: bit 0 mirrors left-right, bit 1 mirrors top-bottom (0..3).
"""

from __future__ import annotations

import numpy as np

from model.env.grid import Cell, Grid

BLACK = (0.0, 0.0, 0.0)


def unflip_cell(grid: Grid, cell: Cell, flip: int) -> Cell:
    r, c = cell
    if flip & 2:
        r = grid.rows - 1 - r
    if flip & 1:
        c = grid.cols - 1 - c
    return r, c


def flip_action(action: int, flip: int) -> int:
    """The action in the unflipped grid that matches `action` in the flipped one."""
    from model.env.grid import ACTIONS

    dr, dc = ACTIONS[action]
    if flip & 2:
        dr = -dr
    if flip & 1:
        dc = -dc
    return ACTIONS.index((dr, dc))


def patch_at(area: np.ndarray, grid: Grid, cell: Cell, fill=BLACK, flip: int = 0) -> np.ndarray:
    """C x P x P float32 patch of `area` (C x A x A) at `cell`; off-grid cells show `fill`.

    `fill` is one value per channel (for masks, pass a single value such as (0.0,)).
    """
    C = area.shape[0]
    if not grid.inside(cell):
        return np.broadcast_to(np.asarray(fill, np.float32).reshape(-1, 1, 1)[:C], (C, grid.patch, grid.patch)).astype(np.float32)
    top, left, h, w = grid.box(unflip_cell(grid, cell, flip))
    p = np.asarray(area[:, top:top + h, left:left + w], dtype=np.float32)
    if flip & 1:
        p = p[:, :, ::-1]
    if flip & 2:
        p = p[:, ::-1, :]
    return np.ascontiguousarray(p)
