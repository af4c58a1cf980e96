"""The trainers' command lines, generated from their `Args` dataclasses: one place for each
hyperparameter's default, type, choices and help text.

A trainer declares its hyperparameters CleanRL style, each field followed by its help string:

    @dataclass
    class EmbedderArgs:
        dataset: str
        \"\"\"prepared dataset (folder, or name under datasets/)\"\"\"
        seg: Literal["none", "gt"] = "none"
        \"\"\"gt: add the ground-truth building mask as a 4th input channel\"\"\"
        flips: bool = True
        \"\"\"flip augmentation\"\"\"

and `add_arguments(parser, EmbedderArgs)` turns that into `dataset` (the first field without a
default is positional, any later one a required option), `--seg {none,gt}` (choices from the
Literal) and `--no-flips` (a bool that defaults to True is switched off by `--no-<name>`; one
that defaults to False is switched on by `--<name>`). A field's `metadata={"flag": "--x"}`
names its option where the rule would not (kept for flags older than this generator). Every
bool also takes the opposite flag (`--flips` beside `--no-flips`, `--no-fine-tune` beside
`--fine-tune`), which sets the dataclass default back where a preset changed it.
`from_namespace(EmbedderArgs, parsed)` builds the dataclass back.

Options that are not given stay unset in the parsed namespace (not filled with the default), so
`from_namespace` knows which flags were given: for an Args with a `preset` field, the values of
the named preset (model/train/presets.py) come first, then every flag given explicitly.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import textwrap
import typing
from typing import Literal


def field_docs(cls) -> dict[str, str]:
    """Each field's help: the string literal right after its declaration in the class body."""
    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    except (OSError, TypeError, SyntaxError):     # no source (frozen, interactive): no help
        return {}
    body = next((n.body for n in ast.walk(tree) if isinstance(n, ast.ClassDef) and n.name == cls.__name__), [])
    docs = {}
    for node, after in zip(body, body[1:]):
        if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and isinstance(after, ast.Expr)
                and isinstance(after.value, ast.Constant) and isinstance(after.value.value, str)):
            docs[node.target.id] = " ".join(after.value.value.split())
    return docs


class _Unset:
    """The parsed value of an option that was not given (its default comes from the dataclass,
    or from a preset)."""

    def __repr__(self) -> str:
        return "<not given>"


UNSET = _Unset()


def _option(name: str) -> str:
    return "--" + name.replace("_", "-")


def opposite(flag: str) -> str:
    """--no-x <-> --x."""
    return "--" + flag[5:] if flag.startswith("--no-") else "--no-" + flag[2:]


class _Switch(argparse.Action):
    """A bool field's two flags: `values[flag]` is the value each one sets."""

    def __init__(self, option_strings, dest, values: dict, **kwargs):
        super().__init__(option_strings, dest, nargs=0, **kwargs)
        self.values = values

    def __call__(self, parser, namespace, _values, option_string=None):
        setattr(namespace, self.dest, self.values[option_string])


def add_arguments(parser: argparse.ArgumentParser, cls) -> None:
    """One argument per field of the dataclass `cls` (see the module docstring)."""
    hints, docs = typing.get_type_hints(cls), field_docs(cls)
    positional_done = False
    for f in dataclasses.fields(cls):
        tp, help_ = hints[f.name], docs.get(f.name, "").replace("%", "%%")
        required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        default = f.default if f.default is not dataclasses.MISSING else (
            None if required else f.default_factory())
        flag = f.metadata.get("flag")
        if tp is bool:
            if required:
                raise TypeError(f"{cls.__name__}.{f.name}: a flag needs a default")
            flag = flag or (f"--no-{f.name.replace('_', '-')}" if default else _option(f.name))
            back = opposite(flag)
            help_ = help_.removeprefix(f"{flag}: ")     # a doc that starts by naming its flag
            help_ = f"{help_} ({back}: the default)" if help_ else f"{back}: the default"
            parser.add_argument(flag, back, dest=f.name, action=_Switch, values={flag: not default, back: default},
                                default=UNSET, help=help_)
            continue
        kwargs: dict = {"help": help_}
        if typing.get_origin(tp) is Literal:
            choices = typing.get_args(tp)
            kwargs.update(type=type(choices[0]), choices=list(choices))
        elif tp in (int, float, str):
            kwargs["type"] = tp
        else:
            raise TypeError(f"{cls.__name__}.{f.name}: no command-line form for {tp!r}")
        if required and not positional_done:
            positional_done = True
            parser.add_argument(f.name, **kwargs)
            continue
        if required:
            kwargs["required"] = True
        else:
            kwargs["default"] = UNSET    # not given: the dataclass's (or the preset's) value
            if default not in ("", None):
                shown = f"{default:g}" if isinstance(default, float) else default
                kwargs["help"] = f"{help_} (default {shown})" if help_ else f"default {shown}"
        parser.add_argument(flag or _option(f.name), dest=f.name, **kwargs)


def given(cls, ns: argparse.Namespace) -> dict:
    """The fields of `cls` that the parsed command line gave explicitly."""
    return {f.name: getattr(ns, f.name) for f in dataclasses.fields(cls)
            if getattr(ns, f.name, UNSET) is not UNSET}


def from_namespace(cls, ns: argparse.Namespace):
    """The dataclass `cls` from parsed arguments (other attributes of `ns` are ignored): the
    flags given, over the preset's values when `cls` has a `preset` field, over the defaults."""
    return from_values(cls, given(cls, ns))


def from_values(cls, explicit: dict):
    """The dataclass `cls` from the fields given explicitly, as `from_namespace` builds it."""
    if any(f.name == "preset" for f in dataclasses.fields(cls)):
        from model.train.presets import make_args

        return make_args(cls, explicit)
    return cls(**explicit)



def to_argv(cls, values: dict) -> list[str]:
    """The command-line arguments that parse back (with `add_arguments(parser, cls)` and
    `from_namespace`) to the fields in `values` (e.g. `given(cls, ns)`, with some changed):
    the first required field positional, every other as --option=value, a bool as the flag of
    its switch that sets that value. Fields not in `values` are left out (their default, or the
    preset's, applies)."""
    hints = typing.get_type_hints(cls)
    positional, options = [], []
    for f in dataclasses.fields(cls):
        required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        if f.name not in values:
            if required:
                raise ValueError(f"{cls.__name__}.{f.name} is required")
            continue
        v = values[f.name]
        flag = f.metadata.get("flag")
        if hints[f.name] is bool:
            default = f.default
            flag = flag or (f"--no-{f.name.replace('_', '-')}" if default else _option(f.name))
            options.append(flag if bool(v) != default else opposite(flag))
            continue
        text = repr(v) if isinstance(v, float) else str(v)
        if required and not positional:
            positional.append(text)
        else:
            options.append(f"{flag or _option(f.name)}={text}")
    return positional + options
