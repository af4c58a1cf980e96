"""The patch images a player is shown, as PNG bytes: exactly the pixels the agent sees.

Off-area cells show the black fill patch, as `model.env.patches.patch_at` gives it to agents.
The PNGs carry no metadata, so the bytes say nothing beyond the pixels.
"""

from __future__ import annotations

import io
from functools import lru_cache

import numpy as np
from PIL import Image

from model.data.dataset import PreparedDataset
from model.env.grid import Cell
from model.env.patches import BLACK, patch_at


def to_png(chw: np.ndarray) -> bytes:
    hwc = np.clip(np.rint(np.asarray(chw).transpose(1, 2, 0) * 255), 0, 255).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(hwc, "RGB").save(buf, format="PNG")
    return buf.getvalue()


class PatchImages:
    """PNG patches of one dataset, cached (a study shows the same few hundred patches often)."""

    def __init__(self, dataset: PreparedDataset, cache_size: int = 4096):
        self.dataset = dataset
        self.grid = dataset.grid
        self.png = lru_cache(maxsize=cache_size)(self._png)

    def area_png(self, area_id: str) -> bytes:
        """The whole search area (the researcher's replay; never shown to participants)."""
        return to_png(self.dataset.areas[self.dataset.index_of(area_id)][:3])

    def _png(self, area_id: str, cell: Cell) -> bytes:
        area = self.dataset.areas[self.dataset.index_of(area_id)]
        return to_png(patch_at(area, self.grid, cell, fill=BLACK))
