"""The synthetic default: deterministic scenes with real structure, through the one pipeline."""

from __future__ import annotations

import numpy as np
import pytest

from app.cli import main
from conftest import dataset_bytes
from model.data import synth
from model.data.dataset import PreparedDataset
from model.data.prepare import ImportFailed, ImportOptions
from model.data.scenes import BUILDING, GENERATOR_VERSION, LAND, ROAD, VEG, WATER, render_scene
from model.env.batched import patch_bank


@pytest.fixture(scope="module")
def scene():
    return render_scene(7, 0, 600)


def test_scene_is_deterministic_per_seed(scene):
    img, cls = scene
    again = render_scene(7, 0, 600)
    assert img.shape == (600, 600, 3) and img.dtype == np.uint8 and cls.shape == (600, 600)
    assert np.array_equal(img, again[0]) and np.array_equal(cls, again[1])
    other = render_scene(8, 0, 600)[0]
    assert np.abs(other.astype(int) - img).mean() > 10   # another seed is another town
    assert not np.array_equal(render_scene(7, 1, 600)[0], img)


def test_scene_has_structure_not_noise(scene):
    img, cls = scene
    assert set(np.unique(cls)) <= {BUILDING, LAND, ROAD, VEG, WATER}
    share = np.bincount(cls.ravel(), minlength=6) / cls.size
    assert share[ROAD] > 0.05 and share[BUILDING] > 0.005          # streets and buildings in every scene
    # roads are darker and greyer than vegetation; buildings differ from the ground around them
    f = img.astype(np.float32)
    grey = lambda m: np.abs(f[m] - f[m].mean(1, keepdims=True)).mean()  # noqa: E731
    if share[VEG] > 0.05:
        assert grey(cls == ROAD) < grey(cls == VEG)
    # smooth at the pixel scale (textures, not white noise), yet varied at the patch scale
    dx = np.abs(np.diff(f, axis=1)).mean()
    assert dx < 25 and f.std() > 20


def test_scene_classes_cover_the_dubai_list_over_a_few_scenes():
    seen = set()
    for i in range(4):
        seen |= set(np.unique(render_scene(0, i, 800)[1]).tolist())
    assert {BUILDING, LAND, ROAD, VEG, WATER} <= seen


def test_synth_dataset_provenance_and_masks(synth_dataset):
    m = synth_dataset.manifest
    assert m["source"]["kind"] == "synth" and m["source"]["licence"] == "generated (CC0)"
    assert m["source"]["seed"] == 3 and m["source"]["generator_version"] == GENERATOR_VERSION
    assert m["source"]["metres_per_px"] == 0.5
    assert len(synth_dataset.area_ids) == 12 and m["filter"]["dropped"] == 0
    assert synth_dataset.classes[:5] == ["building", "land", "road", "vegetation", "water"]
    assert synth_dataset.building_class == BUILDING and synth_dataset.masks is not None
    assert all(s["mask"] == "generated" and len(s["source_sha256"]) == 64 for s in m["sources"])
    assert sorted(synth_dataset.splits()) == ["test", "train", "val"]
    b = synth_dataset.building_mask(0)
    assert b.dtype == np.float32 and set(np.unique(b)) <= {0.0, 1.0}


def test_synth_patches_are_distinctive_and_neighbours_alike(synth_dataset):
    """What a learner needs: the 25 patches of an area differ from one another in layout, and
    neighbouring patches are more alike in colour than distant ones (streets, blocks and
    districts continue); a ratio of 1 would mean no spatial structure (docs/data.md compares
    the default synth with Dubai on this measure)."""
    g = synth_dataset.grid
    bank = patch_bank(np.asarray(synth_dataset.areas), g)[:, :-1].numpy()     # [N, 25, 3, 48, 48]
    n = bank.shape[0]
    layout = bank.reshape(n, g.n_cells, 3, 4, 12, 4, 12).mean((4, 6)).reshape(n, g.n_cells, -1)
    colour = bank.mean((3, 4))
    cheb = np.array([[max(abs(a[0] - b[0]), abs(a[1] - b[1])) for b in g.cells()] for a in g.cells()])
    near, far = [], []
    for a in range(n):
        d = ((layout[a][:, None] - layout[a][None]) ** 2).mean(-1)
        assert d[cheb > 0].min() > 1e-5            # no two patches of an area look alike
        c = ((colour[a][:, None] - colour[a][None]) ** 2).mean(-1)
        near.append(c[cheb == 1].mean())
        far.append(c[cheb == 4].mean())
    assert np.mean(near) < 0.7 * np.mean(far)


def test_generate_is_byte_identical_and_workers_do_not_matter(tmp_path):
    one = synth.generate(tmp_path / "a" / "s", seed=5, images=2, size=500, progress=False, workers=1)
    two = synth.generate(tmp_path / "b" / "s", seed=5, images=2, size=500, progress=False, workers=2)
    assert dataset_bytes(one) == dataset_bytes(two)
    other = synth.generate(tmp_path / "c" / "s", seed=6, images=2, size=500, progress=False, workers=1)
    assert PreparedDataset.open(other).hash != PreparedDataset.open(one).hash


def test_synth_command(tmp_path, capsys):
    out = tmp_path / "syn"
    args = ["data", "synth", "--out", str(out), "--seed", "2", "--images", "1", "--size", "1000", "--quiet",
            "--workers", "1"]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "source: synth (generated); licence: generated (CC0)" in text
    ds = PreparedDataset.open(out)
    assert len(ds.area_ids) == 4 and ds.manifest["source"]["seed"] == 2
    before = dataset_bytes(out)
    assert main(args) == 2
    assert "already exists (pass --overwrite" in capsys.readouterr().err
    assert main([*args, "--overwrite"]) == 0 and dataset_bytes(out) == before
    assert main(["data", "synth", "--out", str(tmp_path / "x"), "--images", "0", "--quiet"]) == 2
    assert "number of images must be at least 1" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_ensure_default_generates_once(tmp_path, monkeypatch):
    monkeypatch.setattr(synth, "DEFAULT_IMAGES", 1)
    monkeypatch.setattr(synth, "SCENE_PX", 500)
    monkeypatch.setenv("AIRLOC_DATASETS", str(tmp_path / "datasets"))
    path = synth.ensure_default(progress=False)
    assert path == tmp_path / "datasets" / "synth"
    ds = PreparedDataset.open(path)
    assert ds.manifest["source"]["kind"] == "synth" and ds.manifest["source"]["seed"] == synth.DEFAULT_SEED
    stamp = (path / "manifest.json").stat().st_mtime_ns
    assert synth.ensure_default(progress=False) == path
    assert (path / "manifest.json").stat().st_mtime_ns == stamp      # not generated again
    # an explicit path, and an empty folder there, are fine; a foreign folder is refused
    (tmp_path / "empty").mkdir()
    assert synth.ensure_default(tmp_path / "empty", progress=False) == tmp_path / "empty"
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep me")
    with pytest.raises(ImportFailed, match="exists but is not a prepared dataset"):
        synth.ensure_default(tmp_path / "mine", progress=False)
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep me"


def test_synth_takes_import_options(tmp_path):
    out = synth.generate(tmp_path / "s", seed=1, images=1, size=1000, progress=False, workers=1,
                         options=ImportOptions(world=250, units="m", single_split="test"))
    ds = PreparedDataset.open(out)
    assert len(ds.split_indices("test")) == 4 and ds.manifest["sources"][0]["world_px"] == 500


def test_ensure_default_notes_an_older_generator(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(synth, "DEFAULT_IMAGES", 1)
    monkeypatch.setattr(synth, "SCENE_PX", 500)
    path = synth.ensure_default(tmp_path / "s", progress=False)
    monkeypatch.setattr(synth, "GENERATOR_VERSION", "0")
    capsys.readouterr()
    assert synth.ensure_default(path, progress=True) == path
    assert "was made by scene generator v" in capsys.readouterr().err


def test_interrupted_synth_resumes_to_identical_output(tmp_path, monkeypatch):
    from model.data import prepare

    clean = synth.generate(tmp_path / "clean" / "s", seed=4, images=3, size=500, progress=False, workers=1)
    real, calls = prepare._cut_source, []

    def interrupt_third(src, *a, **k):
        calls.append(src.rel)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(src, *a, **k)

    out = tmp_path / "resumed" / "s"
    monkeypatch.setattr(prepare, "_cut_source", interrupt_third)
    with pytest.raises(KeyboardInterrupt):
        synth.generate(out, seed=4, images=3, size=500, progress=False, workers=2)
    assert not out.exists()
    calls.clear()
    monkeypatch.setattr(prepare, "_cut_source", lambda src, *a, **k: (calls.append(src.rel), real(src, *a, **k))[1])
    synth.generate(out, seed=4, images=3, size=500, progress=False, workers=2)
    assert calls == ["scene-002"]                 # only the scene not cut before the interruption
    assert dataset_bytes(out) == dataset_bytes(clean)
