"""An evaluation's runs as parallel processes: `airloc eval ... --jobs N`.

A run (one agent at one T in one mode) is independent of every other and writes its own files
(`EvalFolder.write_unit`, atomically), so N of them can play at once, each in a process of its
own with --threads torch threads. The parent builds and claims every agent first, as a sequential
evaluation does; a worker rebuilds its agent from the same spec, plays the run's games through the
same play loop and writes the unit. Games and trajectories are those of the sequential path (the
run's games come from the same lists, each game's random stream from its index): only the
`think_ms` timings differ, since N runs share the machine. Processes are spawned, not forked (a
forked torch with its thread pools started can hang), and each keeps its opened dataset between
the runs it is given. An interruption or a failed run stops the others; the units already written
stay, and the same command resumes.
"""

from __future__ import annotations

import multiprocessing
import time
from collections.abc import Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path

from model.agents.registry import AgentSpec

_DATASETS: dict = {}     # this worker's opened datasets, by path


@dataclass(frozen=True)
class Run:
    """One unit to play: what a worker needs to rebuild the agent and the games."""
    dataset: str
    spec: AgentSpec
    T: int
    mode: str
    folder: str                       # the EvalFolder (fixed lists) or DenseFolder it is written to
    split: str
    dense: tuple | None = None        # (pairs per difficulty, pair seed) for the dense protocol
    threads: int = 1
    device: str | None = None


def play_run(run: Run) -> None:
    """Play `run` and write its unit (in a worker)."""
    import torch

    from model.agents import registry
    from model.data.dataset import PreparedDataset

    torch.set_num_threads(run.threads)
    ds = _DATASETS.get(run.dataset)
    if ds is None:
        ds = _DATASETS[run.dataset] = PreparedDataset.open(run.dataset)
    agent = registry.build(run.spec, device=run.device)
    t0 = time.perf_counter()
    if run.dense is None:
        from model.eval.evaluate import EvalFolder, play_unit

        trajs = play_unit(agent, ds, ds.games(run.split, run.T), run.mode)
        EvalFolder(Path(run.folder)).write_unit(agent.name, run.T, run.mode, agent, trajs)
    else:
        from model.eval.dense import DenseFolder, dense_games, play_dense

        games = dense_games(ds, run.split, run.T, *run.dense)
        trajs = play_dense(agent, ds, games, run.mode)
        wall = time.perf_counter() - t0
        DenseFolder(Path(run.folder)).write_unit(agent.name, run.T, run.mode, agent, trajs, wall_s=wall)


def play_runs(runs: list[Run], jobs: int) -> Iterator[Run]:
    """Play `runs` in at most `jobs` processes (checked >= 1 by EvalOptions); yields each run as it
    finishes. The first failure (or Ctrl-C) cancels the runs not started and is raised once the
    running ones stop."""
    with ProcessPoolExecutor(max_workers=min(jobs, len(runs)),
                             mp_context=multiprocessing.get_context("spawn")) as pool:
        pending = {pool.submit(play_run, r): r for r in runs}
        try:
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for f in done:
                    f.result()
                    yield pending.pop(f)
        except BaseException:
            for f in pending:
                f.cancel()
            raise
