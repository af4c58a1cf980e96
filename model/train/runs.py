"""A training run's folder under runs/: its arguments, progress log, resumable state, outputs.

    runs/<name>/args.json    the typed hyperparameters and the command line (written once)
    runs/<name>/log.jsonl    one line per logged point (validation, losses)
    runs/<name>/state.pt     everything a resume needs: weights, optimiser, RNG, iteration
    runs/<name>/best.pt, final.pt   product checkpoints (model/checkpoint.py)

Every file is written atomically; an interrupted run resumes from its last state.pt and
reproduces the uninterrupted run (same seeds, same RNG stream, same optimiser state). state.pt
holds CPU tensors whatever device the run trains on, and is loaded with map_location="cpu".
"""

from __future__ import annotations

import dataclasses
import io
import json
import shlex
import sys
from pathlib import Path
from typing import NoReturn

import torch

from model.device import to_cpu
from model.io import atomic_write_bytes, atomic_write_text
from model.paths import runs_dir

# What a resumed run may change: how long it runs, and how (not what it computes).
RESUMABLE_CHANGES = ("iters", "threads", "cache_dir", "device")


def command_line(argv: list[str] | None = None) -> str:
    argv = sys.argv[1:] if argv is None else argv
    return "airloc " + " ".join(shlex.quote(a) for a in argv)


def default_run_dir(kind: str, dataset_name: str, tag: str = "") -> Path:
    return runs_dir() / f"{kind}-{dataset_name}{'-' + tag if tag else ''}"


class Run:
    def __init__(self, path: Path):
        self.path = Path(path)

    # -- starting ------------------------------------------------------------------------------
    @classmethod
    def start(cls, path, args, resume: bool = False, overwrite: bool = False,
              command: str | None = None) -> tuple["Run", dict | None]:
        """A new run (or the state of the one to resume). The resumed run must have been
        started with the same hyperparameters, except for the number of iterations."""
        run = cls(path)
        state_file = run.path / "state.pt"
        if resume:
            if not state_file.exists():
                raise FileNotFoundError(f"{run.path}: nothing to resume (no state.pt); start it without --resume")
            diff = settings_diff(run.path, args)
            if diff:
                raise ValueError(f"{run.path} was started with other settings ({', '.join(diff)}); "
                                 f"resume it with the same ones, or start a new run")
            return run, torch.load(state_file, map_location="cpu", weights_only=True)
        if run.path.exists() and any(run.path.iterdir()):
            if not overwrite:
                raise FileExistsError(f"{run.path} already holds a run: continue it with --resume, "
                                      f"replace it with --overwrite, or name another with --run")
            for f in run.path.iterdir():
                if f.is_file():
                    f.unlink()
        run.path.mkdir(parents=True, exist_ok=True)
        atomic_write_text(run.path / "args.json", json.dumps(
            {"args": _jsonable(dataclasses.asdict(args)), "command": command or command_line()}, indent=1))
        return run, None

    # -- during training -----------------------------------------------------------------------
    def log(self, record: dict) -> None:
        with open(self.path / "log.jsonl", "a") as f:
            f.write(json.dumps(record) + "\n")

    def truncate_log(self, iteration: int) -> None:
        """On resume: forget what was logged after the state being resumed."""
        p = self.path / "log.jsonl"
        if p.exists():
            keep = [ln for ln in p.read_text().splitlines() if ln and json.loads(ln).get("iter", 0) <= iteration]
            atomic_write_text(p, "".join(ln + "\n" for ln in keep))

    def read_log(self) -> list[dict]:
        p = self.path / "log.jsonl"
        return [json.loads(ln) for ln in p.read_text().splitlines() if ln] if p.exists() else []

    def save_state(self, state: dict) -> None:
        buf = io.BytesIO()
        torch.save(to_cpu(state), buf)
        atomic_write_bytes(self.path / "state.pt", buf.getvalue())

    def interrupted(self, iteration: int) -> NoReturn:
        """After the loop saved its state on Ctrl-C: say how to go on, and stop."""
        print(f"interrupted at iteration {iteration}; continue with --resume (run {self.path})")
        raise KeyboardInterrupt

    # -- at the end ----------------------------------------------------------------------------
    def publish_best(self, kind: str, out: str | Path | None) -> Path:
        """The run's best checkpoint, also copied to `out` (--out) when one is given."""
        best = self.path / "best.pt"
        if out:
            from model import checkpoint

            ck = checkpoint.load(best)
            checkpoint.save(out, kind, ck["config"], ck["state_dict"], ck["meta"])
        return best


def settings_diff(path, args) -> list[str]:
    """The settings (Args fields) the run in folder `path` was started with that differ from
    `args`, but those a resume may change (RESUMABLE_CHANGES)."""
    saved = json.loads((Path(path) / "args.json").read_text())["args"]
    now = _jsonable(dataclasses.asdict(args))
    # a field added after the run started ran as its default
    defaults = _jsonable({f.name: f.default for f in dataclasses.fields(args)
                          if f.default is not dataclasses.MISSING})
    return sorted(k for k in set(saved) | set(now)
                  if k not in RESUMABLE_CHANGES and saved.get(k, defaults.get(k)) != now.get(k))


def step_lr(opt: torch.optim.Optimizer, lr: float, lr_drop: float, iters: int, it: int) -> None:
    """The step schedule: `lr`, then 10x lower for the last (1 - lr_drop) of the iterations.
    A parameter group with its own "base_lr" (a fine-tuned embedder's) follows it instead."""
    for group in opt.param_groups:
        group["lr"] = group.get("base_lr", lr) * (0.1 if it >= lr_drop * iters else 1.0)


def _jsonable(d: dict) -> dict:
    return json.loads(json.dumps(d, default=str))


class StopFlag:
    """Ctrl-C (SIGINT) during training asks the loop to stop at the next iteration boundary,
    so the state it saves is a consistent one; a second Ctrl-C interrupts at once."""

    def __init__(self):
        self.requested = False

    def __enter__(self):
        import signal

        self._old = signal.getsignal(signal.SIGINT)

        def handler(signum, frame):
            if self.requested:
                raise KeyboardInterrupt
            self.requested = True

        try:
            signal.signal(signal.SIGINT, handler)
            self._installed = True
        except ValueError:   # not the main thread: leave Ctrl-C alone
            self._installed = False
        return self

    def __exit__(self, *exc):
        import signal

        if self._installed:
            signal.signal(signal.SIGINT, self._old)
        return False
