"""Where things live by default. Every command also takes explicit paths."""

from __future__ import annotations

import os
from pathlib import Path

PROJECT_ROOT = Path(__file__).resolve().parent.parent


def datasets_dir() -> Path:
    """Prepared datasets: $AIRLOC_DATASETS, else ./datasets."""
    return Path(os.environ.get("AIRLOC_DATASETS", "datasets"))


def runs_dir() -> Path:
    """Training runs and evaluation outputs: $AIRLOC_RUNS, else ./runs."""
    return Path(os.environ.get("AIRLOC_RUNS", "runs"))


def resolve_dataset(name_or_path: str | os.PathLike) -> Path:
    """A dataset given by path, or by name under datasets_dir()."""
    p = Path(name_or_path)
    if (p / "manifest.json").exists() or p.is_absolute() or len(p.parts) > 1:
        return p
    return datasets_dir() / p


CHECKPOINTS_DIR = PROJECT_ROOT / "checkpoints"   # small committed checkpoints
