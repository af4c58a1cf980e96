"""A picture of a game: the area (under the game's flip code), the grid, the path and the goal."""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw

from model.env import symmetry
from model.rules import Grid


def render_game(area: np.ndarray, grid: Grid, path, goal, flip: int = 0, scale: int = 2) -> np.ndarray:
    """RGB picture of the area with a one-cell margin, the grid, the path (blue) and the goal (red)."""
    a = symmetry.transform(np.asarray(area[:3], np.float32), flip)
    img = (np.clip(a.transpose(1, 2, 0), 0, 1) * 255 + 0.5).astype(np.uint8)
    m = grid.stride
    canvas = Image.new("RGB", (grid.area_px + 2 * m, grid.area_px + 2 * m), (40, 40, 40))
    canvas.paste(Image.fromarray(img), (m, m))
    canvas = canvas.resize((canvas.width * scale, canvas.height * scale), Image.NEAREST)
    d = ImageDraw.Draw(canvas)

    def centre(cell):
        top, left, h, w = grid.box(cell)
        return ((left + m + w / 2) * scale, (top + m + h / 2) * scale)

    def rect(cell, colour, width):
        top, left, h, w = grid.box(cell)
        d.rectangle([(left + m) * scale, (top + m) * scale, (left + m + w) * scale - 1,
                     (top + m + h) * scale - 1], outline=colour, width=width)

    for cell in grid.cells():
        rect(cell, (255, 255, 255), 1)
    rect(tuple(goal), (230, 40, 40), 3 * scale)
    rect(tuple(path[0]), (40, 200, 80), 3 * scale)
    pts = [centre(tuple(c)) for c in path]
    if len(pts) > 1:
        d.line(pts, fill=(40, 120, 255), width=2 * scale)
    for p in pts:
        d.ellipse([p[0] - 3 * scale, p[1] - 3 * scale, p[0] + 3 * scale, p[1] + 3 * scale], fill=(40, 120, 255))
    return np.asarray(canvas)
