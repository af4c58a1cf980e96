"""Cutting source images into search areas, filtering no-data, and the resize/crop to 256 px.

An area is a square of `world_px` source pixels. It is converted to float in [0, 1] and
resized (bilinear, antialiased, on the float tensor) to `area_px + 2 * border` and centre-
cropped to `area_px`, so that no patch of the grid touches a resize border. Converting before
resizing is what the original AiRLoc pipeline does; the float32 result is kept as it is so that
networks trained elsewhere see bit-identical inputs.

Two resizes (`RESIZES`, `airloc data import --resize`): `crop` (the default, above) and `direct`,
the work's as its text describes it: the 500 px crop resized straight to 256 (border 0). With
`direct` the outermost pixel rows and columns of the edge patches are resampled with a filter
cut off at the image border (the taps outside dropped, the rest renormalised), so they are
measurably sharper than the rows inside and tell an edge patch where the area ends
(`model/data/border_leak.py`, docs/results/appendix-a.md).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from scipy import ndimage

from model.rules import Grid


@dataclass(frozen=True)
class AreaParams:
    world_px: int = 500          # side of a search area in source pixels
    area_px: int = 256           # side of the prepared area
    border: int = 2              # trimmed on each side after resizing (260 -> 256)
    max_nodata_per_patch: float = 0.5   # drop an area if any grid patch is more no-data than this

    @property
    def resize_px(self) -> int:
        return self.area_px + 2 * self.border

    @property
    def resize(self) -> str:
        """`direct` (border 0: straight to `area_px`, the work's) or `crop` (ours)."""
        return "direct" if self.border == 0 else "crop"


RESIZES = {
    "crop": "resize to area_px + 2*border, then centre crop area_px (default: no patch touches a resize border)",
    "direct": "resize straight to area_px, no crop (the work's 500 -> 256; same as --border 0)",
}
DEFAULT_BORDER = 2


def border_for(resize: str, border: int | None = None) -> int:
    """The border that gives `resize`: `direct` is border 0; `crop` takes `border` (default 2)."""
    if resize not in RESIZES:
        raise ValueError(f"unknown resize {resize!r}: one of {', '.join(RESIZES)}")
    if resize == "direct":
        if border not in (None, 0):
            raise ValueError(f"resize 'direct' has no border to trim (border 0), not {border}")
        return 0
    return DEFAULT_BORDER if border is None else border


def preprocessing_text(border: int) -> str:
    """What the manifest records (the `crop` text is the one every earlier import wrote)."""
    if border == 0:
        return "float [0,1] -> bilinear antialiased resize straight to area_px (the work's direct resize, no crop)"
    return "float [0,1] -> bilinear antialiased resize to area_px + 2*border -> centre crop area_px"


def area_boxes(width: int, height: int, world_px: int) -> list[tuple[int, int, int, int]]:
    """Non-overlapping (x, y, w, h) boxes tiling an image from its top-left corner, row-major.

    The right and bottom remainders narrower than an area are left out.
    """
    return [(x, y, world_px, world_px)
            for y in range(0, height - world_px + 1, world_px)
            for x in range(0, width - world_px + 1, world_px)]


def to_area(crop_hwc_uint8: np.ndarray, p: AreaParams) -> np.ndarray:
    """uint8 HxWx3 crop -> float32 3 x area_px x area_px in [0, 1]."""
    t = torch.from_numpy(np.array(crop_hwc_uint8, np.uint8)).permute(2, 0, 1).float().div(255)   # a writable copy
    r = F.interpolate(t[None], size=(p.resize_px, p.resize_px), mode="bilinear",
                      align_corners=False, antialias=True)[0]
    b = p.border
    return r[:, b:b + p.area_px, b:b + p.area_px].contiguous().numpy()


def to_area_mask(mask_hw_uint8: np.ndarray, p: AreaParams) -> np.ndarray:
    """uint8 HxW class ids -> uint8 area_px x area_px (nearest neighbour, same crop)."""
    t = torch.from_numpy(np.array(mask_hw_uint8, np.uint8))[None, None].float()
    r = F.interpolate(t, size=(p.resize_px, p.resize_px), mode="nearest")[0, 0]
    b = p.border
    return r[b:b + p.area_px, b:b + p.area_px].to(torch.uint8).contiguous().numpy()


def nodata_map(crop_hwc_uint8: np.ndarray) -> np.ndarray:
    """Pixels that are padding rather than scenery: inside a 5x5 block that is all exactly white
    or all exactly black in every band.

    Padding (the edges of some Massachusetts tiles) is large uniform regions of exact
    (255, 255, 255) or (0, 0, 0). Saturated scenery (white roofs, over-exposed sand in the Dubai
    JPEGs) has exact-white pixels too, but scattered among near-white ones; the 5x5 erosion
    discounts those, and the per-patch rule below only drops an area when a patch is mostly
    padding.
    """
    r, g, b = crop_hwc_uint8[..., 0], crop_hwc_uint8[..., 1], crop_hwc_uint8[..., 2]
    white = (r == 255) & (g == 255) & (b == 255)
    black = (r == 0) & (g == 0) & (b == 0)
    # binary erosion by a 5x5 square, as a separable minimum filter (same result, faster)
    erode = lambda m: ndimage.minimum_filter(m.view(np.uint8), size=5, mode="constant", cval=0).view(bool)  # noqa: E731
    return erode(white) | erode(black)


def pure_white_count(crop_hwc_uint8: np.ndarray) -> int:
    """Pixels exactly (255, 255, 255): what the original AiRLoc code counted (it dropped an area
    with 100 or more of them, which also drops bright roofs; recorded for comparison only)."""
    r, g, b = crop_hwc_uint8[..., 0], crop_hwc_uint8[..., 1], crop_hwc_uint8[..., 2]
    return int(((r == 255) & (g == 255) & (b == 255)).sum())


ORIGINAL_RULE_WHITE_PX = 100   # the original code's threshold of pure-white pixels per area


def worst_patch_nodata(crop_hwc_uint8: np.ndarray, grid: Grid, p: AreaParams) -> float:
    """The largest no-data fraction over the grid's patches, measured in source pixels."""
    nd = nodata_map(crop_hwc_uint8).astype(np.float32)
    scale = crop_hwc_uint8.shape[0] / p.resize_px   # source px per resized px
    worst = 0.0
    for cell in grid.cells():
        top, left, h, w = grid.box(cell)
        y0 = int(round((top + p.border) * scale))
        x0 = int(round((left + p.border) * scale))
        y1 = int(round((top + p.border + h) * scale))
        x1 = int(round((left + p.border + w) * scale))
        worst = max(worst, float(nd[y0:y1, x0:x1].mean()))
    return worst


def sha256_array(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()
