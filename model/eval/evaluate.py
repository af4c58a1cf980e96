"""Run agents on a prepared dataset's fixed game lists and keep every game they played.

An output folder holds one evaluation of one dataset split:

    config.json                       dataset (name, path, hash) and split it belongs to
    agents.json                       name -> what the agent is (kind, checkpoint and its sha256)
    trajectories/<agent>/T<T>-<mode>.jsonl   every game, as `model.records` trajectories
    units/<agent>/T<T>-<mode>.json           that run's identity and metrics (written last)
    eval.json, results.md             the aggregate over everything in the folder

A unit is one agent at one T in one mode: `argmax` (deterministic) or `seed<k>` (moves
sampled from the policy with seed k). Units already in the folder are skipped, so an
interrupted or extended evaluation picks up where it stopped. Every file is written atomically.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from model.agents.base import Agent
from model.agents.play import context_for, play
from model.agents.registry import AgentSpec, build_all, identity
from model.data.dataset import PreparedDataset
from model.eval.metrics import Summary, success_spread, summarize
from model.eval.parallel import Run, play_runs
from model.io import atomic_write_text
from model.records import Trajectory, load_trajectories, save_trajectories

ARGMAX = "argmax"


@dataclass(frozen=True)
class EvalOptions:
    split: str = "test"
    max_moves: tuple[int, ...] = (10,)
    stochastic: bool = False        # sample moves from the policy (seeded) instead of the argmax
    seeds: int = 5                  # seeds per stochastic agent (Privileged Random is always stochastic)
    overwrite: bool = False         # redo units of an agent whose checkpoint changed
    progress: bool = True
    jobs: int = 1                   # runs played at once, each in a process of its own (model/eval/parallel.py)

    def __post_init__(self):
        if not self.max_moves or any(t < 1 for t in self.max_moves):
            raise ValueError(f"T must be at least 1, got {list(self.max_moves)}")
        if self.seeds < 1:
            raise ValueError(f"--seeds must be at least 1, got {self.seeds}")
        if self.jobs < 1:
            raise ValueError(f"--jobs must be at least 1, got {self.jobs}")


def modes_for(agent: Agent, opts: EvalOptions) -> list[str]:
    """`argmax` for deterministic play; one `seed<k>` per seed for sampled play."""
    if getattr(agent, "always_stochastic", False) or (opts.stochastic and agent.kind != "jump"):
        return [f"seed{k}" for k in range(opts.seeds)]
    return [ARGMAX]


def game_rng(mode: str, game_index: int) -> np.random.Generator:
    """The same stream for a game and seed whatever else runs, so resumed runs reproduce."""
    seed = 0 if mode == ARGMAX else int(mode.removeprefix("seed"))
    return np.random.default_rng([seed, game_index])


def play_unit(agent: Agent, dataset: PreparedDataset, games, mode: str, progress: bool = False,
              desc: str = "") -> list[Trajectory]:
    """Every game once, through the one play loop."""
    deterministic = mode == ARGMAX
    if games:   # a warm-up game, so the first timed move does not pay for lazy initialisation
        play(agent, context_for(dataset, games[0]), games[0], deterministic, game_rng(mode, 0))
    return [play(agent, context_for(dataset, g), g, deterministic, game_rng(mode, i))
            for i, g in enumerate(tqdm(games, desc=desc, leave=False, disable=not progress, unit="game"))]


class EvalFolder:
    def __init__(self, root: Path):
        self.root = Path(root)

    def unit_paths(self, name: str, T: int, mode: str) -> tuple[Path, Path]:
        return (self.root / "trajectories" / name / f"T{T}-{mode}.jsonl",
                self.root / "units" / name / f"T{T}-{mode}.json")

    def _read(self, name: str, default):
        p = self.root / name
        return json.loads(p.read_text()) if p.exists() else default

    def bind(self, dataset: PreparedDataset, split: str) -> None:
        """Tie the folder to one dataset split; refuse to mix in another."""
        want = {"dataset": dataset.name, "dataset_path": str(dataset.path), "dataset_hash": dataset.hash,
                "split": split}
        have = self._read("config.json", None)
        if have is None:
            atomic_write_text(self.root / "config.json", json.dumps(want, indent=1) + "\n")
            return
        for key in ("dataset_hash", "split"):
            if have.get(key) != want[key]:
                raise ValueError(f"{self.root} holds an evaluation of {have.get('dataset')!r} split "
                                 f"{have.get('split')!r} (hash {str(have.get('dataset_hash'))[:12]}); this one is "
                                 f"{dataset.name!r} split {split!r} (hash {dataset.hash[:12]}): use another --out")

    @property
    def config(self) -> dict:
        return self._read("config.json", {})

    @property
    def agents(self) -> dict:
        return self._read("agents.json", {})

    def claim(self, name: str, ident: dict, overwrite: bool) -> None:
        """Record what `name` is here; a different agent under a known name is an error (or, with
        `overwrite`, replaces that name's old results)."""
        agents = self.agents
        old = agents.get(name)
        if old is not None and (old["kind"], old["checkpoint_sha256"]) != (ident["kind"], ident["checkpoint_sha256"]):
            if not overwrite:
                raise ValueError(f"{self.root} already has results for {name!r} made with a different agent "
                                 f"({old['kind']} {old['checkpoint'] or ''}, sha256 {str(old['checkpoint_sha256'])[:12]}); "
                                 f"pass --overwrite to redo them, name this one with =NAME, or use another --out")
            for sub in ("trajectories", "units"):
                shutil.rmtree(self.root / sub / name, ignore_errors=True)
        if old != ident:
            agents[name] = ident
            atomic_write_text(self.root / "agents.json", json.dumps(agents, indent=1) + "\n")

    def done(self, name: str, T: int, mode: str) -> bool:
        traj, unit = self.unit_paths(name, T, mode)
        return traj.exists() and unit.exists()

    def write_unit(self, name: str, T: int, mode: str, agent: Agent, trajectories: list[Trajectory]) -> None:
        traj, unit = self.unit_paths(name, T, mode)
        save_trajectories(traj, trajectories)
        record = {"agent": name, "T": T, "mode": mode, "describe": agent.describe(),
                  "trajectories": str(traj.relative_to(self.root)), "summary": summarize(trajectories).to_dict()}
        atomic_write_text(unit, json.dumps(record, indent=1) + "\n")   # last: marks the unit done

    def units(self) -> list[dict]:
        out = []
        for p in sorted((self.root / "units").glob("*/*.json")):
            u = json.loads(p.read_text())
            if (self.root / u["trajectories"]).exists():
                out.append(u)
        return out

    def trajectories(self, unit: dict) -> list[Trajectory]:
        return load_trajectories(self.root / unit["trajectories"])


def aggregate(folder: EvalFolder, order: list[str] | None = None) -> dict:
    """The report over every unit in the folder: one result per (agent, T, play mode); sampled
    modes pool all their seeds (success % is then the mean over seeds)."""
    groups: dict[tuple[str, int, str], list[dict]] = {}
    for u in folder.units():
        play_mode = "deterministic" if u["mode"] == ARGMAX else "stochastic"
        groups.setdefault((u["agent"], u["T"], play_mode), []).append(u)
    rank = {n: i for i, n in enumerate(order or [])}
    results = []
    for (name, T, play_mode), units in sorted(groups.items(), key=lambda kv: (kv[0][1], rank.get(kv[0][0], len(rank)),
                                                                              kv[0][0], kv[0][2])):
        units.sort(key=lambda u: (len(u["mode"]), u["mode"]))
        per_seed = [folder.trajectories(u) for u in units]
        pooled: Summary = summarize([t for ts in per_seed for t in ts])
        results.append({"agent": name, "T": T, "play": play_mode, "modes": [u["mode"] for u in units],
                        "seeds": len(units) if play_mode == "stochastic" else 0,
                        "success_sd_over_seeds": success_spread(per_seed) if play_mode == "stochastic" else None,
                        "describe": units[0]["describe"], "agent_identity": folder.agents.get(name),
                        "trajectories": [u["trajectories"] for u in units], "summary": pooled.to_dict()})
    return {"config": folder.config, "results": results}


def write_report(folder: EvalFolder, order: list[str] | None = None) -> dict:
    """eval.json and results.md; agents in the order they first joined the folder."""
    from model.eval.tables import markdown_report

    report = aggregate(folder, order if order is not None else list(folder.agents))
    atomic_write_text(folder.root / "eval.json", json.dumps(report, indent=1) + "\n")
    atomic_write_text(folder.root / "results.md", markdown_report(report))
    return report


def evaluate(dataset: PreparedDataset | str | Path, specs: list[str | AgentSpec], out: Path,
             opts: EvalOptions = EvalOptions()) -> dict:
    """Evaluate every agent at every T into `out`; returns the aggregate report (eval.json)."""
    ds = dataset if isinstance(dataset, PreparedDataset) else PreparedDataset.open(dataset)
    agents = build_all(specs)
    if not agents:
        raise ValueError("no agents to evaluate")
    games = {T: ds.games(opts.split, T) for T in opts.max_moves}
    if not games[opts.max_moves[0]]:
        raise ValueError(f"dataset {ds.name!r} has no games in split {opts.split!r}")
    folder = EvalFolder(out)
    folder.bind(ds, opts.split)
    for spec, agent in agents:
        folder.claim(agent.name, identity(spec), opts.overwrite)
    plan = [(spec, agent, T, mode) for spec, agent in agents for T in opts.max_moves for mode in modes_for(agent, opts)]
    todo = [p for p in plan if opts.overwrite or not folder.done(p[1].name, p[2], p[3])]
    if opts.progress and len(todo) < len(plan):
        tqdm.write(f"{len(plan) - len(todo)} of {len(plan)} runs already in {out}; skipping them")
    if opts.jobs > 1 and len(todo) > 1:
        runs = [parallel_run(ds, spec, T, mode, folder.root, opts.split) for spec, _, T, mode in todo]
        for _ in tqdm(play_runs(runs, opts.jobs), total=len(runs), desc="runs", disable=not opts.progress, unit="run"):
            write_report(folder)
        return write_report(folder)
    for spec, agent, T, mode in tqdm(todo, desc="runs", disable=not opts.progress, unit="run"):
        trajs = play_unit(agent, ds, games[T], mode, opts.progress, f"{agent.name} T={T} {mode}")
        folder.write_unit(agent.name, T, mode, agent, trajs)
        write_report(folder)   # keep the report current, so an interruption loses nothing
    return write_report(folder)


def parallel_run(ds: PreparedDataset, spec: AgentSpec, T: int, mode: str, folder: Path, split: str,
                 dense: tuple | None = None) -> Run:
    """A run for `play_runs`, with this process's torch threads and agent device."""
    import torch

    from model.agents.registry import default_device

    return Run(str(ds.path), spec, T, mode, str(folder), split, dense, torch.get_num_threads(), default_device()[0])
