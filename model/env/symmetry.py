"""The 8 symmetries of the square (the dihedral group D4), in one place: how a transformed area
looks, where its cells, pixels and moves go.

A symmetry code s in 0..7 names a view of an area: bit 2 transposes (rows <-> cols, applied
first), bit 0 then mirrors left-right, bit 1 top-bottom. Codes 0..3 are the flips that training
augments with (`N_FLIPS`), and the only ones a non-square grid allows; 4..7 add the rotations
(5: a quarter turn clockwise, 3: a half turn, 6: a quarter turn anticlockwise) and the two
diagonal mirrors.

The game under a symmetry is played in view coordinates: the actor stands at view cells and
makes view moves; the patch it sees at view cell v is the area's patch at `to_area_cell(v)`,
itself transformed (`transform`). Everything here works on Python ints, NumPy arrays and torch
tensors alike (codes may be a tensor of per-episode codes where noted).
"""

from __future__ import annotations

import numpy as np

from model.rules import ACTIONS, Cell, Grid

N_FLIPS = 4          # codes 0..3: the flips (no transpose)
N_SYMMETRIES = 8

_LR, _TB, _T = 1, 2, 4


def check(s: int, grid: Grid | None = None) -> int:
    s = int(s)
    if not 0 <= s < N_SYMMETRIES:
        raise ValueError(f"unknown symmetry code {s}: codes are 0..{N_SYMMETRIES - 1}")
    if s & _T and grid is not None and grid.rows != grid.cols:
        raise ValueError(f"symmetry {s} transposes, which a {grid.rows}x{grid.cols} grid does not allow")
    return s


def inverse(s: int) -> int:
    """The code that undoes s (flips are their own inverses; the quarter turns swap)."""
    s = check(s)
    if s & _T and (s & _LR) != (s & _TB) >> 1:
        return s ^ (_LR | _TB)
    return s


def transform(x, s: int):
    """The view under s of an image `x` (NumPy array or torch tensor, [..., H, W]): an area,
    a patch, a batch of patches. Returns a view where NumPy allows (no copy)."""
    s = check(s)
    if s & _T:
        x = np.swapaxes(x, -1, -2) if isinstance(x, np.ndarray) else x.transpose(-1, -2)
    if s & _LR:
        x = x[..., ::-1] if isinstance(x, np.ndarray) else x.flip(-1)
    if s & _TB:
        x = x[..., ::-1, :] if isinstance(x, np.ndarray) else x.flip(-2)
    return x


def from_rotation(quarter_turns: int, mirror: bool = False) -> int:
    """The code of "mirror left-right (if `mirror`), then turn `quarter_turns` times
    anticlockwise" (np.rot90's sense): transform(x, from_rotation(k, m)) == np.rot90(x', k)."""
    return _ROTATIONS[(int(quarter_turns) % 4, bool(mirror))]


def _select(bit, a, b):
    """`a` where `bit` is set, else `b`: for a Python/NumPy condition or a torch bool tensor."""
    if isinstance(bit, (bool, np.bool_)):
        return a if bit else b
    if isinstance(bit, np.ndarray):
        return np.where(bit, a, b)
    import torch

    return torch.where(bit, a, b)


def to_source(r, c, s, n_rows: int, n_cols: int):
    """Where view position (r, c) of an n_rows x n_cols array lies in the untransformed array.
    r, c: ints or same-shaped arrays/tensors; s: an int or a tensor of codes (broadcast with r).
    For a transposing code the view's shape is the array's transposed (square arrays only)."""
    if isinstance(s, (int, np.integer)):
        s = check(s)
        if s & _TB:
            r = n_rows - 1 - r if not s & _T else n_cols - 1 - r
        if s & _LR:
            c = n_cols - 1 - c if not s & _T else n_rows - 1 - c
        return (c, r) if s & _T else (r, c)
    t = (s & _T) > 0
    transposes = bool(t.any())
    if transposes and n_rows != n_cols:
        raise ValueError(f"transposing symmetries need a square array, not {n_rows}x{n_cols}")
    r = _select((s & _TB) > 0, n_rows - 1 - r, r)
    c = _select((s & _LR) > 0, n_cols - 1 - c, c)
    return (_select(t, c, r), _select(t, r, c)) if transposes else (r, c)


def to_area_cell(grid: Grid, cell: Cell, s: int) -> Cell:
    """The area's cell that view cell `cell` shows under s (off-grid cells map the same way)."""
    check(s, grid)
    return to_source(cell[0], cell[1], s, grid.rows, grid.cols)


def to_view_cell(grid: Grid, cell: Cell, s: int) -> Cell:
    """Where the area's cell `cell` appears in the view under s."""
    return to_area_cell(grid, cell, inverse(s))


def delta_to_area(delta: tuple[int, int], s: int) -> tuple[int, int]:
    """A displacement (a move, a start-to-goal offset) in the view, in the area's coordinates."""
    s = check(s)
    dr, dc = delta
    if s & _TB:
        dr = -dr
    if s & _LR:
        dc = -dc
    return (dc, dr) if s & _T else (dr, dc)


def delta_to_view(delta: tuple[int, int], s: int) -> tuple[int, int]:
    """A displacement in the area's coordinates, as the view under s shows it."""
    return delta_to_area(delta, inverse(s))


def action_to_area(action: int, s: int) -> int:
    """The move in the area that view move `action` makes under s."""
    return ACTIONS.index(delta_to_area(ACTIONS[int(action)], s))


def action_to_view(action: int, s: int) -> int:
    """How the area's move `action` shows in the view under s."""
    return ACTIONS.index(delta_to_view(ACTIONS[int(action)], s))


def _rotation_table() -> dict[tuple[int, bool], int]:
    x = np.arange(9).reshape(3, 3)
    views = [transform(x, s) for s in range(N_SYMMETRIES)]
    return {(k, m): next(s for s, v in enumerate(views) if np.array_equal(v, np.rot90(x[:, ::-1] if m else x, k)))
            for k in range(4) for m in (False, True)}


_ROTATIONS = _rotation_table()
