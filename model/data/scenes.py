"""Procedural top-down scenes that read as aerial imagery (the pixels of the synthetic default).

Each scene is a square of `size` source pixels at 0.5 m per pixel, built like a town seen from
above: a street grid at a per-scene angle (main roads with lanes, local roads with dashed centre
lines, kerbs, crossings and cars) plus curved arterials; blocks between the streets filled by
land use sampled from smooth zoning fields (detached houses with gable, hip or flat roofs,
yards, pools and trees; apartment slabs with parking; industrial sheds; parks; fields or bare
land; woods), rivers and ponds with shorelines, and one sun for the whole scene that casts
every shadow to the same side. Shapes are drawn at 2x and box-filtered (anti-aliasing);
materials get noise textures; palettes vary per scene between arid (Dubai-like) and temperate.

Structures continue across patches and areas (streets, rivers, districts), so neighbouring
patches are consistent, while per-building colours, lots, trees and cars make every patch
locally distinctive. Everything is drawn from one `numpy.random.Generator` seeded by
(seed, scene index), so a seed gives the same pixels every time.

This module needs only numpy and Pillow (no torch), so worker processes start fast.
"""

from __future__ import annotations

import functools
import math

import numpy as np
from PIL import Image, ImageDraw, ImageEnhance, ImageFilter

GENERATOR_VERSION = "3"   # bump whenever the pixels a seed gives change
METRES_PER_PX = 0.5
SCENE_PX = 1500
SS = 2                    # supersampling factor for anti-aliased shapes

# Class ids as in the Dubai data set (building, land, road, vegetation, water, unlabeled).
BUILDING, LAND, ROAD, VEG, WATER = range(5)

# Materials select the texture applied after compositing: (fine grain, blotches) amplitudes.
GROUND, ASPHALT, CONCRETE, ROOF, WATER_M, LAWN, FIELD, MARK, CAR, POOL, SAND = range(11)
_TEX = np.array([[0.06, 0.10], [0.05, 0.07], [0.04, 0.05], [0.04, 0.03], [0.012, 0.05], [0.09, 0.12],
                 [0.05, 0.06], [0.03, 0.0], [0.02, 0.0], [0.01, 0.02], [0.07, 0.08]], np.float32)


# -------------------------------------------------------------------------------------------
# small helpers
def _noise(rng: np.random.Generator, h: int, w: int, cell: float) -> np.ndarray:
    """Smooth noise with features about `cell` px across, roughly zero mean and unit std."""
    cell = max(1.0, cell)
    gh, gw = int(h / cell) + 4, int(w / cell) + 4
    small = rng.standard_normal((gh, gw)).astype(np.float32)
    im = Image.fromarray(small, "F").resize((w, h), Image.BICUBIC, box=(1.0, 1.0, 1.0 + w / cell, 1.0 + h / cell))
    a = np.asarray(im)
    sub = a[::7, ::7]
    return (a - sub.mean()) / (sub.std() + 1e-6)


def _fbm(rng, h, w, cells=(400, 120, 40), weights=(1.0, 0.5, 0.25)) -> np.ndarray:
    a = sum(wt * _noise(rng, h, w, c) for c, wt in zip(cells, weights))
    return a / (a[::7, ::7].std() + 1e-6)


def _grain(rng, h, w) -> np.ndarray:
    """Fine, slightly correlated grain (about 1.5 px), unit std."""
    return _noise(rng, h, w, 1.6)


def _jitter(rng, colour, amount) -> tuple[int, int, int]:
    """Mostly a brightness change, a little hue."""
    c = np.asarray(colour, np.float64) * rng.normal(1, amount / 120) + rng.normal(0, amount / 3, 3)
    return tuple(int(v) for v in np.clip(c, 0, 255))


def _shade(colour, f) -> tuple[int, int, int]:
    return tuple(int(np.clip(v * f, 0, 255)) for v in colour)


def _catmull_rom(points: np.ndarray, step: float = 4.0) -> np.ndarray:
    """A smooth curve through the points, sampled about every `step` px."""
    p = np.vstack([2 * points[0] - points[1], points, 2 * points[-1] - points[-2]])
    out = []
    for i in range(1, len(p) - 2):
        p0, p1, p2, p3 = p[i - 1], p[i], p[i + 1], p[i + 2]
        n = max(2, int(np.linalg.norm(p2 - p1) / step))
        t = np.linspace(0, 1, n, endpoint=False)[:, None]
        out.append(0.5 * ((2 * p1) + (-p0 + p2) * t + (2 * p0 - 5 * p1 + 4 * p2 - p3) * t ** 2
                          + (-p0 + 3 * p1 - 3 * p2 + p3) * t ** 3))
    out.append(points[-1:])
    return np.vstack(out)


def _edge_point(rng, size, side) -> np.ndarray:
    u = rng.uniform(0.15, 0.85) * size
    m = -0.05 * size
    return np.array([(u, m), (size - m, u), (u, size - m), (m, u)][side])


def _palette(rng: np.random.Generator) -> dict:
    """Colours of one scene: a point between arid (t = 0) and temperate (t = 1), jittered."""
    t = float(rng.choice([rng.uniform(0.0, 0.2), rng.uniform(0.75, 1.0)]))

    def mix(a, b, j=8.0):
        return _jitter(rng, (1 - t) * np.array(a) + t * np.array(b), j)

    arid_roofs = [(234, 230, 222), (216, 206, 188), (198, 186, 166), (178, 170, 160), (160, 128, 104),
                  (128, 132, 138), (206, 196, 180), (188, 150, 120)]
    green_roofs = [(72, 70, 72), (98, 92, 90), (132, 78, 62), (152, 146, 138), (104, 108, 118),
                   (174, 168, 160), (60, 62, 70), (118, 96, 82)]
    bank = arid_roofs if t < 0.5 else green_roofs
    roofs = [_jitter(rng, bank[i], 8) for i in rng.choice(len(bank), 5, replace=False)]
    return {
        "t": t,
        "arid": t < 0.5,
        "ground": [mix((202, 180, 142), (112, 126, 80)), mix((182, 156, 118), (136, 128, 92)),
                   mix((216, 198, 164), (92, 110, 66))],
        "lawn": mix((108, 130, 72), (92, 122, 62)),
        "lawn_dry": mix((150, 150, 96), (120, 132, 76)),
        "fields": [mix(c, d) for c, d in (((170, 150, 100), (150, 140, 84)), ((120, 140, 80), (96, 130, 60)),
                                          ((190, 170, 120), (176, 164, 110)), ((140, 122, 90), (120, 100, 74)))],
        "tree": mix((58, 86, 46), (46, 74, 40)),
        "water": mix((44, 96, 112), (46, 66, 76)),
        "shore": mix((200, 184, 152), (140, 132, 104)),
        "asphalt": mix((92, 92, 94), (80, 80, 84)),
        "concrete": mix((196, 190, 178), (170, 168, 162)),
        "paving": mix((200, 194, 182), (150, 148, 144)),
        "marking": (236, 236, 226),
        "yellow": (222, 192, 80),
        "pool": _jitter(rng, (76, 176, 204), 10),
        "roofs": roofs,
        "sun": float(rng.uniform(0, 2 * np.pi)),          # azimuth towards the sun
        "saturation": float(rng.uniform(0.7, 0.85)),
        "haze": _jitter(rng, (150, 158, 170), 10),
        "haze_amount": float(rng.uniform(0.04, 0.12)),
        "gain": np.clip(rng.normal(1.0, 0.04) * (1 + rng.normal(0, 0.02, 3)), 0.85, 1.15).astype(np.float32),
        "tan_elev": float(rng.uniform(0.9, 1.6)),         # height px per shadow px
    }


CAR_COLOURS = [((232, 232, 230), 0.30), ((30, 30, 34), 0.2), ((160, 162, 166), 0.2), ((110, 112, 116), 0.1),
               ((150, 36, 32), 0.08), ((40, 64, 120), 0.08), ((200, 180, 140), 0.04)]


# -------------------------------------------------------------------------------------------
class _Scene:
    """Canvases of one scene: colours (RGBA at SS), classes and materials (SS), heights (1x)."""

    def __init__(self, size: int, rng: np.random.Generator, pal: dict):
        self.size, self.rng, self.pal = size, rng, pal
        S = size * SS
        self.rgba = Image.new("RGBA", (S, S), (0, 0, 0, 0))
        self.cls = Image.new("L", (S, S), 255)          # 255: ground (decided later)
        self.mat = Image.new("L", (S, S), GROUND)
        self.height = Image.new("F", (size, size), 0.0)
        self.busy = Image.new("L", (size, size), 0)     # long lines (roads, rivers) that block building
        self.busy_arr = np.zeros((size, size), bool)    # where nothing else may be built
        self._busy_dirty = False
        self.d_rgba, self.d_cls = ImageDraw.Draw(self.rgba), ImageDraw.Draw(self.cls)
        self.d_mat, self.d_h, self.d_busy = ImageDraw.Draw(self.mat), ImageDraw.Draw(self.height), ImageDraw.Draw(self.busy)
        self.trees: list[tuple[float, float, float, float]] = []   # x, y, radius, height (px)
        self.palms: list[tuple[float, float, float]] = []
        sun = pal["sun"]
        self.sun = np.array([math.cos(sun), math.sin(sun)])
        self.district = _noise(rng, size // 10 + 1, size // 10 + 1, 30)   # ~300 px neighbourhoods

    def district_at(self, p) -> float:
        n = self.district.shape[0]
        return float(self.district[int(np.clip(p[1] / 10, 0, n - 1)), int(np.clip(p[0] / 10, 0, n - 1))])

    # drawing in 1x coordinates -------------------------------------------------------------
    # Streets and water are planned first (so blocks know where not to build) but must lie on
    # top of the block grounds: while recording, calls only mark the busy map and are drawn when
    # replayed after the blocks.
    recording: list | None = None

    def replay(self, ops):
        self.recording = None
        for name, args, kw in ops:
            getattr(self, name)(*args, **{**kw, "busy": False})

    def ellipse(self, c, r, colour, cls, mat, busy=False, busy_margin=0.0):
        if self.recording is not None:
            self.recording.append(("ellipse", (c, r, colour, cls, mat), {}))
        else:
            box = [(c[0] - r) * SS, (c[1] - r) * SS, (c[0] + r) * SS, (c[1] + r) * SS]
            self.d_rgba.ellipse(box, fill=(*colour, 255))
            self.d_cls.ellipse(box, fill=cls)
            self.d_mat.ellipse(box, fill=mat)
        if busy:
            m = r + busy_margin
            self.d_busy.ellipse([c[0] - m, c[1] - m, c[0] + m, c[1] + m], fill=1)
            self._busy_dirty = True

    def poly(self, pts, colour, cls, mat, height=None, busy=False, outline=None):
        if busy:
            self.mark_busy(pts)
        if self.recording is not None:
            self.recording.append(("poly", (pts, colour, cls, mat), {"height": height, "outline": outline}))
            return
        p = [(float(x) * SS, float(y) * SS) for x, y in pts]
        self.d_rgba.polygon(p, fill=(*colour, 255), outline=None if outline is None else (*outline, 255))
        self.d_cls.polygon(p, fill=cls)
        self.d_mat.polygon(p, fill=mat)
        if height is not None:
            self.d_h.polygon([(float(x), float(y)) for x, y in pts], fill=float(height))

    def line(self, pts, width, colour, cls=None, mat=None, busy=False):
        if self.recording is not None:
            self.recording.append(("line", (pts, width, colour, cls, mat), {}))
        else:
            p = [(float(x) * SS, float(y) * SS) for x, y in pts]
            w = max(1, int(round(width * SS)))
            joint = "curve" if len(p) > 2 else None
            self.d_rgba.line(p, fill=(*colour, 255), width=w, joint=joint)
            if cls is not None:
                self.d_cls.line(p, fill=cls, width=w, joint=joint)
            if mat is not None:
                self.d_mat.line(p, fill=mat, width=w, joint=joint)
        if busy:
            self.d_busy.line([(float(x), float(y)) for x, y in pts], fill=1, width=max(1, int(round(width))),
                             joint="curve")
            self._busy_dirty = True

    def mark_busy(self, pts):
        """Rasterise a small polygon into the busy map through a local canvas (cheap)."""
        pts = np.asarray(pts, np.float64)
        x0, y0 = np.floor(pts.min(0)).astype(int)
        x1, y1 = np.ceil(pts.max(0)).astype(int) + 1
        cx0, cy0, cx1, cy1 = max(x0, 0), max(y0, 0), min(x1, self.size), min(y1, self.size)
        if cx0 >= cx1 or cy0 >= cy1:
            return
        im = Image.new("1", (x1 - x0, y1 - y0), 0)
        ImageDraw.Draw(im).polygon([(float(x - x0), float(y - y0)) for x, y in pts], fill=1)
        a = np.asarray(im)[cy0 - y0:cy1 - y0, cx0 - x0:cx1 - x0]
        self.busy_arr[cy0:cy1, cx0:cx1] |= a

    def free(self, pts) -> bool:
        """True where the polygon's bounding samples hit nothing already built and stay in the scene."""
        pts = np.asarray(pts)
        lo, hi = pts.min(0), pts.max(0)
        if (lo < -40).any() or (hi > self.size + 40).any():
            return False
        c = pts.mean(0)
        samples = np.vstack([pts, c, (pts + c) / 2, (pts + np.roll(pts, 1, 0)) / 2])
        ij = np.clip(samples.round().astype(int), 0, self.size - 1)
        return not self.busy_arr[ij[:, 1], ij[:, 0]].any()

    def sync_busy(self):
        if self._busy_dirty:
            self.busy_arr |= np.asarray(self.busy).astype(bool)
            self._busy_dirty = False


def _rect(c, axis, length, depth) -> np.ndarray:
    """Corners of an oriented rectangle: centre c, unit `axis` along `length`."""
    a = np.asarray(axis) * length / 2
    n = np.array([-axis[1], axis[0]]) * depth / 2
    return np.array([c - a - n, c + a - n, c + a + n, c - a + n])


# -------------------------------------------------------------------------------------------
# roads
def _dashes(sc: _Scene, pts: np.ndarray, offset: float, dash: float, gap: float, width: float, colour,
            skip=None):
    """Dashed line along a polyline, shifted sideways by `offset`; `skip(point)` hides dashes."""
    seg = np.diff(pts, axis=0)
    ln = np.linalg.norm(seg, axis=1)
    keep = ln > 1e-6
    pts0, seg, ln = pts[:-1][keep], seg[keep], ln[keep]
    nrm = np.stack([-seg[:, 1], seg[:, 0]], 1) / ln[:, None]
    s0 = np.concatenate([[0], np.cumsum(ln)])
    period = dash + gap
    for s in np.arange(0, s0[-1] - dash, period):
        i = min(np.searchsorted(s0, s, "right") - 1, len(ln) - 1)
        a = pts0[i] + seg[i] * ((s - s0[i]) / ln[i]) + nrm[i] * offset
        b = a + seg[i] / ln[i] * dash
        if skip is not None and (skip(a) or skip(b)):
            continue
        sc.line([a, b], width, colour)


def _cars_along(sc: _Scene, pts: np.ndarray, width: float, density: float):
    rng = sc.rng
    seg = np.diff(pts, axis=0)
    ln = np.linalg.norm(seg, axis=1)
    total = ln.sum()
    for _ in range(rng.poisson(total / 100 * density)):
        s = rng.uniform(0, total)
        i = min(np.searchsorted(np.cumsum(ln), s), len(ln) - 1)
        if ln[i] < 1e-6:
            continue
        d = seg[i] / ln[i]
        side = rng.choice([-1, 1])
        c = pts[i] + d * (s - ln[:i].sum()) + np.array([-d[1], d[0]]) * side * width * rng.uniform(0.18, 0.32)
        _car(sc, c, d)


def _car(sc: _Scene, c, d):
    rng = sc.rng
    cols = [c_ for c_, _ in CAR_COLOURS]
    pr = np.array([p for _, p in CAR_COLOURS])
    colour = _jitter(rng, cols[rng.choice(len(cols), p=pr / pr.sum())], 6)
    L, W = rng.uniform(8.0, 10.0), rng.uniform(3.8, 4.4)
    if rng.random() < 0.05:
        L, W = rng.uniform(14, 24), 5.0      # a van or a truck
    body = _rect(c, d, L, W)
    sc.poly(body, colour, ROAD, CAR, height=3.0)
    sc.poly(_rect(c + d * L * 0.05, d, L * 0.45, W * 0.75), _shade(colour, 0.55), ROAD, CAR)
    sc.poly(_rect(c + d * L * 0.0, d, L * 0.28, W * 0.7), _shade(colour, 1.05), ROAD, CAR)


def _road_markings(sc: _Scene, pts, width, main, skip=None):
    pal = sc.pal
    if main:
        for o in (-0.9, 0.9):
            _dashes(sc, pts, o, 30, 0.01, 0.8, pal["yellow"], skip)
        for o in (-width / 4, width / 4):
            _dashes(sc, pts, o, 6, 12, 0.7, pal["marking"], skip)
    else:
        _dashes(sc, pts, 0, 6, 9, 0.7, pal["marking"] if sc.rng.random() < 0.7 else pal["yellow"], skip)


def _zebra(sc: _Scene, c, along, width):
    """A pedestrian crossing across a road of `width` at centre c; stripes run along the road."""
    n = np.array([-along[1], along[0]])
    for k in np.arange(-width / 2 + 2, width / 2 - 1, 3.0):
        p = c + n * k
        sc.line([p - along * 3, p + along * 3], 1.4, sc.pal["marking"])


# -------------------------------------------------------------------------------------------
# buildings
def _building(sc: _Scene, c, axis, length, depth, height, colour, roof: str):
    rng, sun = sc.rng, sc.sun
    axis = np.asarray(axis) / np.linalg.norm(axis)
    if length < depth:
        axis, length, depth = np.array([-axis[1], axis[0]]), depth, length
    n = np.array([-axis[1], axis[0]])
    corners = _rect(c, axis, length, depth)
    if not sc.free(corners):
        return False
    dark = _shade(colour, 0.8)
    sc.poly(corners, colour, BUILDING, ROOF, height=height, busy=True)
    a, hl, hd = axis, length / 2, depth / 2
    k = 0.3
    if roof in ("gable", "hip"):
        inset = hd if roof == "hip" else 0.0
        inset = min(inset, hl * 0.9)
        r0, r1 = c - a * (hl - inset), c + a * (hl - inset)
        side1 = [c - a * hl - n * hd, c + a * hl - n * hd, r1, r0]
        side2 = [c - a * hl + n * hd, c + a * hl + n * hd, r1, r0]
        sc.poly(side1, _shade(colour, 1 + k * float(-n @ sun)), BUILDING, ROOF)
        sc.poly(side2, _shade(colour, 1 + k * float(n @ sun)), BUILDING, ROOF)
        if roof == "hip":
            sc.poly([c - a * hl - n * hd, c - a * hl + n * hd, r0], _shade(colour, 1 + k * float(-a @ sun)), BUILDING, ROOF)
            sc.poly([c + a * hl - n * hd, c + a * hl + n * hd, r1], _shade(colour, 1 + k * float(a @ sun)), BUILDING, ROOF)
        sc.line([r0, r1], 0.8, _shade(colour, 1.15))
        if rng.random() < 0.3:   # a chimney or a dormer
            p = c + a * rng.uniform(-hl * 0.6, hl * 0.6) + n * rng.uniform(-hd * 0.5, hd * 0.5)
            sc.poly(_rect(p, a, 3, 3), _shade(colour, 0.7), BUILDING, ROOF, height=height + 2)
    else:
        sc.line(np.vstack([corners, corners[:1]]), 1.2, _shade(colour, rng.choice([0.82, 1.12])))
        # rooftop plant: AC units, stair houses, skylights
        for _ in range(rng.poisson(length * depth / 900)):
            p = c + a * rng.uniform(-hl * 0.75, hl * 0.75) + n * rng.uniform(-hd * 0.7, hd * 0.7)
            s = rng.uniform(2.5, 6)
            sc.poly(_rect(p, a, s, s * rng.uniform(0.6, 1.4)), _jitter(rng, _shade(colour, 0.9), 25), BUILDING, ROOF,
                    height=height + rng.uniform(1.5, 4))
        if length > 70 and rng.random() < 0.6:   # corrugated sheets or panel seams
            for s in np.arange(-hl + 5, hl - 4, rng.uniform(4, 8)):
                sc.line([c + a * s - n * (hd - 2), c + a * s + n * (hd - 2)], 0.6, dark)
    return True


def _fit_building(sc: _Scene, c, axis, length, depth, height, colour, roof, tries=5) -> bool:
    """A large building, shrunk and nudged until it clears streets and water (or given up)."""
    n = np.array([-axis[1], axis[0]])
    for k in range(tries):
        f = 0.78 ** k
        p = c if k == 0 else c + (axis * length * sc.rng.uniform(-0.2, 0.2) + n * depth * sc.rng.uniform(-0.2, 0.2)) * (1 - f)
        if length * f < 12 or depth * f < 10:
            return False
        if _building(sc, p, axis, length * f, depth * f, height, colour, roof):
            return True
    return False


def _roof_colour(sc: _Scene, p=None) -> tuple[int, int, int]:
    """Roof colours follow districts: mostly the palette entry a smooth field picks at p."""
    roofs, rng = sc.pal["roofs"], sc.rng
    if p is None or rng.random() < 0.3:
        i = int(rng.integers(len(roofs)))
    else:
        f = sc.district_at(p)
        i = int(np.clip((f + 2.0) / 4.0 * len(roofs), 0, len(roofs) - 1))
    return _jitter(rng, roofs[i], 10)


def _tree(sc: _Scene, x, y, r, h=None):
    if 0 <= x < sc.size and 0 <= y < sc.size and sc.busy_arr[int(y), int(x)]:
        return
    sc.trees.append((x, y, r, h if h is not None else r * sc.rng.uniform(1.2, 2.0)))


def _pool(sc: _Scene, c, axis):
    rng = sc.rng
    corners = _rect(c, axis, rng.uniform(8, 16), rng.uniform(5, 8))
    if not sc.free(corners):
        return
    sc.poly(_rect(c, axis, 18, 10) if rng.random() < 0.5 else corners, sc.pal["paving"], LAND, CONCRETE)
    sc.poly(corners, sc.pal["pool"], WATER, POOL, busy=True)


# -------------------------------------------------------------------------------------------
# blocks: an oriented rectangle (centre, axis u, half sizes) filled by one land use
def _block_ground(sc, corners, colour, cls, mat):
    sc.poly(corners, colour, cls, mat)


def _houses(sc: _Scene, c, eu, ev, hu, hv):
    """Detached houses on lots in two rows facing the long sides of the block, backyards meeting."""
    rng, pal = sc.rng, sc.pal
    if hv > hu:
        eu, ev, hu, hv = ev, -eu, hv, hu
    arid = pal["arid"]
    sand = _jitter(rng, pal["ground"][2], 6)
    lawn = _jitter(rng, pal["lawn"], 8)
    yard = sand if arid and rng.random() < 0.7 else lawn
    yard_cls, yard_mat = (LAND, SAND) if yard is sand else (VEG, LAWN)
    _block_ground(sc, _rect(c, eu, 2 * hu, 2 * hv), yard, yard_cls, yard_mat)
    if hv > 95:   # a deep block gets a back lane and a middle row of lots
        sc.line([c - eu * hu, c + eu * hu], 7, pal["asphalt"], ROAD, ASPHALT, busy=True)
        sc.sync_busy()
    lot_w = rng.uniform(30, 46)
    depth = min(hv if hv <= 95 else hv / 2 - 4, rng.uniform(55, 75))
    flat_p = 0.6 if arid else 0.12
    colour_block = _roof_colour(sc, c) if rng.random() < 0.3 else None   # estates share one roof colour
    roof_block = ("flat" if rng.random() < flat_p else "hip" if rng.random() < 0.5 else "gable") \
        if rng.random() < 0.4 else None
    rows = [(side, c + ev * side * hv, side) for side in (-1, 1)]
    if hv > 95:
        rows += [(side, c, -side) for side in (-1, 1)]   # facing the back lane
    for side, edge, face in rows:
        n_lots = max(1, int(2 * hu // lot_w))
        lw = 2 * hu / n_lots
        for i in range(n_lots):
            lc = edge + eu * (-hu + lw * (i + 0.5))
            inward = -ev * face             # from the street into the lot
            if hv > 95 and edge is c:
                lc = c + ev * side * 4.5
                inward = ev * side
            if rng.random() < 0.06:
                continue          # an empty lot
            w = lw * rng.uniform(0.55, 0.85)
            d = min(depth * 0.6, rng.uniform(20, 34))
            setback = rng.uniform(5, 12)
            hc = lc + inward * (setback + d / 2) + eu * rng.uniform(-1, 1) * (lw - w) / 4
            roof = roof_block or ("flat" if rng.random() < flat_p else "hip" if rng.random() < 0.45 else "gable")
            colour = colour_block or _roof_colour(sc, lc)
            ht = rng.uniform(10, 16)
            axis = eu if rng.random() < 0.75 else ev
            side_x = rng.choice([-1, 1])
            dw = lc + eu * side_x * (w / 2 + 2.5)
            sc.poly(_rect(dw + inward * (setback / 2 + 1), inward, setback + 2, 5), pal["concrete"], ROAD, CONCRETE)
            if arid:      # compound walls
                wall = _rect(lc + inward * depth / 2, eu, lw - 1.5, depth - 1)
                sc.line(np.vstack([wall, wall[:1]]), 1.1, _shade(pal["paving"], 1.05))
            _building(sc, hc, axis, w, d, ht, colour, roof)
            if rng.random() < 0.4:   # annex, garage or shed
                ac = hc + inward * (d / 2 + rng.uniform(6, 14)) + eu * rng.uniform(-w / 3, w / 3)
                _building(sc, ac, eu, rng.uniform(6, w * 0.5), rng.uniform(5, 10), ht * 0.6,
                          _shade(colour, rng.uniform(0.8, 1.1)), "flat" if arid else rng.choice(["gable", "flat"]))
            back = lc + inward * (setback + d + (depth - setback - d) / 2)
            if rng.random() < (0.35 if arid else 0.08):
                _pool(sc, back + eu * rng.uniform(-lw / 5, lw / 5), eu)
            elif not arid and rng.random() < 0.3:   # a patio or a garden bed
                sc.poly(_rect(back, eu, rng.uniform(6, 12), rng.uniform(4, 8)), _shade(pal["paving"], 0.95), LAND, CONCRETE)
            for _ in range(rng.poisson(0.8 if arid else 2.2)):
                p = lc + eu * rng.uniform(-lw / 2, lw / 2) + inward * rng.uniform(2, depth - 2)
                if arid and rng.random() < 0.6:
                    sc.palms.append((p[0], p[1], rng.uniform(4, 7)))
                else:
                    _tree(sc, p[0], p[1], rng.uniform(3.5, 8.5))
        if not arid and rng.random() < 0.5:   # fences between lots
            for i in range(1, n_lots):
                a = edge + eu * (-hu + lw * i)
                sc.line([a, a - ev * face * depth], 0.5, _shade(yard, 0.75))


def _apartments(sc: _Scene, c, eu, ev, hu, hv):
    """Rows of slab blocks with lawns or paving between them and parking along the rows."""
    rng, pal = sc.rng, sc.pal
    green = rng.random() < (0.4 if pal["arid"] else 0.6)
    _block_ground(sc, _rect(c, eu, 2 * hu, 2 * hv), pal["lawn"] if green else pal["concrete"],
                  VEG if green else LAND, LAWN if green else CONCRETE)
    D = rng.uniform(22, 36)
    pitch = D + rng.uniform(30, 50)
    n_rows = max(1, int((2 * hv - 10) // pitch))
    colour = _roof_colour(sc, c)
    for r in range(n_rows):
        rc = c + ev * (-hv + 5 + pitch * (r + 0.5) + (2 * hv - 10 - pitch * n_rows) / 2)
        _parking(sc, rc + ev * (D / 2 + 12), eu, 2 * hu * rng.uniform(0.5, 0.9), 12)
        n = int(rng.integers(1, 4))
        gap = rng.uniform(10, 24)
        L = (2 * hu - 16 - gap * (n - 1)) / n
        for k in range(n):
            p = rc + eu * (-hu + 8 + L / 2 + k * (L + gap))
            _fit_building(sc, p, eu, L, D, rng.uniform(24, 60), _jitter(rng, colour, 8), "flat", tries=3)
    sc.sync_busy()
    for _ in range(rng.poisson(hu * hv / 700)):
        p = c + eu * rng.uniform(-hu, hu) + ev * rng.uniform(-hv, hv)
        _tree(sc, p[0], p[1], rng.uniform(4, 8))


def _industrial(sc: _Scene, c, eu, ev, hu, hv):
    rng, pal = sc.rng, sc.pal
    _block_ground(sc, _rect(c, eu, 2 * hu, 2 * hv), _shade(pal["asphalt"], 1.25), ROAD, ASPHALT)
    n = 1 if rng.random() < 0.5 else 2
    for i in range(n):
        if n == 1:
            p, L, D = c, 2 * hu - rng.uniform(16, 40), 2 * hv - rng.uniform(16, 40)
        else:
            L, D = hu - rng.uniform(8, 20), 2 * hv - rng.uniform(16, 40)
            p = c + eu * (hu / 2) * (2 * i - 1)
        colour = _jitter(rng, [(222, 224, 226), (190, 194, 198), (160, 172, 186), (200, 196, 186)][rng.integers(4)], 8)
        _fit_building(sc, p, eu, L, D, rng.uniform(16, 26), colour, "flat")
    sc.sync_busy()
    for _ in range(int(rng.integers(0, 4))):   # staff parking in the yard
        p = c + eu * rng.uniform(-hu, hu) * 0.7 + ev * rng.uniform(-hv, hv) * 0.85
        _parking(sc, p, eu if rng.random() < 0.7 else ev, rng.uniform(30, 80), rng.choice([12.0, 24.0]))
    sc.sync_busy()
    for _ in range(rng.poisson(4)):
        p = c + eu * rng.uniform(-hu, hu) + ev * rng.uniform(-hv, hv) * 0.95
        if sc.free(_rect(p, eu, 20, 6)):
            _car(sc, p, eu if rng.random() < 0.5 else ev)


def _parking(sc: _Scene, c, eu, length, depth):
    rng, pal = sc.rng, sc.pal
    corners = _rect(c, eu, length, depth)
    if not sc.free(corners):
        return
    sc.poly(corners, pal["asphalt"], ROAD, ASPHALT, busy=True)
    ev = np.array([-eu[1], eu[0]])
    rows = [-1, 1] if depth > 20 else [-1]
    for side in rows:
        for s in np.arange(-length / 2 + 3, length / 2 - 3, 5.5):
            a = c + eu * s + ev * side * depth / 2
            sc.line([a, a - ev * side * 10], 0.5, pal["marking"])
            if rng.random() < 0.6:
                _car(sc, a + eu * 2.75 - ev * side * 5, ev)


def _park(sc: _Scene, c, eu, ev, hu, hv):
    rng, pal = sc.rng, sc.pal
    _block_ground(sc, _rect(c, eu, 2 * hu, 2 * hv), pal["lawn"], VEG, LAWN)
    if rng.random() < 0.35 and hu > 60 and hv > 60:
        _pond(sc, c + eu * rng.uniform(-hu / 3, hu / 3), rng.uniform(20, min(hu, hv) * 0.5))
    # footpaths: gentle curves across the park
    for _ in range(int(rng.integers(1, 3))):
        pts = np.array([c + eu * rng.uniform(-hu, hu) * 0.9 - ev * hv,
                        c + eu * rng.uniform(-hu, hu) * 0.6 + ev * rng.uniform(-hv, hv) * 0.4,
                        c + eu * rng.uniform(-hu, hu) * 0.9 + ev * hv])
        sc.line(_catmull_rom(pts), 2.2, pal["paving"], LAND, CONCRETE)
    sc.sync_busy()
    for _ in range(rng.poisson(hu * hv / 350)):
        p = c + eu * rng.uniform(-hu, hu) + ev * rng.uniform(-hv, hv)
        r = rng.uniform(5, 12)
        for _ in range(rng.integers(1, 4)):   # clumps of crowns
            q = p + rng.normal(0, r * 0.7, 2)
            _tree(sc, q[0], q[1], r * rng.uniform(0.7, 1.1))


def _woods(sc: _Scene, c, eu, ev, hu, hv):
    rng, pal = sc.rng, sc.pal
    _block_ground(sc, _rect(c, eu, 2 * hu, 2 * hv), _shade(pal["tree"], 0.7), VEG, LAWN)
    sc.sync_busy()
    clearings = [(c + eu * rng.uniform(-hu, hu) + ev * rng.uniform(-hv, hv), rng.uniform(15, 40))
                 for _ in range(rng.poisson(hu * hv / 6000) + 1)]
    for q, r in clearings:
        if rng.random() < 0.2:
            _pond(sc, q, r * 0.6)
        else:
            sc.poly(_blob(rng, q, r), pal["lawn_dry"], VEG, LAWN)
    if rng.random() < 0.6:
        pts = np.array([c - eu * hu + ev * rng.uniform(-hv, hv), c + ev * rng.uniform(-hv, hv) * 0.5,
                        c + eu * hu + ev * rng.uniform(-hv, hv)])
        sc.line(_catmull_rom(pts), 3, _shade(pal["ground"][1], 0.85), LAND, SAND, busy=True)
    sc.sync_busy()
    for _ in range(int(hu * hv / 45)):
        p = c + eu * rng.uniform(-hu, hu) + ev * rng.uniform(-hv, hv)
        if any(np.linalg.norm(p - q) < r for q, r in clearings):
            continue
        _tree(sc, p[0], p[1], rng.uniform(5, 10))


def _fields(sc: _Scene, c, eu, ev, hu, hv):
    """Farmland (temperate) or bare desert land with tracks and scrub (arid)."""
    rng, pal = sc.rng, sc.pal
    if pal["arid"] and rng.random() < 0.7:
        _block_ground(sc, _rect(c, eu, 2 * hu, 2 * hv), _jitter(rng, pal["ground"][2], 8), LAND, SAND)
        for _ in range(rng.poisson(2)):
            pts = np.array([c + eu * rng.uniform(-hu, hu) - ev * hv, c + eu * rng.uniform(-hu, hu) * 0.5,
                            c + eu * rng.uniform(-hu, hu) + ev * hv])
            sc.line(_catmull_rom(pts), 1.5, _shade(pal["ground"][1], 0.9), LAND, SAND)
        sc.sync_busy()
        for _ in range(rng.poisson(hu * hv / 500)):
            p = c + eu * rng.uniform(-hu, hu) + ev * rng.uniform(-hv, hv)
            _tree(sc, p[0], p[1], rng.uniform(1.5, 3.5), 2.0)
        return
    # parcels split along the long side, each with its own crop and furrow direction
    n = int(rng.integers(2, 6))
    cuts = np.sort(rng.uniform(-hu, hu, n - 1))
    edges = np.concatenate([[-hu], cuts, [hu]])
    for a, b in zip(edges[:-1], edges[1:]):
        pc = c + eu * (a + b) / 2
        col = _jitter(rng, pal["fields"][rng.integers(len(pal["fields"]))], 10)
        _block_ground(sc, _rect(pc, eu, b - a - 2, 2 * hv - 2), col, VEG, FIELD)
        d = eu if rng.random() < 0.5 else ev
        o = np.array([-d[1], d[0]])
        span = max(b - a, 2 * hv)
        stripe = rng.uniform(2.5, 5)
        for s in np.arange(-span / 2, span / 2, stripe):
            p = pc + o * s
            # furrows clipped to the parcel by construction of the rectangle's half-sizes
            ext = (b - a) / 2 if d is eu else hv
            q = p - d * ext, p + d * ext
            if abs(s) <= ((hv if d is eu else (b - a) / 2) - 2):
                sc.line(q, stripe * 0.4, _shade(col, 0.88))
    sc.sync_busy()
    # a hedgerow along one edge
    if rng.random() < 0.6:
        side = rng.choice([-1, 1])
        for s in np.arange(-hu, hu, rng.uniform(8, 14)):
            p = c + eu * s + ev * side * (hv - 3)
            _tree(sc, p[0], p[1], rng.uniform(4, 7))


def _blob(rng, c, r, extra=0.0, rad=None) -> np.ndarray:
    """An irregular closed outline about radius r (smooth random harmonics)."""
    ang = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    if rad is None:
        rad = r * (1 + sum(rng.normal(0, 0.14 / k) * np.cos(k * ang + rng.uniform(0, 6.3)) for k in range(1, 5)))
    return np.stack([c[0] + (rad + extra) * np.cos(ang), c[1] + (rad + extra) * np.sin(ang)], 1)


def _pond(sc: _Scene, c, r):
    rng, pal = sc.rng, sc.pal
    ang = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    rad = r * (1 + sum(rng.normal(0, 0.12 / k) * np.cos(k * ang + rng.uniform(0, 6.3)) for k in range(1, 5)))
    pts = _blob(rng, c, r, rad=rad)
    shore = _blob(rng, c, r, 4.0, rad=rad)
    sc.poly(shore, pal["shore"], LAND, SAND, busy=True)
    sc.poly(pts, pal["water"], WATER, WATER_M, busy=True)


FILLERS = {"houses": _houses, "apartments": _apartments, "industrial": _industrial, "park": _park,
           "woods": _woods, "fields": _fields}


def _land_use(rng, urban: float, green: float, arid: bool) -> str:
    """Land use of a block from the smooth zoning fields at its centre (a little chance on top),
    so that neighbouring blocks tend to share it and districts span several areas."""
    urban += rng.normal(0, 0.15)
    if urban > 0.9:
        return "industrial" if green < -0.5 else "apartments"
    if urban > -0.2:
        return "park" if green > 1.1 else "houses"
    if urban > -0.7:
        return "park" if green > 0.5 else "houses" if green > -0.3 else "fields"
    if not arid and green > 0.0:
        return "woods"
    return "fields"


# -------------------------------------------------------------------------------------------
def render_scene(seed: int, index: int, size: int = SCENE_PX) -> tuple[np.ndarray, np.ndarray]:
    """One scene: (RGB uint8 [size, size, 3], class ids uint8 [size, size])."""
    rng = np.random.default_rng([seed, index, 0x5A17])
    pal = _palette(rng)
    sc = _Scene(size, rng, pal)
    S = size
    Z = S // 10 + 1   # zoning fields at 10 px resolution: only sampled at points
    urban = _fbm(rng, Z, Z, (90, 30), (1.0, 0.3)) + rng.uniform(-0.4, 0.6)
    green = _fbm(rng, Z, Z, (60, 20), (1.0, 0.3))

    def field_at(f, p):
        x, y = int(np.clip(p[0] / 10, 0, Z - 1)), int(np.clip(p[1] / 10, 0, Z - 1))
        return float(f[y, x])

    # water first: roads may bridge it, nothing else is built on it
    sc.recording = []
    if rng.random() < 0.45:
        side = int(rng.integers(4))
        pts = np.array([_edge_point(rng, S, side), rng.uniform(0.25, 0.75, 2) * S,
                        _edge_point(rng, S, (side + 2) % 4)])
        curve = _catmull_rom(pts, 6)
        base = rng.uniform(40, 110)
        wob = 1 + 0.25 * np.sin(np.linspace(0, rng.uniform(3, 9), len(curve)) + rng.uniform(0, 6))
        for i, p in enumerate(curve):
            sc.ellipse(p, base * wob[i] / 2 + 7, pal["shore"], LAND, SAND, busy=True, busy_margin=6)
        for i, p in enumerate(curve):
            sc.ellipse(p, base * wob[i] / 2, pal["water"], WATER, WATER_M)
        # trees along the banks
        for i in range(0, len(curve), 3):
            if rng.random() < (0.25 if pal["arid"] else 0.6):
                p = curve[i]
                nrm = curve[min(i + 1, len(curve) - 1)] - curve[max(i - 1, 0)]
                nrm = np.array([-nrm[1], nrm[0]]) / (np.linalg.norm(nrm) + 1e-6)
                q = p + nrm * rng.choice([-1, 1]) * (base * wob[i] / 2 + rng.uniform(8, 18))
                sc.trees.append((q[0], q[1], rng.uniform(4, 9), rng.uniform(8, 14)))
    for _ in range(rng.poisson(0.5)):
        p = rng.uniform(0.1, 0.9, 2) * S
        _pond(sc, p, rng.uniform(25, 60))
    sc.sync_busy()

    # the street grid, in a frame (u, v) rotated by theta about the scene centre
    theta = rng.uniform(0, np.pi / 2)
    eu, ev = np.array([math.cos(theta), math.sin(theta)]), np.array([-math.sin(theta), math.cos(theta)])
    centre = np.array([S / 2, S / 2])
    D = S * 0.75

    def lines():
        pos, out = -D + rng.uniform(0, 150), []
        while pos < D:
            main = rng.random() < 0.22
            out.append((pos, rng.uniform(24, 32) if main else rng.uniform(14, 19), main))
            pos += rng.uniform(170, 320)
        return out

    ulines, vlines = lines(), lines()
    kerb = rng.uniform(3, 6) if (not pal["arid"] or rng.random() < 0.7) else 0.0
    P = lambda u, v: centre + eu * u + ev * v   # noqa: E731

    # segments: (fixed coordinate, from, to, width, main, along-u?) ; local segments drop out in the country
    segments, exists = [], {}
    for axis_lines, cross_lines, along_v in ((ulines, vlines, True), (vlines, ulines, False)):
        for i, (pos, w, main) in enumerate(axis_lines):
            for j in range(len(cross_lines) - 1):
                a, b = cross_lines[j][0], cross_lines[j + 1][0]
                mid = P(pos, (a + b) / 2) if along_v else P((a + b) / 2, pos)
                u_here = field_at(urban, mid)
                drop = 0.0 if main else (0.12 if u_here > -0.2 else 0.55 if u_here > -0.7 else 0.85)
                keep = rng.random() >= drop
                exists[(along_v, i, j)] = keep
                if keep:
                    a -= cross_lines[j][1] / 2
                    b += cross_lines[j + 1][1] / 2
                    p0, p1 = (P(pos, a), P(pos, b)) if along_v else (P(a, pos), P(b, pos))
                    segments.append((np.array([p0, p1]), w, main, along_v, pos))

    # curved arterials
    curves = []
    for _ in range(rng.choice([0, 1, 1, 2])):
        # gentle S-curves: control points along the chord, pushed sideways by at most 12% of it
        side = int(rng.integers(4))
        a, b = _edge_point(rng, S, side), _edge_point(rng, S, (side + rng.choice([1, 2, 2, 3])) % 4)
        chord = b - a
        perp = np.array([-chord[1], chord[0]])
        pts = np.array([a] + [a + chord * f + perp * rng.uniform(-0.12, 0.12) for f in (1 / 3, 2 / 3)] + [b])
        curves.append((_catmull_rom(pts, 4), rng.uniform(22, 30), True))

    roads = [(s[0], s[1], s[2]) for s in segments] + curves
    # kerbs and sidewalks under every road, then asphalt, then markings
    for pts, w, main in roads:
        if kerb:
            sc.line(pts, w + 2 * kerb, pal["concrete"], ROAD, CONCRETE, busy=True)
        else:
            sc.line(pts, w + 3, _shade(pal["asphalt"], 1.35), ROAD, SAND, busy=True)
    for pts, w, main in roads:
        sc.line(pts, w, pal["asphalt"], ROAD, ASPHALT, busy=True)
    sc.sync_busy()

    def crossing_skip(along_v, pos):
        cross = vlines if along_v else ulines

        def skip(p):
            rel = p - centre
            t = rel @ (ev if along_v else eu)
            return any(abs(t - q) < cw / 2 + 4 for q, cw, _ in cross)
        return skip

    for pts, w, main, along_v, pos in segments:
        _road_markings(sc, pts, w, main, crossing_skip(along_v, pos))
    for pts, w, main in curves:
        _road_markings(sc, pts, w, main)
    # zebra crossings at some crossings of main roads
    for i, (pu, wu, mu) in enumerate(ulines):
        for j, (pv, wv, mv) in enumerate(vlines):
            if (mu or mv) and rng.random() < 0.5:
                c = P(pu, pv)
                if 0 <= c[0] < S and 0 <= c[1] < S:
                    _zebra(sc, c + ev * (wv / 2 + 5), ev, wu)
                    _zebra(sc, c - ev * (wv / 2 + 5), ev, wu)
    for pts, w, main in roads:
        _cars_along(sc, pts, w, 2.2 if main else 0.8)
    sc.sync_busy()

    # blocks, then the recorded water and streets on top of their grounds
    streets, sc.recording = sc.recording, None
    for i in range(len(ulines) - 1):
        for j in range(len(vlines) - 1):
            u0, u1 = ulines[i][0], ulines[i + 1][0]
            v0, v1 = vlines[j][0], vlines[j + 1][0]
            inset = lambda line, present: (line[1] / 2 + kerb + 2) if present else 0.0   # noqa: E731
            iu0 = inset(ulines[i], exists.get((True, i, j), False))
            iu1 = inset(ulines[i + 1], exists.get((True, i + 1, j), False))
            iv0 = inset(vlines[j], exists.get((False, j, i), False))
            iv1 = inset(vlines[j + 1], exists.get((False, j + 1, i), False))
            a0, a1, b0, b1 = u0 + iu0, u1 - iu1, v0 + iv0, v1 - iv1
            c = P((a0 + a1) / 2, (b0 + b1) / 2)
            if not (-200 < c[0] < S + 200 and -200 < c[1] < S + 200):
                continue
            hu, hv = (a1 - a0) / 2, (b1 - b0) / 2
            use = _land_use(rng, field_at(urban, c), field_at(green, c), pal["arid"])
            FILLERS[use](sc, c, eu, ev, hu, hv)
            sc.sync_busy()
    sc.replay(streets)
    return _finish(sc)


@functools.lru_cache(maxsize=512)
def _crown(r2: int, variant: int) -> np.ndarray:
    """A lobed dome of radius r2 / 2 px (a tree crown's height above its edge), one of 6 shapes."""
    r = r2 / 2
    n = int(math.ceil(r)) + 1
    yy, xx = np.mgrid[-n:n + 1, -n:n + 1].astype(np.float32)
    ang = np.arctan2(yy, xx)
    rr = r * (1 + 0.12 * np.sin(3 * ang + variant) + 0.08 * np.sin(5 * ang + 2.1 * variant))
    q = 1 - (xx * xx + yy * yy) / (rr * rr)
    return np.sqrt(np.clip(q, 0, 1)) * r


@functools.lru_cache(maxsize=256)
def _palm(r2: int, variant: int) -> np.ndarray:
    r = r2 / 2
    n = int(math.ceil(r)) + 1
    yy, xx = np.mgrid[-n:n + 1, -n:n + 1].astype(np.float32)
    d = np.sqrt(xx * xx + yy * yy)
    star = r * (0.4 + 0.6 * np.abs(np.cos(3.5 * np.arctan2(yy, xx) + variant)))
    return np.clip(1 - d / star, 0, 1) * r * 0.6


def _stamp(dst_crown, dst_top, stamp, x, y, base):
    S = dst_crown.shape[0]
    n = stamp.shape[0] // 2
    xi, yi = int(round(x)), int(round(y))
    x0, y0, x1, y1 = xi - n, yi - n, xi + n + 1, yi + n + 1
    cx0, cy0, cx1, cy1 = max(x0, 0), max(y0, 0), min(x1, S), min(y1, S)
    if cx0 >= cx1 or cy0 >= cy1:
        return
    st = stamp[cy0 - y0:cy1 - y0, cx0 - x0:cx1 - x0]
    np.maximum(dst_crown[cy0:cy1, cx0:cx1], st, out=dst_crown[cy0:cy1, cx0:cx1])
    np.maximum(dst_top[cy0:cy1, cx0:cx1], (st + base) * (st > 0), out=dst_top[cy0:cy1, cx0:cx1])


def _finish(sc: _Scene) -> tuple[np.ndarray, np.ndarray]:
    rng, pal, S = sc.rng, sc.pal, sc.size
    # ground under everything: a blend of the scene's ground colours by smooth noise (its
    # features are >= 25 px, so it is made at quarter resolution and scaled up)
    g = np.array(pal["ground"], np.float32)
    q = S // 4 + 1
    n1, n2 = _fbm(rng, q, q, (75, 22, 6)), _fbm(rng, q, q, (40, 10))
    w1 = np.clip(0.5 + 0.35 * n1, 0, 1)[..., None]
    w2 = np.clip(0.6 * n2 - 0.4, 0, 1)[..., None]
    ground = (g[0] * (1 - w1) + g[1] * w1) * (1 - w2) + g[2] * w2
    ground = Image.fromarray(np.clip(ground, 0, 255).astype(np.uint8)).resize((S, S), Image.BICUBIC,
                                                                            box=(0, 0, S / 4, S / 4))

    # anti-aliased composite of the drawn layers over the ground
    layers = sc.rgba.resize((S, S), Image.BOX)   # box filter over the 2x canvas (premultiplied alpha)
    rgb = np.asarray(Image.alpha_composite(ground.convert("RGBA"), layers).convert("RGB"), np.float32)
    cls = np.asarray(sc.cls)[::SS, ::SS].copy()
    mat = np.asarray(sc.mat)[::SS, ::SS]
    cls[cls == 255] = LAND if pal["arid"] else VEG

    # material textures: fine grain and blotches
    fine = _grain(rng, S, S)
    blot = _fbm(rng, S, S, (60, 15), (1.0, 0.6))
    rgb *= (1 + _TEX[mat, 0] * fine + _TEX[mat, 1] * blot)[..., None]
    water = mat == WATER_M
    if water.any():   # deeper water is darker
        depth = np.asarray(Image.fromarray(water.astype(np.uint8) * 255).filter(ImageFilter.BoxBlur(14)),
                           np.float32) / 255
        rgb[water] *= (1 - 0.4 * depth[water])[:, None]

    # tree crowns: lobed domes shaded by the sun, with clumpy foliage
    height = np.asarray(sc.height, np.float32).copy()
    if sc.trees or sc.palms:
        crown = np.zeros((S, S), np.float32)
        top = np.zeros((S, S), np.float32)
        for k, (x, y, r, h) in enumerate(sc.trees):
            _stamp(crown, top, _crown(max(2, int(round(2 * r))), k % 6), x, y, h - r)
        for k, (x, y, r) in enumerate(sc.palms):
            _stamp(crown, top, _palm(max(2, int(round(2 * r))), k % 5), x, y, 14.0)
        on = crown > 0
        leaf = _noise(rng, S, S, 2.2) * 0.9 + fine * 0.5
        gy, gx = np.gradient(crown + 0.9 * leaf * on)
        gx, gy, lf, cr = gx[on], gy[on], leaf[on], crown[on]   # colour only the crown pixels
        lam = (gx * sc.sun[0] + gy * sc.sun[1]) / np.sqrt(1 + gx * gx + gy * gy)
        cover = np.clip(cr * 1.5, 0, 1)[:, None]
        tint = (1 + 0.10 * _noise(rng, S, S, 14) + 0.08 * _noise(rng, S, S, 80))[on][:, None]
        shade = np.clip(0.8 + 0.6 * lam + 0.08 * lf, 0.3, 1.5)[:, None]
        tree_rgb = np.array(pal["tree"], np.float32) * tint * shade
        rgb[on] = rgb[on] * (1 - cover) + tree_rgb * cover
        cls[crown > 0.5] = VEG
        height = np.maximum(height, top)

    # cast shadows from one sun: march towards the sun over a half-resolution height map
    h2 = height[: S // 2 * 2, : S // 2 * 2].reshape(S // 2, 2, S // 2, 2).max((1, 3)) / 2
    shadow = np.zeros(h2.shape, bool)
    sx, sy = sc.sun
    tan_e = pal["tan_elev"]
    H2, W2 = h2.shape
    for k in range(1, int(h2.max() / tan_e) + 2 if h2.max() > 0 else 1):
        dx, dy = int(round(k * sx)), int(round(k * sy))
        ys, yd = (slice(dy, H2), slice(0, H2 - dy)) if dy >= 0 else (slice(0, H2 + dy), slice(-dy, H2))
        xs, xd = (slice(dx, W2), slice(0, W2 - dx)) if dx >= 0 else (slice(0, W2 + dx), slice(-dx, W2))
        shadow[yd, xd] |= h2[ys, xs] - k * tan_e > h2[yd, xd] + 0.3
    sh = Image.fromarray(shadow.astype(np.uint8) * 255).resize((S, S), Image.BILINEAR).filter(ImageFilter.GaussianBlur(0.7))
    sh = (np.asarray(sh, np.float32) / 255)[..., None]
    rgb *= 1 - sh * (1 - np.array([0.40, 0.44, 0.54], np.float32))

    # large-scale tone: brightness and colour cast drift slowly over the scene (terrain, sensor)
    q = S // 8 + 1
    drift = [np.asarray(Image.fromarray(1 + a * _noise(rng, q, q, 50), "F").resize((S, S), Image.BILINEAR))
             for a in (0.03, 0.03, 0.03)]
    tone = 1 + 0.07 * _noise(rng, q, q, 60)
    tone = np.asarray(Image.fromarray(tone.astype(np.float32), "F").resize((S, S), Image.BILINEAR))
    rgb *= np.stack(drift, -1) * tone[..., None]

    # the camera: haze, exposure and white balance, muted colours, a touch of blur, sensor noise
    ha = pal["haze_amount"]
    rgb = rgb * (pal["gain"] * (1 - ha)) + pal["gain"] * np.array(pal["haze"], np.float32) * ha
    img = Image.fromarray(np.clip(rgb + 0.5, 0, 255).astype(np.uint8))
    img = ImageEnhance.Color(img).enhance(pal["saturation"]).filter(ImageFilter.GaussianBlur(0.55))
    out = np.asarray(img, np.float32) + (fine * 0.6 + rng.standard_normal((S, S), np.float32) * 1.4)[..., None]
    return np.clip(out + 0.5, 0, 255).astype(np.uint8), cls
