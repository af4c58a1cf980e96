"""Checkpoints: weights plus the typed config that built them, the dataset hash and code version.

Loading a checkpoint needs nothing else: the config is rebuilt from the file.
"""

from __future__ import annotations

import dataclasses
import io
import typing
from pathlib import Path
from typing import Any

import torch

import model
from model.io import atomic_write_bytes

FORMAT = "airloc-checkpoint"
VERSION = 1


class CheckpointError(ValueError):
    pass


def config_to_dict(cfg) -> dict:
    return {"__class__": f"{type(cfg).__module__}:{type(cfg).__qualname__}", **dataclasses.asdict(cfg)}


def _build(cls, data: dict):
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue
        v = data[f.name]
        kwargs[f.name] = _coerce(hints[f.name], v)
    return cls(**kwargs)


def _coerce(tp, v):
    if v is None:
        return None
    origin = typing.get_origin(tp)
    args = [a for a in typing.get_args(tp) if a is not type(None)]
    if dataclasses.is_dataclass(tp):
        return _build(tp, v)
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)) and args:
        return _coerce(args[0], v)
    if origin is tuple or tp is tuple:
        return tuple(v)
    return v


def config_from_dict(d: dict):
    import importlib

    d = dict(d)
    mod, _, qual = d.pop("__class__").partition(":")
    cls = getattr(importlib.import_module(mod), qual)
    return _build(cls, d)


def save(path, kind: str, config, state_dict: dict, meta: dict | None = None) -> Path:
    path = Path(path)
    payload = {"format": FORMAT, "version": VERSION, "kind": kind, "config": config_to_dict(config),
               "state_dict": {k: v.detach().cpu() for k, v in state_dict.items()},
               "meta": {"code_version": model.__version__, **(meta or {})}}
    buf = io.BytesIO()
    torch.save(payload, buf)
    atomic_write_bytes(path, buf.getvalue())
    return path


def load(path) -> dict[str, Any]:
    """{'kind', 'config' (typed), 'state_dict', 'meta'}; raises CheckpointError on anything else."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unpickling failure means "not ours"
        raise CheckpointError(f"{path}: not a readable checkpoint ({e})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not an AiRLoc checkpoint (an original AiRLoc release file? "
                              f"convert it with `airloc checkpoint import-original`)")
    if payload.get("version") != VERSION:
        raise CheckpointError(f"{path}: checkpoint version {payload.get('version')} is not {VERSION}")
    return {"kind": payload["kind"], "config": config_from_dict(payload["config"]),
            "state_dict": payload["state_dict"], "meta": payload["meta"]}
