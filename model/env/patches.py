"""What an actor sees at a cell: the patch of an on-grid cell, or the fill patch off the area.

Flip augmentation shows the area under a symmetry (model/env/symmetry.py): cells are mapped and
each patch is transformed. Flip codes: bit 0 mirrors left-right, bit 1 mirrors top-bottom (0..3);
codes 4..7 (transposing) need a square grid.
"""

from __future__ import annotations

import numpy as np

from model.env import symmetry
from model.rules import Cell, Grid

BLACK = (0.0, 0.0, 0.0)


def unflip_cell(grid: Grid, cell: Cell, flip: int) -> Cell:
    """The area's cell that the view cell `cell` shows under flip code `flip`."""
    return symmetry.to_area_cell(grid, cell, flip)


def flip_action(action: int, flip: int) -> int:
    """The action in the unflipped grid that matches `action` in the flipped one."""
    return symmetry.action_to_area(action, flip)


def patch_at(area: np.ndarray, grid: Grid, cell: Cell, fill=BLACK, flip: int = 0) -> np.ndarray:
    """C x P x P float32 patch of `area` (C x A x A) at `cell`; off-grid cells show `fill`.

    `fill` is one value per channel (for masks, pass a single value such as (0.0,)).
    """
    C = area.shape[0]
    if not grid.inside(cell):
        return np.broadcast_to(np.asarray(fill, np.float32).reshape(-1, 1, 1)[:C], (C, grid.patch, grid.patch)).astype(np.float32)
    top, left, h, w = grid.box(unflip_cell(grid, cell, flip))
    p = np.asarray(area[:, top:top + h, left:left + w], dtype=np.float32)
    return np.ascontiguousarray(symmetry.transform(p, flip))
