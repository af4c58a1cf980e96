"""Does a patch tell where the area ends? A probe of the resize border (the work's Appendix A).

What leaks. Downscaling with an antialiased filter averages each output pixel over the source
pixels under its kernel (bilinear antialias at 500 -> 256: a triangle 1.95 source px either side,
3 or 4 source rows per output row by sampling phase). At the image border part of the kernel
falls outside the image; PyTorch (like PIL) drops those taps and renormalises, so the outermost
output row is centred 0.21 source px further in (every other row: within 0.02) and is less
smoothed than any other row: it keeps a white-noise variance of 0.396 of the source's, the next
row 0.320 (+24 %), the interior rows 0.319-0.378 by phase. With the work's
direct 500 -> 256 resize the 5 x 5 grid spans the whole area (5 x 48 + 4 x 4 = 256 px), so the
edge patches' outermost rows and columns are exactly those pixels. With ours (resize to 260,
centre crop 256) the cut-off rows are among the 2 px trimmed on each side, and every patch pixel
is an interior pixel of the resize.

The probe. For each patch and each of its 4 sides: `outer_sharpness`, the log ratio of the
along-line high-frequency energy (mean |second difference| along the line, on the mean of the
3 channels) of the patch's outermost line to that of the next line in. Its label: whether that
side lies on the area's edge. Over interior sides the two lines are statistically alike (the
ratio is about 1, log about 0); at the area's edge the outermost line is sharper. The probe's
skill is the AUC of the score for edge against non-edge sides (Mann-Whitney U / n1 n0; 0.5 is
chance), with the test's two-sided p value.

    airloc data border-leak dubai ../shared/data/dubai [--images N] [--json]
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Iterable

import numpy as np
from scipy.stats import mannwhitneyu

from model.data.areas import RESIZES, AreaParams, area_boxes, border_for, to_area
from model.rules import Grid

SIDES = ("top", "bottom", "left", "right")


def side_line(patch: np.ndarray, side: str, k: int) -> np.ndarray:
    """The k-th pixel line of a C x H x W patch counted in from `side` (k = 0: the outermost), as C x L."""
    return {"top": patch[:, k, :], "bottom": patch[:, -1 - k, :],
            "left": patch[:, :, k], "right": patch[:, :, -1 - k]}[side]


def _hf(line: np.ndarray) -> float:
    """High-frequency energy along a line: mean |second difference| (a 1-D Laplacian)."""
    return float(np.abs(line[..., :-2] - 2 * line[..., 1:-1] + line[..., 2:]).mean())


def outer_sharpness(patch: np.ndarray, side: str, eps: float = 1e-6) -> float:
    """log(hf(outermost line) / hf(next line in)) of one side of a patch (channel mean)."""
    p = patch.mean(0, keepdims=True)
    return float(np.log((_hf(side_line(p, side, 0)) + eps) / (_hf(side_line(p, side, 1)) + eps)))


def on_area_edge(grid: Grid, cell: tuple[int, int], side: str) -> bool:
    """Whether that side of the cell's patch lies on the area's border (only if the grid reaches it)."""
    top, left, h, w = grid.box(cell)
    return {"top": top == 0, "bottom": top + h == grid.area_px,
            "left": left == 0, "right": left + w == grid.area_px}[side]


def probe_areas(areas: Iterable[np.ndarray], grid: Grid) -> tuple[np.ndarray, np.ndarray]:
    """Every side of every patch of every area: (scores, on-edge labels)."""
    scores, labels = [], []
    for a in areas:
        for cell in grid.cells():
            top, left, h, w = grid.box(cell)
            patch = np.asarray(a)[:, top:top + h, left:left + w]
            for side in SIDES:
                scores.append(outer_sharpness(patch, side))
                labels.append(on_area_edge(grid, cell, side))
    return np.asarray(scores), np.asarray(labels, dtype=bool)


@dataclass(frozen=True)
class ProbeResult:
    resize: str
    areas: int
    sides: int
    edge_sides: int
    auc: float              # P(score of an edge side > score of an interior side); 0.5 = chance
    p_value: float          # two-sided Mann-Whitney
    mean_edge: float        # mean score (log ratio) over edge sides
    mean_interior: float    # over the other sides

    def to_dict(self) -> dict:
        return asdict(self)


def auc_of(scores: np.ndarray, labels: np.ndarray) -> tuple[float, float]:
    pos, neg = scores[labels], scores[~labels]
    if not len(pos) or not len(neg):
        raise ValueError("the probe needs both edge and interior sides (does the grid reach the area's border?)")
    res = mannwhitneyu(pos, neg, alternative="two-sided")
    return float(res.statistic) / (len(pos) * len(neg)), float(res.pvalue)


def probe(areas: list[np.ndarray], grid: Grid, resize: str) -> ProbeResult:
    s, y = probe_areas(areas, grid)
    auc, p = auc_of(s, y)
    return ProbeResult(resize, len(areas), len(y), int(y.sum()), auc, p, float(s[y].mean()), float(s[~y].mean()))


def cut_areas(images: Iterable[np.ndarray], resize: str, world_px: int = 500, area_px: int = 256,
              border: int | None = None) -> list[np.ndarray]:
    """Every world_px x world_px square of the images (as the importer tiles them), prepared with
    `resize` (`crop` or `direct`, model/data/areas.py). No no-data filter: the probe needs no
    more than pixels."""
    p = AreaParams(world_px, area_px, border_for(resize, border))
    out = []
    for img in images:
        for (x, y, w, h) in area_boxes(img.shape[1], img.shape[0], world_px):
            out.append(to_area(img[y:y + h, x:x + w], p))
    return out


def border_leak(images: list[np.ndarray], grid: Grid = Grid(), world_px: int = 500,
                resizes: Iterable[str] = tuple(RESIZES)) -> dict[str, ProbeResult]:
    """The probe on the same source squares under each resize."""
    return {r: probe(cut_areas(images, r, world_px, grid.area_px), grid, r) for r in resizes}


def markdown(results: dict[str, ProbeResult], what: str) -> str:
    rows = ["| Resize | Areas | Patch sides | On the area's edge | AUC | p (Mann-Whitney) | mean score, edge sides "
            "| mean score, other sides |", "|:---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in results.values():
        rows.append(f"| `{r.resize}` | {r.areas} | {r.sides} | {r.edge_sides} | {r.auc:.3f} | {r.p_value:.1e} | "
                    f"{r.mean_edge:+.4f} | {r.mean_interior:+.4f} |")
    return f"Border-leak probe on {what}\n\n" + "\n".join(rows) + "\n"
