"""Importers: each lists the source images of one layout and says how to decode its masks.

The rest (cutting, filtering, resizing, splitting, game lists, writing) is `prepare.build_dataset`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

from model.data.prepare import ImportFailed, SourceImage, SourceInfo

IMAGE_EXTS = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp")

# ---------------------------------------------------------------------------------------------
# Dubai: Humans in the Loop "Semantic segmentation of aerial imagery" (CC0)
# Colours are those present in the masks (the circulating classes.json does not match them).
DUBAI_CLASSES = ["building", "land", "road", "vegetation", "water", "unlabeled"]
DUBAI_COLOURS = {
    (0x3C, 0x10, 0x98): 0,  # building
    (0x84, 0x29, 0xF6): 1,  # land
    (0x6E, 0xC1, 0xE4): 2,  # road
    (0xFE, 0xDD, 0x3A): 3,  # vegetation
    (0xE2, 0xA9, 0x29): 4,  # water
    (0x9B, 0x9B, 0x9B): 5,  # unlabeled
    (0x00, 0x00, 0x00): 5,  # unlabeled (present in the masks, undocumented)
}


def decode_colour_mask(im: Image.Image, path: Path, colours: dict = DUBAI_COLOURS) -> np.ndarray:
    rgb = np.asarray(im.convert("RGB"))   # palette PNGs (tiles 2 and 4) become RGB first
    code = (rgb[..., 0].astype(np.int32) << 16) | (rgb[..., 1].astype(np.int32) << 8) | rgb[..., 2]
    out = np.full(code.shape, 255, np.uint8)
    for (r, g, b), cls in colours.items():
        out[code == ((r << 16) | (g << 8) | b)] = cls
    if (out == 255).any():
        bad = np.unique(code[out == 255])[:5]
        raise ImportFailed(f"{path}: mask has colours that are not in the class table: "
                           + ", ".join(f"#{c:06X}" for c in bad))
    return out


def dubai(root: Path) -> tuple[list[SourceImage], SourceInfo]:
    root = Path(root)
    _require_dir(root)
    tiles = sorted(p for p in root.iterdir() if p.is_dir() and (p / "images").is_dir())
    if not tiles:
        raise ImportFailed(f"{root}: unknown layout for dubai: expected 'Tile N/images/*.jpg' and "
                           f"'Tile N/masks/*.png' folders")
    sources = []
    for tile in tiles:
        for img in sorted(_images(tile / "images")):
            mask = tile / "masks" / (img.stem + ".png")
            if not mask.exists():
                raise ImportFailed(f"{img}: no mask {mask}")
            sources.append(SourceImage(img.relative_to(root).as_posix(), img, mask))
    info = SourceInfo("dubai", root.name, "CC0 1.0 (public domain)",
                      "Humans in the Loop / Mohammed Bin Rashid Space Centre",
                      DUBAI_CLASSES, 0, decode_colour_mask)
    return sources, info


# ---------------------------------------------------------------------------------------------
# Massachusetts Buildings (Mnih, 2013): Kaggle PNG, Kaggle TIFF, or the Toronto layout.
MASS_CLASSES = ["background", "building"]
MASS_SPLITS = {"train": "train", "val": "val", "valid": "val", "test": "test"}


def decode_binary_mask(im: Image.Image, path: Path) -> np.ndarray:
    a = np.asarray(im.convert("L") if im.mode not in ("L", "1", "I;16", "I") else im)
    if a.ndim == 3:
        a = a[..., 0]
    values = np.unique(a)
    if values.max(initial=0) > 1:
        return (a > 127).astype(np.uint8) if a.dtype == np.uint8 else (a > a.max() / 2).astype(np.uint8)
    return a.astype(np.uint8)


def massachusetts(root: Path) -> tuple[list[SourceImage], SourceInfo]:
    root = Path(root)
    _require_dir(root)
    layouts = []
    for base in (root, root / "png", root / "tiff"):
        if any((base / s).is_dir() and (base / f"{s}_labels").is_dir() for s in ("train", "val", "test")):
            layouts.append(("kaggle", base))
    for base in (root, root / "mass_buildings"):
        if any((base / s / "sat").is_dir() for s in ("train", "valid", "test")):
            layouts.append(("toronto", base))
    if not layouts:
        raise ImportFailed(f"{root}: unknown layout for massachusetts: expected png/{{train,val,test}} "
                           f"with *_labels, tiff/{{train,val,test}} with *_labels, or "
                           f"mass_buildings/{{train,valid,test}}/{{sat,map}}")
    kind, base = layouts[0]
    sources = []
    for split_dir, split in MASS_SPLITS.items():
        if kind == "kaggle":
            img_dir, lab_dir = base / split_dir, base / f"{split_dir}_labels"
        else:
            img_dir, lab_dir = base / split_dir / "sat", base / split_dir / "map"
        if not img_dir.is_dir():
            continue
        labels = {p.stem: p for p in _images(lab_dir)} if lab_dir.is_dir() else {}
        for img in sorted(_images(img_dir)):
            mask = labels.get(img.stem)
            if lab_dir.is_dir() and mask is None:
                raise ImportFailed(f"{img}: no building label in {lab_dir}")
            sources.append(SourceImage(img.relative_to(root).as_posix(), img, mask, split, 1.0))
    info = SourceInfo("massachusetts", root.name, "research use (Mnih 2013); imagery MassGIS, labels OpenStreetMap",
                      "Volodymyr Mnih, Machine Learning for Aerial Image Labeling (2013)",
                      MASS_CLASSES, 1, decode_binary_mask if all(s.mask for s in sources) else None, 1.0)
    return sources, info


# ---------------------------------------------------------------------------------------------
# Any folder of RGB images, masks optional (a parallel folder of same-named binary masks).
def folder(root: Path, masks: Path | None = None, metres_per_px: float | None = None,
           licence: str = "unknown (user-supplied imagery)", credit: str = "") -> tuple[list[SourceImage], SourceInfo]:
    root = Path(root)
    _require_dir(root)
    imgs = sorted(p for p in root.rglob("*") if p.is_file() and p.suffix.lower() in IMAGE_EXTS
                  and (masks is None or Path(masks).resolve() not in p.resolve().parents))
    if masks is not None:
        _require_dir(Path(masks))
        by_stem = {p.stem: p for p in _images(Path(masks))}
    sources = []
    for img in imgs:
        mask = None
        if masks is not None:
            mask = by_stem.get(img.stem)
            if mask is None:
                raise ImportFailed(f"{img}: no mask named {img.stem}.* in {masks}")
        sources.append(SourceImage(img.relative_to(root).as_posix(), img, mask, None, metres_per_px))
    if not sources:
        raise ImportFailed(f"no images found in {root} (looked for {', '.join(IMAGE_EXTS)})")
    info = SourceInfo("folder", root.name, licence, credit, MASS_CLASSES if masks else [],
                      1 if masks else None, decode_binary_mask if masks else None, metres_per_px)
    return sources, info


def _images(d: Path) -> list[Path]:
    return [p for p in d.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTS]


def _require_dir(p: Path) -> None:
    if not p.exists():
        raise ImportFailed(f"{p}: no such folder")
    if not p.is_dir():
        raise ImportFailed(f"{p}: not a folder")
    if not any(p.iterdir()):
        raise ImportFailed(f"{p}: the folder is empty")
