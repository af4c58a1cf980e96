"""The embedded default dataset: procedurally generated aerial scenes, no download needed.

`airloc data synth` (and `ensure_default`, which the web app calls on a fresh machine) renders
the scenes of `model.data.scenes` and feeds them, as in-memory sources, through the one import
pipeline (`prepare.build_dataset`): same cutting, resizing, splitting, game lists and manifest
as real imagery. The manifest records kind "synth", licence "generated (CC0)", the seed and the
generator version. Scenes render in worker processes (one per core) ahead of the pipeline.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import sys
from concurrent.futures import Future, ProcessPoolExecutor
from pathlib import Path

from model.data.importers import DUBAI_CLASSES
from model.data.prepare import ImportFailed, ImportOptions, SourceImage, SourceInfo, build_dataset
from model.data.scenes import BUILDING, GENERATOR_VERSION, METRES_PER_PX, SCENE_PX, render_scene
from model.paths import datasets_dir

DEFAULT_IMAGES = 24        # 24 scenes x 9 areas of 500 px = 216 areas (split by scene 17 / 4 / 3)
DEFAULT_SEED = 0
CLASSES = DUBAI_CLASSES    # same class list as the Dubai import: models treat both alike


class _Renderer:
    """Renders scene i on request, with the next few already in flight in worker processes.

    The pipeline asks for scenes in order and skips those an interrupted run already cut, so
    nothing is rendered twice or in vain.
    """

    def __init__(self, seed: int, size: int, images: int, workers: int):
        self.seed, self.size, self.images, self.workers = seed, size, images, workers
        self.pool: ProcessPoolExecutor | None = None
        self.futures: dict[int, Future] = {}

    def __call__(self, i: int):
        if self.workers <= 1:
            return render_scene(self.seed, i, self.size)
        if self.pool is None:   # spawn: safe whatever threads (torch) the parent runs
            self.pool = ProcessPoolExecutor(self.workers, mp_context=multiprocessing.get_context("spawn"))
        for j in range(i, min(i + self.workers + 1, self.images)):
            if j not in self.futures:
                self.futures[j] = self.pool.submit(render_scene, self.seed, j, self.size)
        for j in [j for j in self.futures if j < i]:
            self.futures.pop(j).cancel()
        return self.futures.pop(i).result()

    def close(self):
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)
            self.pool, self.futures = None, {}


class _Scene:
    """One scene as a source: calling it renders (picklable state, deterministic result)."""

    def __init__(self, renderer: _Renderer, i: int):
        self.renderer, self.i = renderer, i

    def __call__(self):
        return self.renderer(self.i)


def default_workers() -> int:
    return max(1, min(4, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1))


def sources(seed: int = DEFAULT_SEED, images: int = DEFAULT_IMAGES, size: int = SCENE_PX,
            workers: int = 1) -> tuple[list[SourceImage], SourceInfo, _Renderer]:
    """The generated scenes as in-memory sources for `prepare.build_dataset`; close the renderer after."""
    if images < 1:
        raise ImportFailed(f"number of images must be at least 1, got {images}")
    if size < 500:
        raise ImportFailed(f"scene size must be at least 500 px (one search area), got {size}")
    renderer = _Renderer(seed, size, images, workers)
    srcs = [SourceImage(f"scene-{i:03d}", None, None, None, METRES_PER_PX, render=_Scene(renderer, i))
            for i in range(images)]
    info = SourceInfo("synth", "generated", "generated (CC0)",
                      f"AiRLoc procedural scene generator v{GENERATOR_VERSION}", list(CLASSES), BUILDING,
                      None, METRES_PER_PX,
                      provenance={"seed": seed, "generator_version": GENERATOR_VERSION, "images": images,
                                  "scene_px": size})
    return srcs, info, renderer


def generate(out: Path, seed: int = DEFAULT_SEED, images: int = DEFAULT_IMAGES, size: int = SCENE_PX,
             overwrite: bool = False, progress: bool = True, options: ImportOptions | None = None,
             name: str = "synth", workers: int | None = None) -> Path:
    """Render the scenes and import them as the dataset `out` (resumable and atomic like any import)."""
    srcs, info, renderer = sources(seed, images, size, default_workers() if workers is None else workers)
    try:
        return build_dataset(Path(out), name, srcs, info, options or ImportOptions(seed=seed),
                             overwrite=overwrite, progress=progress)
    finally:
        renderer.close()


def ensure_default(path: Path | None = None, progress: bool = True) -> Path:
    """The default synthetic dataset (datasets_dir()/"synth" unless given), generated first if absent."""
    path = Path(path) if path is not None else datasets_dir() / "synth"
    if (path / "manifest.json").is_file():
        source = json.loads((path / "manifest.json").read_text()).get("source", {})
        if progress and source.get("kind") == "synth" and source.get("generator_version") != GENERATOR_VERSION:
            print(f"note: {path} was made by scene generator v{source.get('generator_version')}, this is "
                  f"v{GENERATOR_VERSION}; `airloc data synth --overwrite` regenerates it", file=sys.stderr)
        return path
    if path.exists() and any(path.iterdir()):
        raise ImportFailed(f"{path} exists but is not a prepared dataset (no manifest.json); "
                           f"move it away or pass another path")
    if progress:
        print(f"generating the default synthetic dataset in {path} (once; about half a minute)", file=sys.stderr)
    generate(path, seed=DEFAULT_SEED, images=DEFAULT_IMAGES, size=SCENE_PX, progress=progress,
             overwrite=path.exists())
    return path
