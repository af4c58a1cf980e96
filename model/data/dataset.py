"""A prepared dataset on disk, and how to open it fast.

    <dataset>/manifest.json   source, licence, parameters, classes, per-area provenance, hashes
    <dataset>/areas.npy       float32 [N, 3, A, A] in [0, 1] (memory-mapped on open)
    <dataset>/masks.npy       uint8 [N, A, A] class ids (only when the source has masks)
    <dataset>/games/<split>.csv  fixed evaluation lists (one game per difficulty per area)
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from model.data.games import ListedGame, games_from_csv
from model.rules import Grid
from model.records import GameSpec

FORMAT_VERSION = 1
SPLITS = ("train", "val", "test")


class DatasetError(ValueError):
    pass


@dataclass
class PreparedDataset:
    path: Path
    manifest: dict

    @classmethod
    def open(cls, path) -> "PreparedDataset":
        path = Path(path)
        mf = path / "manifest.json"
        if not mf.is_file():
            raise DatasetError(f"{path} is not a prepared dataset (no manifest.json); "
                               f"create one with `airloc data import` or `airloc data synth`")
        manifest = json.loads(mf.read_text())
        if manifest.get("format_version") != FORMAT_VERSION:
            raise DatasetError(f"{mf}: format version {manifest.get('format_version')} is not "
                               f"{FORMAT_VERSION}; re-import the data")
        return cls(path, manifest)

    @property
    def name(self) -> str:
        return self.manifest["name"]

    @property
    def hash(self) -> str:
        return self.manifest["dataset_hash"]

    @cached_property
    def grid(self) -> Grid:
        # (once: a web study asks for it several times per request, and Grid checks itself)
        return Grid(**self.manifest["grid"])

    @property
    def classes(self) -> list[str]:
        return self.manifest.get("classes", [])

    @property
    def building_class(self) -> int | None:
        return self.manifest.get("building_class")

    @cached_property
    def areas(self) -> np.ndarray:
        return np.load(self.path / "areas.npy", mmap_mode="r")

    @cached_property
    def masks(self) -> np.ndarray | None:
        p = self.path / "masks.npy"
        return np.load(p, mmap_mode="r") if p.exists() else None

    @cached_property
    def area_ids(self) -> list[str]:
        return [a["id"] for a in self.manifest["areas"]]

    @cached_property
    def _index(self) -> dict[str, int]:
        return {a: i for i, a in enumerate(self.area_ids)}

    def index_of(self, area_id: str) -> int:
        try:
            return self._index[area_id]
        except KeyError:
            raise DatasetError(f"area {area_id!r} is not in dataset {self.name!r}") from None

    def split_indices(self, split: str) -> list[int]:
        self._check_split(split)
        return [i for i, a in enumerate(self.manifest["areas"]) if a["split"] == split]

    def splits(self) -> list[str]:
        return [s for s in SPLITS if any(a["split"] == s for a in self.manifest["areas"])]

    def _check_split(self, split: str) -> None:
        if split not in SPLITS:
            raise DatasetError(f"unknown split {split!r}: splits are {', '.join(SPLITS)}")

    def listed_games(self, split: str) -> list[ListedGame]:
        self._check_split(split)
        p = self.path / "games" / f"{split}.csv"
        if not p.exists():
            return []
        return games_from_csv(p.read_text(), source=str(p))

    def games(self, split: str, max_moves: int = 10, time_limit_s: float | None = None) -> list[GameSpec]:
        return [GameSpec(self.hash, g.area_id, g.start, g.goal, max_moves, time_limit_s, split)
                for g in self.listed_games(split)]

    def building_mask(self, index: int) -> np.ndarray:
        """0/1 float32 building mask of an area (what the segmentation channel shows)."""
        if self.masks is None or self.building_class is None:
            raise DatasetError(f"dataset {self.name!r} has no building masks")
        return (np.asarray(self.masks[index]) == self.building_class).astype(np.float32)
