"""The symmetries in one place (model/env/symmetry.py): the 8 codes form the dihedral group of
the square; cells, pixels, moves and patches agree with transforming the whole area; every user
(patch_at, BatchedEnv, the training crops and labels, the embedding cache) goes through it."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from model.env import symmetry as S
from model.env.batched import BatchedEnv, patch_bank
from model.env.patches import flip_action, patch_at, unflip_cell
from model.rules import ACTIONS, Grid


def test_the_codes_are_the_eight_symmetries_of_the_square():
    x = np.arange(36).reshape(6, 6)
    views = [S.transform(x, s) for s in range(8)]
    rots = [np.rot90(x, k) for k in range(4)]
    want = rots + [np.rot90(x.T, k) for k in range(4)]
    assert all(any(np.array_equal(v, w) for v in views) for w in want)     # all 8, each once
    assert np.array_equal(views[5], np.rot90(x, -1)) and np.array_equal(views[6], np.rot90(x, 1))
    assert np.array_equal(views[3], np.rot90(x, 2)) and np.array_equal(views[4], x.T)
    for s in range(8):
        assert np.array_equal(S.transform(views[s], S.inverse(s)), x)
        assert torch.equal(S.transform(torch.as_tensor(x), s), torch.as_tensor(views[s].copy()))
    with pytest.raises(ValueError, match="unknown symmetry code 8"):
        S.transform(x, 8)


@pytest.mark.parametrize("s", range(8))
def test_cells_pixels_and_moves_follow_the_transformed_area(s):
    g = Grid()
    x = np.arange(g.rows * g.cols).reshape(g.rows, g.cols)
    v = S.transform(x, s)
    for r, c in g.cells():
        assert v[r, c] == x[S.to_area_cell(g, (r, c), s)]
        assert S.to_view_cell(g, S.to_area_cell(g, (r, c), s), s) == (r, c)
    for a in range(8):                     # a view move between view cells is the area move between their sources
        (r0, c0), (dr, dc) = (2, 2), ACTIONS[a]
        s0, s1 = S.to_area_cell(g, (r0, c0), s), S.to_area_cell(g, (r0 + dr, c0 + dc), s)
        assert ACTIONS[S.action_to_area(a, s)] == (s1[0] - s0[0], s1[1] - s0[1])
        assert S.action_to_view(S.action_to_area(a, s), s) == a
    # tensors of per-episode codes give the same cells
    r, c = torch.tensor([r for r, _ in g.cells()]), torch.tensor([c for _, c in g.cells()])
    tr, tc = S.to_source(r, c, torch.full_like(r, s), g.rows, g.cols)
    assert list(zip(tr.tolist(), tc.tolist())) == [S.to_area_cell(g, cell, s) for cell in g.cells()]


def test_the_old_helpers_are_the_flips():
    g = Grid()
    for f, cell, a in itertools.product(range(4), g.cells(), range(8)):
        r, c = cell
        assert unflip_cell(g, cell, f) == (g.rows - 1 - r if f & 2 else r, g.cols - 1 - c if f & 1 else c)
        dr, dc = ACTIONS[a]
        assert ACTIONS[flip_action(a, f)] == (-dr if f & 2 else dr, -dc if f & 1 else dc)


@pytest.mark.parametrize("s", range(8))
def test_patch_at_is_the_patch_of_the_transformed_area(s):
    g = Grid()
    area = np.random.default_rng(s).random((3, 256, 256), dtype=np.float32)
    view = np.ascontiguousarray(S.transform(area, s))
    for cell in g.cells():
        np.testing.assert_array_equal(patch_at(area, g, cell, flip=s), patch_at(view, g, cell))


def test_a_transposing_code_needs_a_square_grid():
    g = Grid(3, 4, 48, 4, 256)
    assert S.to_area_cell(g, (0, 0), 3) == (2, 3)
    with pytest.raises(ValueError, match="3x4 grid does not allow"):
        S.to_area_cell(g, (0, 0), 5)


def test_batched_env_shows_every_code_as_patch_at_does():
    g = Grid()
    rng = np.random.default_rng(0)
    areas = rng.random((2, 3, 256, 256), dtype=np.float32)
    B = 64
    area, flip = rng.integers(2, size=B), rng.integers(8, size=B)
    cells = [g.cells()[i] for i in rng.integers(g.n_cells, size=B)]
    env = BatchedEnv(patch_bank(areas, g), g)
    goal = [(r, (c + 1) % g.cols) for r, c in cells]
    env.reset(torch.as_tensor(area), torch.tensor(cells), torch.tensor(goal), torch.as_tensor(flip))
    got = env.patches().numpy()
    for b in range(B):
        np.testing.assert_array_equal(got[b], patch_at(areas[area[b]], g, cells[b], flip=int(flip[b])))
    with pytest.raises(ValueError, match="flip codes are 0..7"):
        env.reset(torch.as_tensor(area), torch.tensor(cells), torch.tensor(goal), torch.full((B,), 8))


def test_training_crops_and_labels_and_the_cache_use_the_same_codes():
    from model.train.cache import flip_patches
    from model.train.data import crop, flip_offsets

    gen = torch.Generator().manual_seed(0)
    images = torch.rand(3, 3, 64, 64, generator=gen)
    n = 40
    which, top, left = torch.randint(3, (n,), generator=gen), torch.randint(40, (n,), generator=gen), \
        torch.randint(40, (n,), generator=gen)
    flip = torch.randint(8, (n,), generator=gen)
    plain, flipped = crop(images, which, top, left, 20), crop(images, which, top, left, 20, flip)
    for i in range(n):
        assert torch.equal(flipped[i], S.transform(plain[i], int(flip[i])))
        assert torch.equal(flip_patches(plain[i], int(flip[i])), flipped[i])
    offsets = [(-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1)]
    t = flip_offsets(offsets)
    for f, k in itertools.product(range(4), range(8)):
        assert offsets[t[f, k]] == S.delta_to_view(offsets[k], f)


def test_rotations_name_their_codes():
    x = np.random.default_rng(0).random((2, 6, 6))
    codes = {S.from_rotation(k, m) for k in range(4) for m in (False, True)}
    assert codes == set(range(8))
    for k, m in itertools.product(range(5), (False, True)):
        want = np.rot90(x[..., ::-1] if m else x, k, axes=(-2, -1))
        assert np.array_equal(S.transform(x, S.from_rotation(k, m)), want)
    assert (S.from_rotation(0), S.from_rotation(1), S.from_rotation(2), S.from_rotation(3)) == (0, 6, 3, 5)
