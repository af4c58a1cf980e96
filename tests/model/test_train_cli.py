"""`airloc train ...` is generated from the trainers' Args dataclasses (model/train/cli.py): every
field is an option with the dataclass's default and help text, and the flags older than the
generator keep their names."""

from __future__ import annotations

import argparse
import dataclasses
from typing import Literal

import pytest

from model.train import commands
from model.train.cli import add_arguments, field_docs, from_namespace
from model.train.embedder import EmbedderArgs
from model.train.global_offsets import GlobalArgs
from model.train.reinforce import ReinforceArgs
from model.train.unet import UNetArgs

ALL = [EmbedderArgs, GlobalArgs, UNetArgs, ReinforceArgs]


def _parser(name: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser()
    commands.register(p.add_subparsers(dest="command"))
    train = p._subparsers._group_actions[0].choices["train"]
    return train._subparsers._group_actions[0].choices[name]


REQUIRED = {"embedder": ["ds"], "global": ["ds"], "unet": ["ds"], "agent": ["ds", "--embedder", "e.pt"]}


@pytest.mark.parametrize("name", commands.TRAINERS)
def test_defaults_and_help_come_from_the_dataclass(name):
    module, cls_name, _ = commands.TRAINERS[name]
    cls = {c.__name__: c for c in ALL}[cls_name]
    p = _parser(name)
    a = p.parse_args(REQUIRED[name])
    required = [f.name for f in dataclasses.fields(cls) if f.default is dataclasses.MISSING]
    assert from_namespace(cls, a) == cls(*[getattr(a, k) for k in required])
    assert (a.resume, a.overwrite, a.quiet) == (False, False, False)
    # every field is documented once, in the dataclass, and that text is the option's help
    docs = field_docs(cls)
    assert set(docs) == {f.name for f in dataclasses.fields(cls)}
    for act in p._actions:
        if act.dest in docs:
            flag = act.option_strings[0] if act.option_strings else ""
            assert act.help.startswith(docs[act.dest].removeprefix(f"{flag}: ")), (act.dest, act.help)


def test_the_save_every_defaults_agree():
    assert {c.__dataclass_fields__["save_every"].default for c in ALL} == {500}


def test_the_old_flags_still_parse_to_the_same_settings():
    p = _parser("agent")
    a = from_namespace(ReinforceArgs, p.parse_args(
        ["ds", "--embedder", "e.pt", "--fine-tune", "--no-residual", "--no-lstm", "--no-position", "--no-rgb",
         "--no-logits-input", "--seg", "gt", "--off-area-fill", "mean", "--val-flips", "2", "--lr", "3e-4",
         "--save-every", "100", "--name", "x", "--reward", "per_step"]))
    assert (a.dataset, a.embedder, a.freeze_embedder, a.residual, a.use_lstm, a.use_position, a.use_rgb,
            a.logits_in_input) == ("ds", "e.pt", False, False, False, False, False, False)
    assert (a.seg, a.off_area_fill, a.val_flips, a.lr, a.save_every, a.name, a.reward) == (
        "gt", "mean", 2, 3e-4, 100, "x", "per_step")
    e = from_namespace(EmbedderArgs, _parser("embedder").parse_args(["ds", "--no-flips", "--offsets", "grid"]))
    assert (e.flips, e.offsets) == (False, "grid")
    with pytest.raises(SystemExit):
        _parser("agent").parse_args(["ds", "--embedder", "e", "--seg", "magic"])
    with pytest.raises(SystemExit):
        _parser("agent").parse_args(["ds"])                    # --embedder is required


def test_the_generator_rules():
    @dataclasses.dataclass
    class A:
        path: str
        """where"""
        other: str
        """needed too"""
        mode: Literal["a", "b"] = "a"
        """a mode"""
        k: int = 3
        """how many (50%)"""
        on: bool = False
        """switch it on"""
        off: bool = True
        """--no-off: switch it off"""
        named: bool = dataclasses.field(default=True, metadata={"flag": "--plain"})

    p = argparse.ArgumentParser()
    add_arguments(p, A)
    a = from_namespace(A, p.parse_args(["x", "--other", "y", "--mode", "b", "--k", "5", "--on", "--no-off", "--plain"]))
    assert a == A("x", "y", "b", 5, True, False, False)
    assert from_namespace(A, p.parse_args(["x", "--other", "y"])) == A("x", "y")
    text = p.format_help()
    assert "how many (50%) (default 3)" in text and "switch it off" in text and "--no-off: switch" not in text
