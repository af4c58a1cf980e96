"""Search-area geometry: the 260 -> 256 centre crop, patches clear of the trimmed border, gaps
where they should be, off-area fill."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from model.data.areas import AreaParams, to_area, to_area_mask
from model.env.batched import patch_bank
from model.env.grid import Grid
from model.env.patches import patch_at

GRIDS = [Grid(), Grid(7, 7, 32, 4), Grid(4, 4, 60, 4), Grid(3, 3, 80, 8), Grid(5, 5, 40, 8)]


def _source(seed=0, size=500):
    return np.random.default_rng(seed).integers(0, 256, (size, size, 3), dtype=np.uint8)


def _explicit_260(src: np.ndarray) -> np.ndarray:
    t = torch.from_numpy(src.copy()).permute(2, 0, 1).float().div(255)[None]
    return F.interpolate(t, size=(260, 260), mode="bilinear", align_corners=False, antialias=True)[0].numpy()


def test_area_is_the_centre_of_an_explicit_260_resize():
    src = _source()
    area = to_area(src, AreaParams())
    assert area.shape == (3, 256, 256) and area.dtype == np.float32
    np.testing.assert_array_equal(area, _explicit_260(src)[:, 2:258, 2:258])


@pytest.mark.parametrize("grid", GRIDS, ids=lambda g: f"{g.rows}x{g.cols}p{g.patch}g{g.gap}")
def test_no_patch_touches_the_trimmed_border(grid):
    src = _source(1)
    big = _explicit_260(src)
    area = to_area(src, AreaParams())
    for cell in grid.cells():
        top, left, h, w = grid.box(cell)
        # in the 260 px resize the patch lies inside [2, 258): clear of the trimmed 2 px
        assert 2 <= top + 2 and top + 2 + h <= 258 and 2 <= left + 2 and left + 2 + w <= 258
        np.testing.assert_array_equal(patch_at(area, grid, cell), big[:, top + 2:top + 2 + h, left + 2:left + 2 + w])


@pytest.mark.parametrize("grid", GRIDS, ids=lambda g: f"{g.rows}x{g.cols}p{g.patch}g{g.gap}")
def test_gaps_and_margins_never_show(grid):
    # paint every pixel that belongs to a patch 0 and everything else (gaps, margins) 1
    area = np.ones((3, 256, 256), np.float32)
    for cell in grid.cells():
        top, left, h, w = grid.box(cell)
        area[:, top:top + h, left:left + w] = 0
    assert area[0].sum() == 256 * 256 - grid.n_cells * grid.patch ** 2
    bank = patch_bank(area[None], grid)
    assert float(bank[0, :-1].max()) == 0.0          # no patch shows a gap pixel
    # the gap between two neighbouring patches is exactly `gap` px wide
    (t0, l0, _, _), (t1, l1, _, _) = grid.box((0, 0)), grid.box((0, 1))
    assert l1 - (l0 + grid.patch) == grid.gap and t1 == t0
    if grid.gap:
        assert area[0, t0, l0 + grid.patch:l1].min() == 1.0


def test_off_area_patches_are_black_or_the_chosen_fill():
    area = np.random.default_rng(0).random((3, 256, 256)).astype(np.float32)
    g = Grid()
    for cell in [(-1, 0), (5, 2), (2, -1), (0, 5), (-3, -3)]:
        assert not patch_at(area, g, cell).any()
        p = patch_at(area, g, cell, fill=(0.5, 0.25, 1.0))
        assert p.shape == (3, 48, 48)
        assert [float(v) for v in np.unique(p[0])] == [0.5] and float(p[1].max()) == 0.25 and float(p[2].min()) == 1.0
    bank = patch_bank(area[None], g, fill=(0.1, 0.2, 0.3))
    assert torch.allclose(bank[0, -1].mean((1, 2)), torch.tensor([0.1, 0.2, 0.3]))
    assert torch.equal(patch_bank(area[None], g)[0, -1], torch.zeros(3, 48, 48))


def test_mask_resize_uses_the_same_crop():
    m = np.zeros((500, 500), np.uint8)
    m[:, 250:] = 1
    out = to_area_mask(m, AreaParams())
    assert out.shape == (256, 256) and set(np.unique(out)) == {0, 1}
    # nearest resize to 260 then crop 2: column 130 of 260 is the first "1", i.e. column 128 here
    assert out[0, 127] == 0 and out[0, 128] == 1


def test_world_size_other_than_500():
    src = _source(2, 750)
    area = to_area(src, AreaParams(world_px=750))
    np.testing.assert_array_equal(area, _explicit_260(src)[:, 2:258, 2:258])
