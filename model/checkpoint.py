"""Checkpoints: weights plus the typed config that built them, the dataset hash and code version.

Loading a checkpoint needs nothing else: the config is rebuilt from the file. Only the config
classes in `CONFIG_CLASSES` can be rebuilt: a file naming any other class is refused before
anything is imported (checkpoints come through the web, so the name in a file is untrusted),
and the stored arguments must be fields of that class.
"""

from __future__ import annotations

import dataclasses
import io
import types
import typing
from pathlib import Path
from typing import Any

import torch

import model
from model.io import atomic_write_bytes
from model.nets.embedder import EmbedderConfig, EmbedderModelConfig
from model.nets.policy import AgentConfig
from model.nets.unet import SegModelConfig, UNetConfig

FORMAT = "airloc-checkpoint"
VERSION = 1


class CheckpointError(ValueError):
    pass


# The config classes a checkpoint may name, under the exact names that files store
# ("module:qualname", as written since version 1). A class that moves keeps its old name here.
CONFIG_CLASSES: dict[str, type] = {
    "model.nets.policy:AgentConfig": AgentConfig,                      # kind "agent"
    "model.nets.embedder:EmbedderModelConfig": EmbedderModelConfig,    # kinds "embedder", "global"
    "model.nets.embedder:EmbedderConfig": EmbedderConfig,              # a bare pair network
    "model.nets.unet:SegModelConfig": SegModelConfig,                  # kind "unet"
    "model.nets.unet:UNetConfig": UNetConfig,                          # a bare U-Net
}
_NAME_OF = {cls: name for name, cls in CONFIG_CLASSES.items()}


def config_class(name) -> type:
    """The registered config class stored under `name`; CheckpointError for any other (nothing is imported)."""
    cls = CONFIG_CLASSES.get(name) if isinstance(name, str) else None
    if cls is None:
        raise CheckpointError(f"config class {name!r} is not one a checkpoint may name "
                              f"(allowed: {', '.join(CONFIG_CLASSES)})")
    return cls


def config_to_dict(cfg) -> dict:
    name = _NAME_OF.get(type(cfg))
    if name is None:
        raise CheckpointError(f"{type(cfg).__module__}:{type(cfg).__qualname__} is not a registered "
                              f"checkpoint config class (allowed: {', '.join(CONFIG_CLASSES)})")
    return {"__class__": name, **dataclasses.asdict(cfg)}


def _build(cls, data, where: str):
    if not isinstance(data, dict):
        raise CheckpointError(f"{where}: expected the fields of {cls.__name__}, got a {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(str(k) for k in data if k not in fields)
    if unknown:
        raise CheckpointError(f"{where}: {cls.__name__} has no field(s) {', '.join(unknown)} "
                              f"(its fields: {', '.join(sorted(fields))})")
    kwargs = {name: _coerce(hints[name], v, f"{where}.{name}") for name, v in data.items()}
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{where}: not a valid {cls.__name__} ({e})") from None


_PLAIN = (bool, int, float, str)


def _coerce(tp, v, where: str):
    if v is None:
        return None
    origin = typing.get_origin(tp)
    args = [a for a in typing.get_args(tp) if a is not type(None)]
    if dataclasses.is_dataclass(tp):
        return _build(tp, v, where)
    if origin in (typing.Union, types.UnionType) and args:
        return _coerce(args[0], v, where)
    if origin is tuple or tp is tuple:
        if not isinstance(v, (list, tuple)) or not all(isinstance(x, _PLAIN) for x in v):
            raise CheckpointError(f"{where}: expected a sequence of numbers or strings, got {v!r}")
        return tuple(v)
    if not isinstance(v, _PLAIN):
        raise CheckpointError(f"{where}: expected a number, string or flag, got a {type(v).__name__}")
    return v


def config_from_dict(d: dict):
    """The typed config of a checkpoint's config dict. CheckpointError if it names a class
    outside CONFIG_CLASSES (before importing anything) or holds arguments the class lacks."""
    if not isinstance(d, dict):
        raise CheckpointError(f"the config is a {type(d).__name__}, not a dict")
    d = dict(d)
    cls = config_class(d.pop("__class__", None))
    return _build(cls, d, cls.__name__)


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
    try:
        config = config_from_dict(payload.get("config"))
    except CheckpointError as e:
        raise CheckpointError(f"{path}: {e}") from None
    return {"kind": payload["kind"], "config": config, "state_dict": payload["state_dict"], "meta": payload["meta"]}
