"""The one import pipeline: source images -> search areas -> split -> game lists -> dataset folder.

Every importer (Dubai, Massachusetts, any folder, the synthetic default) only lists its source
images and says how to decode their masks; this module does the rest the same way for all.

Resumable and atomic: work happens in `.<name>.partial` beside the output, one part file per
source image; an interrupted import is resumed by running the same command again, a failed
one removes its partial folder, and the output folder appears only when everything is written.
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import shutil
import sys
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from PIL import Image, UnidentifiedImageError
from tqdm import tqdm

import model
from model.data.areas import (ORIGINAL_RULE_WHITE_PX, AreaParams, area_boxes, preprocessing_text, pure_white_count,
                              sha256_array, to_area, to_area_mask, worst_patch_nodata)
from model.data.dataset import FORMAT_VERSION, SPLITS
from model.data.games import draw_games, games_to_csv
from model.rules import Grid
from model.io import atomic_write_text

Image.MAX_IMAGE_PIXELS = 400_000_000  # large orthophoto tiles are legitimate input


class ImportFailed(ValueError):
    """An import that cannot go on; the message names the file or folder at fault."""


@dataclass
class SourceImage:
    rel: str                      # path relative to the import root (posix), used in ids
    image: Path | None            # None for an in-memory source (see `render`)
    mask: Path | None = None
    split: str | None = None      # the source's own split, if it has one
    metres_per_px: float | None = None
    # An in-memory source (the synthetic default): returns (RGB uint8 HxWx3, class ids uint8 HxW).
    # It must be deterministic: the same call gives the same arrays (resume and hashes rely on it).
    render: Callable[[], tuple[np.ndarray, np.ndarray | None]] | None = None

    def has_mask(self, info: "SourceInfo") -> bool:
        if self.render is not None:
            return True
        return self.mask is not None and info.decode_mask is not None


MaskDecoder = Callable[[Image.Image, Path], np.ndarray]


@dataclass
class SourceInfo:
    kind: str
    root: str                     # the folder's name as given (no absolute paths: outputs stay identical)
    licence: str
    credit: str
    classes: list[str] = field(default_factory=list)
    building_class: int | None = None
    decode_mask: MaskDecoder | None = None
    metres_per_px: float | None = None
    provenance: dict = field(default_factory=dict)   # e.g. generator seed and version (into the manifest)


@dataclass(frozen=True)
class ImportOptions:
    world: float = 500.0          # area side, in source pixels or metres (see units)
    units: str = "px"             # "px" or "m" (needs the ground resolution)
    area_px: int = 256
    border: int = 2               # 0: the work's direct resize to area_px (`--resize direct`)
    max_nodata_per_patch: float = 0.5
    seed: int = 0
    fractions: tuple[float, float, float] = (0.70, 0.15, 0.15)
    single_split: str | None = None   # put the whole import into one split (e.g. a held-out test set)
    grid_rows: int = 5
    grid_cols: int = 5
    patch: int = 48
    gap: int = 4

    def __post_init__(self) -> None:
        # The options are hashed into the dataset's hash: 700 and 700.0 must name one dataset.
        object.__setattr__(self, "world", float(self.world))
        object.__setattr__(self, "max_nodata_per_patch", float(self.max_nodata_per_patch))
        object.__setattr__(self, "fractions", tuple(float(f) for f in self.fractions))

    def validate(self) -> None:
        if self.units not in ("px", "m"):
            raise ImportFailed(f"units must be 'px' or 'm', not {self.units!r}")
        if self.world <= 0:
            raise ImportFailed(f"area size must be positive, got {self.world}")
        if self.single_split is not None and self.single_split not in SPLITS:
            raise ImportFailed(f"unknown split {self.single_split!r}: splits are {', '.join(SPLITS)}")
        if len(self.fractions) != 3 or any(f < 0 for f in self.fractions) or abs(sum(self.fractions) - 1) > 1e-6:
            raise ImportFailed(f"split fractions must be three non-negative numbers summing to 1, got {self.fractions}")
        if not 0 <= self.max_nodata_per_patch <= 1:
            raise ImportFailed(f"max no-data per patch must lie in [0, 1], got {self.max_nodata_per_patch}")
        self.grid  # raises on a grid that does not fit

    @property
    def grid(self) -> Grid:
        try:
            return Grid(self.grid_rows, self.grid_cols, self.patch, self.gap, self.area_px)
        except ValueError as e:
            raise ImportFailed(str(e)) from None

    def world_px(self, src: SourceImage) -> int:
        if self.units == "px":
            return int(round(self.world))
        if not src.metres_per_px:
            raise ImportFailed(f"{src.image}: area size is in metres but the ground resolution is unknown "
                               f"(give it, or give the area size in pixels)")
        return int(round(self.world / src.metres_per_px))


def read_rgb(path: Path) -> np.ndarray:
    try:
        with Image.open(path) as im:
            im.load()
            return np.asarray(im.convert("RGB"))
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as e:
        raise ImportFailed(f"{path}: cannot read image ({e})") from None


def read_mask(src: SourceImage, info: SourceInfo, shape: tuple[int, int]) -> np.ndarray:
    try:
        with Image.open(src.mask) as im:
            im.load()
            if im.size != (shape[1], shape[0]):
                raise ImportFailed(f"{src.mask}: mask is {im.size[0]}x{im.size[1]} but image "
                                   f"{src.image} is {shape[1]}x{shape[0]}")
            return info.decode_mask(im, src.mask)
    except (UnidentifiedImageError, OSError, SyntaxError) as e:
        raise ImportFailed(f"{src.mask}: cannot read mask ({e})") from None


def slug(rel: str) -> str:
    stem = rel.rsplit(".", 1)[0] if "." in rel.rsplit("/", 1)[-1] else rel
    out = "".join(ch.lower() if ch.isalnum() else "-" for ch in stem)
    while "--" in out:
        out = out.replace("--", "-")
    return out.strip("-")


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _cut_source(src: SourceImage, info: SourceInfo, opt: ImportOptions) -> dict:
    """All kept areas of one source image, with provenance and the no-data decisions."""
    if src.render is not None:
        img, mask = src.render()
        hashes = {"source_sha256": sha256_array(img), "mask_sha256": sha256_array(mask) if mask is not None else None}
    else:
        img = read_rgb(src.image)
        mask = read_mask(src, info, img.shape[:2]) if src.mask is not None else None
        hashes = {"source_sha256": file_sha256(src.image),
                  "mask_sha256": file_sha256(src.mask) if src.mask is not None else None}
    ap = AreaParams(opt.world_px(src), opt.area_px, opt.border, opt.max_nodata_per_patch)
    grid = opt.grid
    areas, masks, meta, dropped = [], [], [], []
    for (x, y, w, h) in area_boxes(img.shape[1], img.shape[0], ap.world_px):
        crop = img[y:y + h, x:x + w]
        worst = worst_patch_nodata(crop, grid, ap)
        white = pure_white_count(crop)
        if worst > ap.max_nodata_per_patch:
            dropped.append({"box_xywh": [x, y, w, h], "worst_patch_nodata": round(worst, 4), "pure_white_px": white})
            continue
        area = to_area(crop, ap)
        areas.append(area)
        entry = {"id": f"{slug(src.rel)}_x{x}_y{y}", "source": src.rel, "box_xywh": [x, y, w, h],
                 "area_sha256": sha256_array(area), "worst_patch_nodata": round(worst, 4), "pure_white_px": white}
        if mask is not None:
            m = to_area_mask(mask[y:y + h, x:x + w], ap)
            masks.append(m)
            entry["mask_sha256"] = sha256_array(m)
        meta.append(entry)
    return {"areas": areas, "masks": masks, "meta": meta, "dropped": dropped,
            "size_wh": [img.shape[1], img.shape[0]], "world_px": ap.world_px, **hashes}


@contextmanager
def _one_torch_thread():
    """Areas are small tensors: one thread is about as fast as two on an idle machine and about
    3x faster on a busy one (OpenMP threads waiting for each other; measured on the Dubai import).
    The results are bit-identical either way."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


def _assign_splits(sources: list[SourceImage], opt: ImportOptions) -> list[str]:
    if opt.single_split:
        return [opt.single_split] * len(sources)
    if all(s.split for s in sources):
        return [s.split for s in sources]   # the source's published split wins
    order = list(range(len(sources)))
    random.Random(opt.seed).shuffle(order)
    n = len(sources)
    n_train = int(round(opt.fractions[0] * n))
    n_val = min(n - n_train, int(round(opt.fractions[1] * n)))
    split = [""] * n
    for rank, i in enumerate(order):
        split[i] = "train" if rank < n_train else "val" if rank < n_train + n_val else "test"
    return split


def build_dataset(out: Path, name: str, sources: list[SourceImage], info: SourceInfo,
                  opt: ImportOptions = ImportOptions(), overwrite: bool = False,
                  progress: bool = True) -> Path:
    opt.validate()
    out = Path(out)
    if not sources:
        raise ImportFailed(f"no images found in {info.root}")
    if out.exists() and not overwrite:
        raise ImportFailed(f"{out} already exists (pass --overwrite to replace it)")
    sources = sorted(sources, key=lambda s: s.rel)
    if len({s.rel for s in sources}) != len(sources):
        raise ImportFailed(f"{info.root}: two source images share a path")

    partial = out.with_name(f".{out.name}.partial")
    job = {"name": name, "kind": info.kind, "options": asdict(opt), "sources": [s.rel for s in sources],
           "provenance": info.provenance, "code_version": model.__version__}
    job = json.loads(json.dumps(job, sort_keys=True))   # as it reads back (tuples become lists)
    job_file = partial / "job.json"
    if partial.exists() and (not job_file.exists() or json.loads(job_file.read_text()) != job):
        shutil.rmtree(partial)   # a different import was interrupted here: start afresh
    (partial / "parts").mkdir(parents=True, exist_ok=True)
    atomic_write_text(job_file, json.dumps(job, sort_keys=True))

    try:
        bar = tqdm(sources, desc=f"import {name}", unit="image", disable=not progress, file=sys.stderr)
        with _one_torch_thread():
            _cut_all(bar, partial, info, opt)
        _assemble(partial, out, name, sources, info, opt)
    except KeyboardInterrupt:
        print(f"\ninterrupted: run the same command again to resume from {partial}", file=sys.stderr)
        raise
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise
    return out


def _cut_all(sources, partial: Path, info: SourceInfo, opt: ImportOptions) -> None:
    """One part file per source image; parts written before an interruption are kept."""
    for i, src in enumerate(sources):
        part = partial / "parts" / f"{i:05d}.npz"
        if part.exists():
            continue   # done before an interruption
        r = _cut_source(src, info, opt)
        tmp = part.with_suffix(".tmp.npz")
        np.savez(tmp, areas=np.stack(r["areas"]) if r["areas"] else np.zeros((0, 3, opt.area_px, opt.area_px), np.float32),
                 masks=np.stack(r["masks"]) if r["masks"] else np.zeros((0, opt.area_px, opt.area_px), np.uint8),
                 meta=np.array(json.dumps({k: r[k] for k in ("meta", "dropped", "size_wh", "world_px",
                                                             "source_sha256", "mask_sha256")})))
        os.replace(tmp, part)


def _assemble(partial: Path, out: Path, name: str, sources: list[SourceImage], info: SourceInfo,
              opt: ImportOptions) -> None:
    splits = _assign_splits(sources, opt)
    parts = []
    for i in range(len(sources)):
        with np.load(partial / "parts" / f"{i:05d}.npz") as z:
            parts.append((json.loads(str(z["meta"])), z["masks"].shape[0] > 0))
    n = sum(len(p[0]["meta"]) for p in parts)
    if n == 0:
        raise ImportFailed(f"{info.root}: no search areas left (images smaller than the area size, "
                           f"or every area dropped as no-data)")
    has_masks = all(s.has_mask(info) for s in sources)

    final = partial / "dataset"
    shutil.rmtree(final, ignore_errors=True)
    (final / "games").mkdir(parents=True)
    A = opt.area_px
    areas = np.lib.format.open_memmap(final / "areas.npy", mode="w+", dtype=np.float32, shape=(n, 3, A, A))
    masks = (np.lib.format.open_memmap(final / "masks.npy", mode="w+", dtype=np.uint8, shape=(n, A, A))
             if has_masks else None)
    entries, per_source, k = [], [], 0
    for i, src in enumerate(sources):
        meta = parts[i][0]
        with np.load(partial / "parts" / f"{i:05d}.npz") as z:
            m = len(meta["meta"])
            areas[k:k + m] = z["areas"]
            if masks is not None:
                masks[k:k + m] = z["masks"]
        for e in meta["meta"]:
            entries.append({**e, "index": len(entries), "split": splits[i]})
        k += m
        per_source.append({"source": src.rel, "source_sha256": meta["source_sha256"],
                           "mask": Path(src.mask).name if src.mask else "generated" if meta["mask_sha256"] else None,
                           "mask_sha256": meta["mask_sha256"],
                           "size_wh": meta["size_wh"], "world_px": meta["world_px"], "split": splits[i],
                           "areas_kept": len(meta["meta"]), "areas_dropped": meta["dropped"]})
    areas.flush()
    del areas
    if masks is not None:
        masks.flush()
        del masks

    grid = opt.grid
    games_text = {}
    for split in SPLITS:
        ids = [e["id"] for e in entries if e["split"] == split]
        if ids:
            games_text[split] = games_to_csv(draw_games(ids, grid, seed=f"{opt.seed}:{split}"))
            (final / "games" / f"{split}.csv").write_text(games_text[split])

    considered = sum(p["areas_kept"] + len(p["areas_dropped"]) for p in per_source)
    dropped = considered - n
    content = json.dumps([[e["id"], e["split"], e["area_sha256"], e.get("mask_sha256")] for e in entries]
                         + [games_text, asdict(opt)], sort_keys=True)
    manifest = {
        "format_version": FORMAT_VERSION,
        "name": name,
        "dataset_hash": hashlib.sha256(content.encode()).hexdigest(),
        "code_version": model.__version__,
        "source": {"kind": info.kind, "root": info.root, "licence": info.licence, "credit": info.credit,
                   "metres_per_px": info.metres_per_px, **info.provenance},
        "options": asdict(opt),
        "grid": {"rows": grid.rows, "cols": grid.cols, "patch": grid.patch, "gap": grid.gap, "area_px": grid.area_px},
        "preprocessing": preprocessing_text(opt.border),
        "classes": info.classes,
        "building_class": info.building_class,
        "has_masks": has_masks,
        "filter": {"rule": f"drop an area if any {grid.rows}x{grid.cols} grid patch has more than "
                           f"{opt.max_nodata_per_patch:.0%} no-data pixels (inside 5x5 blocks of exact white "
                           f"or exact black)",
                   "considered": considered, "dropped": dropped, "kept": n,
                   # for comparison: areas the original code's rule (>= 100 pure-white px) would drop
                   "original_rule_drops": sum(a["pure_white_px"] >= ORIGINAL_RULE_WHITE_PX
                                              for a in entries + [d for p in per_source for d in p["areas_dropped"]])},
        "counts": {s: {"areas": sum(e["split"] == s for e in entries),
                       "sources": sum(p["split"] == s for p in per_source)} for s in SPLITS},
        "sources": per_source,
        "areas": entries,
    }
    atomic_write_text(final / "manifest.json", json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    if out.exists():
        old = out.with_name(f".{out.name}.old")
        shutil.rmtree(old, ignore_errors=True)
        os.replace(out, old)
        os.replace(final, out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(final, out)
    shutil.rmtree(partial, ignore_errors=True)
