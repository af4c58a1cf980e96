"""A training run's folder under runs/ and the bookkeeping every trainer's loop shares.

    runs/<name>/args.json    the typed hyperparameters and the command line (written once)
    runs/<name>/log.jsonl    one line per logged point (validation, losses)
    runs/<name>/state.pt     everything a resume needs: weights, optimiser, RNG, iteration
    runs/<name>/best.pt, final.pt   product checkpoints (model/checkpoint.py)

Every file is written atomically; an interrupted run resumes from its last state.pt and
reproduces the uninterrupted run (same seeds, same RNG stream, same optimiser state). state.pt
holds CPU tensors whatever device the run trains on, and is loaded with map_location="cpu".

`Run` is the folder; `Bookkeeper` is what each trainer's loop does besides training (resume,
the resumable state every --save-every steps and on Ctrl-C, best.pt by validation, final.pt and
--out), so that the four loops (model/train/embedder.py, which also trains the Global classifier,
reinforce.py, unet.py) each read top to bottom in their own file and only say what they train.
"""

from __future__ import annotations

import dataclasses
import io
import json
import shlex
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import NoReturn

import torch
from tqdm import tqdm

from model import checkpoint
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


def run_folder(kind: str, args, dataset_name: str) -> Path:
    """The folder of a run of `args` (a trainer's Args): its --run, or runs/<kind>-<dataset>[-<tag>],
    the tag being the agent's --name, and "seg" for an embedder or Global classifier with --seg gt.
    One rule for the trainers and for --seeds (model/train/seeds.py)."""
    if args.run:
        return Path(args.run)
    if kind == "agent":
        tag = args.name
    elif kind in ("embedder", "global"):
        tag = "seg" if args.seg == "gt" else ""
    else:
        tag = ""
    return default_run_dir(kind, dataset_name, tag)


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
            ck = checkpoint.load(best)
            checkpoint.save(out, kind, ck["config"], ck["state_dict"], ck["meta"])
        return best


class Bookkeeper:
    """Where a training loop is (`it`, the best validation score so far, the wall time) and
    what every trainer does besides training. A trainer's loop, top to bottom:

        run, state = Run.start(folder, args, resume, overwrite)      # refuses a resume with other settings
        ... the data, the network, the optimiser, the generator ...
        book = Bookkeeper(run, "unet", cfg, net, opt, gen, meta)
        book.resume(state)                         # weights, optimiser, generator, iteration, best, wall time
        with book.loop(args.iters, "train unet", progress):     # the clock, the progress bar, Ctrl-C
            while book.it < args.iters:
                book.stop_if_requested()           # after Ctrl-C: save state.pt, say how to resume, stop
                step_lr(opt, args.lr, args.lr_drop, args.iters, book.it)
                ... one optimiser step ...
                book.step()
                if book.due(args.val_every):
                    v = ...validation...
                    book.validated({"loss": loss.item()}, v, score=v["val_iou"])   # log.jsonl; best.pt if best
                if book.due(args.save_every):
                    book.save_state()              # state.pt
        return book.finish(args.out)               # final.pt; best.pt copied to --out

    state.pt holds {model_key: the weights, "opt", "rng", "iter", "best", "wall_s"} and what
    `extra_state()` returns (the agent's training averages since the last validation point), in
    the same format as before this class existed, so a run started earlier resumes."""

    def __init__(self, run: Run, kind: str, cfg, model: torch.nn.Module, opt: torch.optim.Optimizer,
                 gen: torch.Generator, meta: dict, model_key: str = "net",
                 extra_state: Callable[[], dict] | None = None):
        self.run, self.kind, self.cfg, self.model, self.opt, self.gen = run, kind, cfg, model, opt, gen
        self.meta, self.model_key, self.extra_state = meta, model_key, extra_state
        self.it, self.best, self.wall_s = 0, -1.0, 0.0
        self.iters = 0
        self.bar: tqdm | None = None
        self._t0 = time.perf_counter()
        self._stop: StopFlag | None = None

    def resume(self, state: dict | None) -> dict:
        """Go on from `state` (what Run.start read from state.pt; None: a new run, nothing to do):
        the weights, the optimiser, the generator, the iteration, the best score and the wall time;
        what was logged after that iteration is forgotten. Returns `state` (or {}), for the
        trainer's own entries."""
        if state is None:
            return {}
        self.model.load_state_dict(state[self.model_key])
        self.opt.load_state_dict(state["opt"])
        self.gen.set_state(state["rng"])
        self.it, self.best, self.wall_s = state["iter"], state["best"], state["wall_s"]
        self.run.truncate_log(self.it)
        return state

    @contextmanager
    def loop(self, iters: int, desc: str, progress: bool = True) -> Iterator["Bookkeeper"]:
        """Around the loop: the wall clock (going on from a resumed run's), the progress bar, and
        Ctrl-C asking the loop to stop at the next iteration boundary (StopFlag)."""
        self.iters = iters
        self.bar = tqdm(total=iters, initial=self.it, desc=desc, disable=not progress, unit="it")
        self._t0 = time.perf_counter() - self.wall_s
        try:
            with StopFlag() as self._stop:
                yield self
        finally:
            self.bar.close()

    def clock(self) -> float:
        """The loop's wall time so far (a resumed run's before it included), kept in `wall_s`."""
        self.wall_s = time.perf_counter() - self._t0
        return self.wall_s

    def stop_if_requested(self) -> None:
        """At an iteration boundary, after Ctrl-C: save the state, say how to go on, and stop
        (KeyboardInterrupt)."""
        if self._stop is not None and self._stop.requested:
            self.save_state()
            self.bar.close()
            self.run.interrupted(self.it)

    def step(self) -> None:
        """One iteration done."""
        self.it += 1
        self.bar.update(1)

    def due(self, every: int) -> bool:
        """Every `every` iterations, and at the last one (validation, saving the state)."""
        return self.it % every == 0 or self.it == self.iters

    def save(self, name: str, extra: dict) -> Path:
        """A product checkpoint of the model in the run folder (best.pt, final.pt), its meta
        the run's plus `extra`."""
        return checkpoint.save(self.run.path / name, self.kind, self.cfg, self.model.state_dict(),
                               {**self.meta, **extra})

    def validated(self, train: dict, val: dict, score: float) -> dict:
        """A validation point: logged (iteration, the training numbers `train`, the validation
        numbers `val`, wall time) and, where `score` beats every earlier one, kept as best.pt.
        Returns the log record."""
        wall = round(self.clock(), 1)
        rec = {"iter": self.it, **train, **val, "wall_s": wall}
        self.run.log(rec)
        if score > self.best:
            self.best = score
            self.save("best.pt", {"iter": self.it, **val, "wall_s": wall})
        return rec

    def save_state(self) -> None:
        """state.pt: everything --resume needs to go on as if the run had not stopped."""
        self.clock()
        self.run.save_state({self.model_key: self.model.state_dict(), "opt": self.opt.state_dict(),
                             "rng": self.gen.get_state(), "iter": self.it, "best": self.best, "wall_s": self.wall_s,
                             **(self.extra_state() if self.extra_state is not None else {})})

    def finish(self, out: str | Path | None) -> Path:
        """After the loop: final.pt, and the best checkpoint (copied to `out` when given)."""
        self.save("final.pt", {"iter": self.it, "wall_s": round(self.wall_s, 1)})
        return self.run.publish_best(self.kind, out)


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
