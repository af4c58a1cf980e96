"""Import pipeline: real data (Dubai, the Massachusetts tile), every layout on small generated
fixtures, error messages with nothing half-written, resume after an interruption, splits,
units and the no-data rule."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from app.cli import main
from conftest import DUBAI, MASS_SAMPLE, dataset_bytes, need, write_image
from model.data import importers, prepare
from model.data.dataset import PreparedDataset
from model.data.importers import DUBAI_COLOURS
from model.data.prepare import ImportFailed, ImportOptions, build_dataset


def _import(kind, src, out, opt=ImportOptions(), **kw):
    sources, info = getattr(importers, kind)(src, **kw)
    build_dataset(out, out.name, sources, info, opt, progress=False)
    return PreparedDataset.open(out)


def _no_leftovers(out: Path):
    assert not out.exists()
    assert not out.with_name(f".{out.name}.partial").exists()


def _mask(path: Path, size, seed, mode="L"):
    path.parent.mkdir(parents=True, exist_ok=True)
    m = (np.random.default_rng(seed).random((size[1], size[0])) > 0.7).astype(np.uint8) * 255
    Image.fromarray(m).convert(mode).save(path)


def _colour_mask(path: Path, size, seed, palette=False, extra=None):
    """A Dubai-style colour mask with every class colour; `extra` paints one foreign colour."""
    path.parent.mkdir(parents=True, exist_ok=True)
    colours = np.array(list(DUBAI_COLOURS), np.uint8)
    idx = np.random.default_rng(seed).integers(0, len(colours), (size[1], size[0]))
    rgb = colours[idx]
    if extra is not None:
        rgb[:5, :5] = extra
    im = Image.fromarray(rgb)
    if palette:
        im = im.quantize(colors=len(colours) + (extra is not None), method=Image.Quantize.FASTOCTREE)
        assert im.mode == "P"
    im.save(path)
    return idx


# ---- real data ---------------------------------------------------------------------------
@pytest.mark.shared
def test_dubai_counts_per_split(dubai_dataset):
    m = dubai_dataset.manifest
    assert {s: m["counts"][s]["areas"] for s in ("train", "val", "test")} == {"train": 153, "val": 43, "test": 44}
    assert m["filter"]["considered"] == 240 and m["filter"]["kept"] == 240
    assert m["filter"]["original_rule_drops"] == 113   # the original rule would drop almost half
    assert dubai_dataset.areas.shape == (240, 3, 256, 256) and dubai_dataset.masks.shape == (240, 256, 256)
    assert dubai_dataset.classes[0] == "building" and dubai_dataset.building_class == 0
    # crops of one source image never straddle splits
    split_of = {}
    for a in m["areas"]:
        assert split_of.setdefault(a["source"], a["split"]) == a["split"]
    for split, n in (("train", 153), ("val", 43), ("test", 44)):
        games = dubai_dataset.games(split)
        assert len(games) == 4 * n
        assert sorted({g.difficulty for g in games}) == [1, 2, 3, 4]


@pytest.mark.shared
def test_dubai_import_is_byte_identical(dubai_dataset, tmp_path):
    again = _import("dubai", need(DUBAI), tmp_path / "dubai")
    a, b = dataset_bytes(dubai_dataset.path), dataset_bytes(again.path)
    assert sorted(a) == ["areas.npy", "games/test.csv", "games/train.csv", "games/val.csv",
                         "manifest.json", "masks.npy"]
    assert a == b
    assert again.hash == dubai_dataset.hash


@pytest.mark.shared
def test_massachusetts_sample_keeps_published_split_and_metres(tmp_path):
    src = need(MASS_SAMPLE)
    ds = _import("massachusetts", src, tmp_path / "mass")
    assert ds.manifest["counts"]["val"]["areas"] == 9 and ds.splits() == ["val"]
    assert ds.classes == ["background", "building"] and ds.building_class == 1
    masks = np.asarray(ds.masks)
    assert set(np.unique(masks)) == {0, 1} and 0.02 < masks.mean() < 0.6
    assert ds.manifest["source"]["metres_per_px"] == 1.0
    # 500 m at 1 m/px is the same as 500 px; 250 m gives 4x as many areas
    in_m = _import("massachusetts", src, tmp_path / "mass_m", ImportOptions(world=500, units="m"))
    assert [a["area_sha256"] for a in in_m.manifest["areas"]] == [a["area_sha256"] for a in ds.manifest["areas"]]
    small = _import("massachusetts", src, tmp_path / "mass_250", ImportOptions(world=250, units="m"))
    assert len(small.area_ids) == 36 and small.manifest["sources"][0]["world_px"] == 250


# ---- layouts on generated fixtures -------------------------------------------------------
def _kaggle(root: Path, ext_img: str, ext_lab: str, base: str):
    for i, split in enumerate(("train", "val", "test")):
        write_image(root / base / split / f"t{i}.{ext_img}", size=(520, 510), seed=i)
        _mask(root / base / f"{split}_labels" / f"t{i}.{ext_lab}", (520, 510), i)


@pytest.mark.parametrize("base,ext_img,ext_lab", [("png", "png", "png"), ("tiff", "tiff", "tif")])
def test_massachusetts_kaggle_layouts(tmp_path, base, ext_img, ext_lab):
    _kaggle(tmp_path / "src", ext_img, ext_lab, base)
    ds = _import("massachusetts", tmp_path / "src", tmp_path / "out")
    assert {s: ds.manifest["counts"][s]["areas"] for s in ("train", "val", "test")} == {"train": 1, "val": 1, "test": 1}
    assert [a["source"] for a in ds.manifest["areas"]] == [f"{base}/test/t2.{ext_img}", f"{base}/train/t0.{ext_img}",
                                                          f"{base}/val/t1.{ext_img}"]
    assert ds.masks is not None and set(np.unique(np.asarray(ds.masks))) == {0, 1}


def test_massachusetts_toronto_layout(tmp_path):
    root = tmp_path / "src" / "mass_buildings"
    for i, split in enumerate(("train", "valid", "test")):
        write_image(root / split / "sat" / f"t{i}.tiff", size=(510, 530), seed=i)
        _mask(root / split / "map" / f"t{i}.tif", (510, 530), i)
    ds = _import("massachusetts", tmp_path / "src", tmp_path / "out")
    assert {a["source"]: a["split"] for a in ds.manifest["areas"]} == {
        "mass_buildings/train/sat/t0.tiff": "train", "mass_buildings/valid/sat/t1.tiff": "val",
        "mass_buildings/test/sat/t2.tiff": "test"}
    # the mask is the building label, cut like the image (nearest)
    label = np.asarray(Image.open(root / "valid" / "map" / "t1.tif")) > 127
    i = ds.split_indices("val")[0]
    assert abs(np.asarray(ds.masks[i]).mean() - label[:500, :500].mean()) < 0.02


def test_dubai_layout_with_palette_mask(tmp_path):
    src = tmp_path / "src"
    classes = {}
    for t, palette in ((1, False), (2, True)):
        write_image(src / f"Tile {t}" / "images" / "image_part_001.jpg", size=(600, 520), seed=t)
        classes[t] = _colour_mask(src / f"Tile {t}" / "masks" / "image_part_001.png", (600, 520), t, palette)
    ds = _import("dubai", src, tmp_path / "out", ImportOptions(fractions=(0.5, 0.5, 0.0)))
    assert len(ds.area_ids) == 2 and ds.classes[:5] == ["building", "land", "road", "vegetation", "water"]
    table = np.array(list(DUBAI_COLOURS.values()))
    for t in (1, 2):
        i = ds.index_of(f"tile-{t}-images-image-part-001_x0_y0")
        expect = table[classes[t][:500, :500]]
        # the prepared mask is a nearest resize of the source classes: compare class frequencies
        got = np.bincount(np.asarray(ds.masks[i]).ravel(), minlength=6) / 256 ** 2
        want = np.bincount(expect.ravel(), minlength=6) / 500 ** 2
        assert np.abs(got - want).max() < 0.02


def test_folder_with_and_without_masks(tiny_folder, tmp_path):
    src, masks = tiny_folder
    with_masks = _import("folder", src, tmp_path / "with", masks=masks)
    assert with_masks.masks is not None and with_masks.building_class == 1
    assert len(with_masks.area_ids) == 4    # 1020x510 gives two areas, the others one
    plain = _import("folder", src, tmp_path / "plain")
    assert plain.masks is None and plain.manifest["has_masks"] is False
    assert [a["area_sha256"] for a in plain.manifest["areas"]] == [a["area_sha256"] for a in with_masks.manifest["areas"]]
    with pytest.raises(Exception, match="no building masks"):
        plain.building_mask(0)


def test_single_split_puts_everything_in_one_split(tiny_folder, tmp_path):
    src, masks = tiny_folder
    ds = _import("folder", src, tmp_path / "held", ImportOptions(single_split="test"), masks=masks)
    assert ds.splits() == ["test"] and len(ds.split_indices("test")) == 4
    assert len(ds.games("test")) == 16 and ds.listed_games("train") == []
    assert main(["data", "import", "folder", str(src), "--out", str(tmp_path / "cli"), "--split", "val",
                 "--quiet"]) == 0
    assert PreparedDataset.open(tmp_path / "cli").splits() == ["val"]


def test_seeded_split_is_by_source_image(tmp_path):
    for i in range(10):
        write_image(tmp_path / "src" / f"im{i}.png", size=(1010, 505), seed=i)
    ds = _import("folder", tmp_path / "src", tmp_path / "out")
    per_split = {s: {ds.manifest["areas"][i]["source"] for i in ds.split_indices(s)} for s in ("train", "val", "test")}
    assert [len(per_split[s]) for s in ("train", "val", "test")] == [7, 2, 1]   # 70/15/15 of 10 images, rounded
    other = _import("folder", tmp_path / "src", tmp_path / "out2", ImportOptions(seed=1))
    assert other.manifest["counts"] != ds.manifest["counts"] or \
        [a["split"] for a in other.manifest["areas"]] != [a["split"] for a in ds.manifest["areas"]]


# ---- errors: a clear message naming the file, nothing half-written ------------------------
def _folder_error_cases(tmp_path):
    cases = {}
    bad = tmp_path / "bad"
    write_image(bad / "a.png", seed=1)
    (bad / "b.png").write_bytes(b"this is not a PNG")
    cases["unreadable"] = (["folder", str(bad)], f"{bad / 'b.png'}: cannot read image")
    wrong = tmp_path / "wrong"
    write_image(wrong / "imgs" / "a.png", size=(600, 520))
    _mask(wrong / "masks" / "a.png", (300, 200), 0)
    cases["mask_size"] = (["folder", str(wrong / "imgs"), "--masks", str(wrong / "masks")],
                          f"{wrong / 'masks' / 'a.png'}: mask is 300x200 but image {wrong / 'imgs' / 'a.png'} is 600x520")
    (tmp_path / "empty").mkdir()
    cases["empty"] = (["folder", str(tmp_path / "empty")], f"{tmp_path / 'empty'}: the folder is empty")
    cases["no_images"] = (["folder", str(tmp_path / "bad_txt")], "no images found in")
    (tmp_path / "bad_txt").mkdir()
    (tmp_path / "bad_txt" / "readme.txt").write_text("hello")
    odd = tmp_path / "odd"
    write_image(odd / "x" / "y.png")
    cases["layout_mass"] = (["massachusetts", str(odd)], f"{odd}: unknown layout for massachusetts")
    cases["layout_dubai"] = (["dubai", str(odd)], f"{odd}: unknown layout for dubai")
    colour = tmp_path / "colour"
    write_image(colour / "Tile 1" / "images" / "image_part_001.jpg", size=(600, 520))
    _colour_mask(colour / "Tile 1" / "masks" / "image_part_001.png", (600, 520), 0, extra=(0x12, 0x34, 0x56))
    cases["colour"] = (["dubai", str(colour)],
                       f"{colour / 'Tile 1' / 'masks' / 'image_part_001.png'}: mask has colours that are not in "
                       f"the class table: #123456")
    cases["missing"] = (["folder", str(tmp_path / "nowhere")], f"{tmp_path / 'nowhere'}: no such folder")
    return cases


@pytest.mark.parametrize("case", ["unreadable", "mask_size", "empty", "no_images", "layout_mass", "layout_dubai",
                                  "colour", "missing"])
def test_import_errors_name_the_culprit_and_leave_nothing(tmp_path, capsys, case):
    args, message = _folder_error_cases(tmp_path)[case]
    out = tmp_path / "out" / "ds"
    assert main(["data", "import", *args, "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("airloc: error: ") and message in err, err
    _no_leftovers(out)
    assert not out.parent.exists() or list(out.parent.iterdir()) == []
    # the same through the Python API
    kind, path, *rest = args
    kw = {"masks": Path(rest[1])} if rest else {}
    with pytest.raises(ImportFailed, match="^" + __import__("re").escape(message)):
        _import(kind, Path(path), out, **kw)
    _no_leftovers(out)


def test_existing_output_needs_overwrite(tiny_folder, tmp_path, capsys):
    src, masks = tiny_folder
    out = tmp_path / "ds"
    assert main(["data", "import", "folder", str(src), "--out", str(out), "--quiet"]) == 0
    before = dataset_bytes(out)
    assert main(["data", "import", "folder", str(src), "--out", str(out), "--quiet", "--seed", "5"]) == 2
    assert f"{out} already exists (pass --overwrite to replace it)" in capsys.readouterr().err
    assert dataset_bytes(out) == before
    assert main(["data", "import", "folder", str(src), "--out", str(out), "--quiet", "--seed", "5",
                 "--overwrite"]) == 0
    assert dataset_bytes(out) != before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds", "imgs", "masks"]   # no .partial / .old left


def test_failed_import_keeps_previous_dataset(tiny_folder, tmp_path):
    src, masks = tiny_folder
    out = tmp_path / "ds"
    _import("folder", src, out, masks=masks)
    before = dataset_bytes(out)
    (src / "zz_broken.png").write_bytes(b"\x89PNG broken")
    sources, info = importers.folder(src, None)
    with pytest.raises(ImportFailed, match="zz_broken.png: cannot read image"):
        build_dataset(out, "ds", sources, info, overwrite=True, progress=False)
    assert dataset_bytes(out) == before
    assert not (tmp_path / ".ds.partial").exists()


def test_bad_options_are_refused(tiny_folder, tmp_path, capsys):
    src, _ = tiny_folder
    for args, message in ((["--area-size", "-5"], "area size must be positive"),
                          (["--units", "m"], "ground resolution is unknown"),
                          (["--fractions", "0.5", "0.5", "0.5"], "split fractions must be three"),
                          (["--grid", "7"], "7 rows of 48 px with 4 px gaps need 360 px")):
        assert main(["data", "import", "folder", str(src), "--out", str(tmp_path / "o"), "--quiet", *args]) == 2
        assert message in capsys.readouterr().err
        _no_leftovers(tmp_path / "o")


# ---- interruption and resume ---------------------------------------------------------------
def test_interrupted_import_resumes_to_identical_output(tiny_folder, tmp_path, monkeypatch):
    src, masks = tiny_folder
    clean = _import("folder", src, tmp_path / "clean" / "ds", masks=masks)

    real = prepare._cut_source
    calls = []

    def interrupt_second(s, *a, **k):
        calls.append(s.rel)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(s, *a, **k)

    out = tmp_path / "resumed" / "ds"
    monkeypatch.setattr(prepare, "_cut_source", interrupt_second)
    with pytest.raises(KeyboardInterrupt):
        _import("folder", src, out, masks=masks)
    assert not out.exists()
    partial = out.with_name(".ds.partial")
    assert sorted(p.name for p in (partial / "parts").iterdir()) == ["00000.npz"]

    calls.clear()
    monkeypatch.setattr(prepare, "_cut_source", lambda s, *a, **k: (calls.append(s.rel), real(s, *a, **k))[1])
    _import("folder", src, out, masks=masks)
    assert calls == ["img1.png", "img2.png"]          # the first image was not cut again
    assert dataset_bytes(out) == dataset_bytes(clean.path)
    assert not partial.exists()


def test_partial_of_another_import_is_not_reused(tiny_folder, tmp_path, monkeypatch):
    src, masks = tiny_folder
    out = tmp_path / "ds"
    real = prepare._cut_source
    n = []

    def interrupt(s, *a, **k):
        n.append(1)
        if len(n) == 2:
            raise KeyboardInterrupt
        return real(s, *a, **k)

    monkeypatch.setattr(prepare, "_cut_source", interrupt)
    with pytest.raises(KeyboardInterrupt):
        _import("folder", src, out, ImportOptions(seed=1), masks=masks)
    monkeypatch.setattr(prepare, "_cut_source", real)
    ds = _import("folder", src, out, ImportOptions(seed=2), masks=masks)   # other options: start afresh
    fresh = _import("folder", src, tmp_path / "x" / "ds", ImportOptions(seed=2), masks=masks)
    assert dataset_bytes(ds.path) == dataset_bytes(fresh.path)


# ---- the no-data rule ----------------------------------------------------------------------
def test_nodata_rule_drops_padding_but_keeps_bright_roofs(tmp_path):
    rng = np.random.default_rng(0)
    src = tmp_path / "src"
    src.mkdir()
    # a tile with white padding over its right part (like some Massachusetts tiles) and black
    # padding at the bottom of a second one
    a = rng.integers(30, 220, (1000, 1500, 3), dtype=np.uint8)
    a[:, 1200:] = 255          # areas x1000: their right 300 of 500 columns white -> dropped
    a[:, 640:670] = 255        # area x500: a 30 px white strip (no patch over half white) -> kept
    a[700:, :500] = 0          # area x0_y500: bottom 300 rows black -> dropped
    Image.fromarray(a).save(src / "padded.png")
    # a JPEG with a bright, saturated roof: thousands of pure-white pixels (the original rule drops
    # the area), yet textured so that no patch is mostly exact white
    roof = rng.integers(40, 200, (500, 500, 3), dtype=np.uint8)
    roof[150:300, 150:330] = np.clip(rng.normal(250, 6, (150, 180, 1)) + rng.normal(0, 2, (150, 180, 3)), 0, 255)
    Image.fromarray(roof).save(src / "roof.jpg", quality=90)
    ds = _import("folder", src, tmp_path / "out")
    m = ds.manifest
    kept = {e["id"] for e in m["areas"]}
    assert kept == {"padded_x0_y0", "padded_x500_y0", "padded_x500_y500", "roof_x0_y0"}
    dropped = {tuple(d["box_xywh"][:2]) for s in m["sources"] for d in s["areas_dropped"]}
    assert dropped == {(1000, 0), (1000, 500), (0, 500)}
    assert m["filter"] == {**m["filter"], "considered": 7, "dropped": 3, "kept": 4}
    roof_entry = next(e for e in m["areas"] if e["id"] == "roof_x0_y0")
    assert roof_entry["pure_white_px"] >= 100        # the original rule would have dropped it
    strip = next(e for e in m["areas"] if e["id"] == "padded_x500_y0")
    assert 0.25 < strip["worst_patch_nodata"] <= 0.5
    assert m["filter"]["original_rule_drops"] == 5   # every area with the strip or the roof
    # a stricter threshold drops the strip area too
    strict = _import("folder", src, tmp_path / "strict", ImportOptions(max_nodata_per_patch=0.2))
    assert "padded_x500_y0" not in strict.area_ids


def test_manifest_provenance(tiny_dataset):
    m = tiny_dataset.manifest
    assert m["source"]["kind"] == "folder" and m["source"]["root"] == "imgs"
    src = {s["source"]: s for s in m["sources"]}
    assert set(src) == {"img0.png", "img1.png", "img2.png"}
    assert all(len(s["source_sha256"]) == 64 and len(s["mask_sha256"]) == 64 for s in src.values())
    assert src["img0.png"]["size_wh"] == [1020, 510] and src["img0.png"]["areas_kept"] == 2
    e = m["areas"][tiny_dataset.index_of("img0_x500_y0")]
    assert e["box_xywh"] == [500, 0, 500, 500] and e["source"] == "img0.png"
    from model.data.areas import sha256_array
    assert e["area_sha256"] == sha256_array(np.asarray(tiny_dataset.areas[e["index"]]))
    assert json.loads((tiny_dataset.path / "manifest.json").read_text()) == m


def test_info_prints_counts_per_split_and_difficulty(tiny_dataset, capsys):
    assert main(["data", "info", str(tiny_dataset.path)]) == 0
    out = capsys.readouterr().out
    assert "split  sources  areas  games" in out and "d=4" in out
    assert main(["data", "info", str(tiny_dataset.path), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    total = sum(s["areas"] for s in info["splits"].values())
    assert total == 4 and all(s["games"] == 4 * s["areas"] for s in info["splits"].values())
    assert all(set(s["by_difficulty"].values()) <= {s["areas"]} for s in info["splits"].values())
    assert main(["data", "info", str(tiny_dataset.path.parent / "nope")]) == 2
