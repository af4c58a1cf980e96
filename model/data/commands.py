"""`airloc data ...`: import real imagery, generate the embedded default, describe a dataset."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from model.paths import datasets_dir, resolve_dataset


def _import_options(a: argparse.Namespace):
    from model.data.areas import border_for
    from model.data.prepare import ImportOptions

    try:
        border = border_for(a.resize, a.border)
    except ValueError as e:
        raise ValueError(f"--resize {a.resize} --border {a.border}: {e}") from None
    return ImportOptions(world=a.area_size, units=a.units, area_px=a.area_px, border=border,
                         max_nodata_per_patch=a.max_nodata, seed=a.seed,
                         fractions=tuple(a.fractions), single_split=a.split,
                         grid_rows=a.grid, grid_cols=a.grid, patch=a.patch, gap=a.gap)


def cmd_import(a: argparse.Namespace) -> int:
    from model.data import importers
    from model.data.prepare import build_dataset

    src = Path(a.path)
    if a.kind == "dubai":
        sources, info = importers.dubai(src)
    elif a.kind == "massachusetts":
        sources, info = importers.massachusetts(src)
    else:
        sources, info = importers.folder(src, Path(a.masks) if a.masks else None, a.metres_per_px,
                                         a.licence, a.credit)
    name = a.name or a.kind
    out = Path(a.out) if a.out else datasets_dir() / name
    build_dataset(out, name, sources, info, _import_options(a), overwrite=a.overwrite, progress=not a.quiet)
    print_info(out)
    return 0


def _sources(kind: str, path: Path):
    from model.data import importers

    if kind == "dubai":
        return importers.dubai(path)
    if kind == "massachusetts":
        return importers.massachusetts(path)
    return importers.folder(path, None)


def cmd_border_leak(a: argparse.Namespace) -> int:
    import numpy as np

    from model.data.border_leak import border_leak, markdown
    from model.data.prepare import read_rgb
    from model.rules import Grid

    sources, _ = _sources(a.kind, Path(a.path))
    sources = sorted((s for s in sources if s.image is not None), key=lambda s: s.rel)
    if a.images:   # spread evenly over the sorted list
        sources = [sources[i] for i in sorted({int(j) for j in np.linspace(0, len(sources) - 1, a.images)})]
    images = [read_rgb(s.image) for s in sources]
    res = border_leak(images, Grid(), world_px=int(a.area_size))
    if a.json:
        print(json.dumps({"images": [s.rel for s in sources], **{k: v.to_dict() for k, v in res.items()}}, indent=1))
    else:
        print(markdown(res, f"{len(images)} {a.kind} images ({a.path}), {int(a.area_size)} px squares"), end="")
    return 0


def cmd_synth(a: argparse.Namespace) -> int:
    from model.data import synth

    out = Path(a.out) if a.out else datasets_dir() / "synth"
    synth.generate(out, seed=a.seed, images=a.images, size=a.size, overwrite=a.overwrite,
                   progress=not a.quiet, workers=a.workers)
    print_info(out)
    return 0


def print_info(path: Path, as_json: bool = False) -> None:
    from model.data.dataset import SPLITS, PreparedDataset

    ds = PreparedDataset.open(path)
    m = ds.manifest
    per = {}
    for s in SPLITS:
        games = ds.listed_games(s)
        per[s] = {"areas": m["counts"][s]["areas"], "sources": m["counts"][s]["sources"], "games": len(games),
                  "by_difficulty": {d: sum(g.difficulty == d for g in games) for d in range(1, ds.grid.max_distance + 1)}}
    if as_json:
        print(json.dumps({"name": ds.name, "path": str(path), "hash": ds.hash, "splits": per,
                          "filter": m["filter"], "grid": m["grid"]}, indent=1))
        return
    g = m["grid"]
    print(f"dataset {ds.name!r} at {path}")
    print(f"  source: {m['source']['kind']} ({m['source']['root']}); licence: {m['source']['licence']}")
    print(f"  hash {ds.hash[:16]}  grid {g['rows']}x{g['cols']} of {g['patch']} px, gap {g['gap']}, area {g['area_px']} px")
    f = m["filter"]
    print(f"  areas: {f['kept']} kept of {f['considered']} ({f['dropped']} dropped: {f['rule']})")
    if "original_rule_drops" in f:
        print(f"  (the original code's rule, >= 100 pure-white px per area, would drop {f['original_rule_drops']})")
    print(f"  masks: {', '.join(m['classes']) if m['has_masks'] else 'none'}")
    ds_ = list(range(1, ds.grid.max_distance + 1))
    print(f"  {'split':<6} {'sources':>7} {'areas':>6} {'games':>6}  " + " ".join(f"d={d:<3}" for d in ds_))
    for s in SPLITS:
        p = per[s]
        print(f"  {s:<6} {p['sources']:>7} {p['areas']:>6} {p['games']:>6}  "
              + " ".join(f"{p['by_difficulty'][d]:<5}" for d in ds_))


def cmd_info(a: argparse.Namespace) -> int:
    print_info(resolve_dataset(a.dataset), a.json)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("data", help="import imagery, generate the embedded default, describe datasets")
    dsub = p.add_subparsers(dest="data_cmd", required=True)

    imp = dsub.add_parser("import", help="turn source imagery into a prepared dataset")
    imp.add_argument("kind", choices=["dubai", "massachusetts", "folder"], help="source layout")
    imp.add_argument("path", help="folder holding the source imagery")
    imp.add_argument("--out", help="output folder (default: datasets/NAME)")
    imp.add_argument("--name", help="dataset name (default: the layout's name)")
    imp.add_argument("--overwrite", action="store_true", help="replace an existing dataset")
    imp.add_argument("--area-size", type=float, default=500.0, help="search area side (default 500)")
    imp.add_argument("--units", choices=["px", "m"], default="px",
                     help="units of --area-size: source pixels or metres (needs the resolution)")
    imp.add_argument("--area-px", type=int, default=256, help="prepared area side in px (default 256)")
    imp.add_argument("--border", type=int, default=None, help="px trimmed on each side after resizing (default 2)")
    imp.add_argument("--resize", choices=["crop", "direct"], default="crop",
                     help="crop (default): resize to area-px + 2*border, then centre crop, so no patch touches a "
                          "resize border; direct: the work's direct resize to area-px (500 -> 256, the same as "
                          "--border 0), whose edge patches show the resize border (docs/results/appendix-a.md)")
    imp.add_argument("--max-nodata", type=float, default=0.5,
                     help="drop an area if any grid patch has more no-data than this fraction (default 0.5)")
    imp.add_argument("--seed", type=int, default=0, help="seed of the split and the game lists")
    imp.add_argument("--fractions", type=float, nargs=3, default=[0.70, 0.15, 0.15],
                     metavar=("TRAIN", "VAL", "TEST"), help="split by source image (default 0.70 0.15 0.15)")
    imp.add_argument("--split", choices=["train", "val", "test"],
                     help="put the whole import into one split (e.g. a held-out test set)")
    imp.add_argument("--grid", type=int, default=5, help="grid size for the no-data rule and game lists")
    imp.add_argument("--patch", type=int, default=48)
    imp.add_argument("--gap", type=int, default=4)
    imp.add_argument("--masks", help="folder: a folder of same-named binary building masks")
    imp.add_argument("--metres-per-px", type=float, help="folder: ground resolution, if known")
    imp.add_argument("--licence", default="unknown (user-supplied imagery)", help="folder: licence to record")
    imp.add_argument("--credit", default="", help="folder: credit line to record")
    imp.add_argument("--quiet", action="store_true", help="no progress bar")
    imp.set_defaults(func=cmd_import)

    from model.data.scenes import SCENE_PX
    from model.data.synth import DEFAULT_IMAGES, DEFAULT_SEED

    syn = dsub.add_parser("synth", help="generate the embedded default dataset (procedural aerial scenes)",
                          description="Render procedural aerial scenes (deterministic per seed, no download) "
                                      "and import them like any imagery.")
    syn.add_argument("--out", help="output folder (default: datasets/synth)")
    syn.add_argument("--seed", type=int, default=DEFAULT_SEED, help=f"scene and split seed (default {DEFAULT_SEED})")
    syn.add_argument("--images", type=int, default=DEFAULT_IMAGES,
                     help=f"number of scenes; each gives 9 areas of 500 px (default {DEFAULT_IMAGES})")
    syn.add_argument("--size", type=int, default=SCENE_PX, help=f"scene side in px (default {SCENE_PX})")
    syn.add_argument("--workers", type=int, help="rendering processes (default: one per core, at most 4)")
    syn.add_argument("--overwrite", action="store_true", help="replace an existing dataset")
    syn.add_argument("--quiet", action="store_true", help="no progress bar")
    syn.set_defaults(func=cmd_synth)

    bl = dsub.add_parser("border-leak", help="probe: do edge patches show the resize border? (crop against direct)",
                         description="For every side of every patch: does the sharpness of its outermost pixel line "
                                     "against the next one tell whether it lies on the area's edge? AUC per resize "
                                     "(model/data/border_leak.py, docs/results/appendix-a.md).")
    bl.add_argument("kind", choices=["dubai", "massachusetts", "folder"], help="source layout")
    bl.add_argument("path", help="folder holding the source imagery")
    bl.add_argument("--images", type=int, help="use N source images spread over the sorted list (default: all)")
    bl.add_argument("--area-size", type=float, default=500.0, help="search area side in source px (default 500)")
    bl.add_argument("--json", action="store_true")
    bl.set_defaults(func=cmd_border_leak)

    info = dsub.add_parser("info", help="counts per split and difficulty")
    info.add_argument("dataset", help="dataset folder or name under datasets/")
    info.add_argument("--json", action="store_true")
    info.set_defaults(func=cmd_info)
