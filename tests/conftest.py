"""Shared fixtures. Tests that need ../shared skip with a reason where it is absent (CI has it)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from loop_guard import no_database_call_on_the_event_loop  # noqa: F401  (autouse)

ROOT = Path(__file__).resolve().parent.parent
SHARED = ROOT.parent / "shared"
DUBAI = SHARED / "data" / "dubai"
MASS_SAMPLE = SHARED / "data" / "massachusetts-sample"
ORIGINAL = SHARED / "original-airloc"


@pytest.fixture(scope="module")
def browser():
    """Debian's headless Chromium driven by Playwright (the browser tests skip where it is absent)."""
    from app.screenshot import BROWSER_ARGS, CHROMIUM

    sync_api = pytest.importorskip("playwright.sync_api")
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), args=BROWSER_ARGS, headless=True)
        yield b
        b.close()


def need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"{path} is absent (it ships beside the project in ../shared; CI always has it)")
    return path


@pytest.fixture(scope="session")
def dubai_dataset(tmp_path_factory):
    """The shared Dubai images imported once per test session."""
    from model.data import importers
    from model.data.dataset import PreparedDataset
    from model.data.prepare import build_dataset

    src = need(DUBAI)
    out = tmp_path_factory.mktemp("prepared") / "dubai"
    sources, info = importers.dubai(src)
    build_dataset(out, "dubai", sources, info, progress=False)
    return PreparedDataset.open(out)


def write_image(path: Path, size=(600, 520), seed=0, mode="RGB") -> Path:
    rng = np.random.default_rng(seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    a = rng.integers(20, 235, (size[1], size[0], 3), dtype=np.uint8)
    Image.fromarray(a).convert(mode).save(path)
    return path


@pytest.fixture
def tiny_folder(tmp_path):
    """A folder of three small random RGB images with binary masks."""
    src = tmp_path / "imgs"
    masks = tmp_path / "masks"
    for i in range(3):
        write_image(src / f"img{i}.png", size=(520 + 500 * (i == 0), 510), seed=i)
        m = (np.random.default_rng(i).random((510, 520 + 500 * (i == 0))) > 0.7).astype(np.uint8) * 255
        masks.mkdir(exist_ok=True)
        Image.fromarray(m).save(masks / f"img{i}.png")
    return src, masks


@pytest.fixture
def tiny_dataset(tiny_folder, tmp_path):
    from model.data import importers
    from model.data.dataset import PreparedDataset
    from model.data.prepare import ImportOptions, build_dataset

    src, masks = tiny_folder
    sources, info = importers.folder(src, masks)
    out = tmp_path / "tiny"
    build_dataset(out, "tiny", sources, info, ImportOptions(fractions=(0.34, 0.33, 0.33)), progress=False)
    return PreparedDataset.open(out)


# ---- fixtures for the data and environment tests (appended) ---------------------------------
def dataset_bytes(path: Path) -> dict[str, bytes]:
    """Every file of a prepared dataset, by relative path (to compare imports byte for byte)."""
    path = Path(path)
    return {p.relative_to(path).as_posix(): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


@pytest.fixture(scope="session")
def synth_dataset(tmp_path_factory):
    """A small synthetic dataset: 3 scenes of 1000 px (12 areas of 500 px), rendered in-process."""
    from model.data import synth
    from model.data.dataset import PreparedDataset
    from model.data.prepare import ImportOptions

    out = tmp_path_factory.mktemp("synth") / "synth"
    synth.generate(out, seed=3, images=3, size=1000, progress=False, workers=1,
                   options=ImportOptions(seed=3, fractions=(0.34, 0.33, 0.33)))
    return PreparedDataset.open(out)


@pytest.fixture(scope="session")
def env_dataset(tmp_path_factory):
    """Like `tiny_dataset` (4 areas with masks over three splits), built once per session for
    the many environment tests that only read it."""
    from model.data import importers
    from model.data.dataset import PreparedDataset
    from model.data.prepare import ImportOptions, build_dataset

    root = tmp_path_factory.mktemp("envdata")
    src, masks = root / "imgs", root / "masks"
    masks.mkdir(parents=True)
    for i in range(3):
        write_image(src / f"img{i}.png", size=(520 + 500 * (i == 0), 510), seed=i)
        m = (np.random.default_rng(i).random((510, 520 + 500 * (i == 0))) > 0.7).astype(np.uint8) * 255
        Image.fromarray(m).save(masks / f"img{i}.png")
    sources, info = importers.folder(src, masks)
    out = root / "tiny"
    build_dataset(out, "tiny", sources, info, ImportOptions(fractions=(0.34, 0.33, 0.33)), progress=False)
    return PreparedDataset.open(out)
