"""The dense evaluation protocol: many more games on the same areas, paired across agents.

The fixed lists (one game per difficulty per area) stay the table that compares with the work and
what humans play; on Dubai's test split they are 176 games from 9 source images, too few to
tell close agents apart. The dense protocol plays, for every area of the split,

    every start/goal pair at each Chebyshev distance 1..4 (or K per distance per area, drawn
    with a fixed seed: `pairs_per_difficulty`, `pair_seed`),
    under each of the 8 symmetries of the square area (4 quarter turns, with and without a
    left-right mirror): the area image (and its building mask) is transformed, and the start and
    goal cells with it, so each game is the same search problem on a new-looking area,

and every agent plays exactly the same games (paired). It reports each agent's success and step
ratio with 95% intervals from a cluster bootstrap over the split's source images (areas cut from
one image are not independent), and, for every pair of agents, the paired difference in success
with its cluster-bootstrap interval. The same agents are also played on the fixed lists, where
each pair gets McNemar's exact test.

A symmetry is recorded in the game itself: the game's area id is `<area id>~<symmetry>` (e.g.
`tile-1-...~rot90-flip`), and start/goal are cells of the transformed area, so a trajectory
stays a complete, replayable record (`symmetric_context` rebuilds what the agent saw).

Output folder (`airloc eval DATASET --protocol dense --out DIR`):

    DIR/fixed/         an ordinary `airloc eval` folder: the same agents on the fixed lists
    DIR/dense/         config.json (dataset, split, protocol parameters), agents.json,
                       trajectories/<agent>/T<T>-<mode>.jsonl, units/<agent>/T<T>-<mode>.json
    DIR/dense.json     the report; DIR/dense.md its tables

Units (one agent at one T in one mode) already in the folder are skipped, as in `evaluate`.
"""

from __future__ import annotations

import itertools
import json
import time
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from model.agents.base import Agent, GameContext
from model.agents.play import play
from model.agents.registry import AgentSpec, build_all, identity
from model.data.dataset import PreparedDataset
from model.env import symmetry
from model.env.grid import Cell, Grid
from model.eval.evaluate import ARGMAX, EvalFolder, EvalOptions, evaluate, game_rng, modes_for, parallel_run
from model.eval.parallel import play_runs
from model.eval.metrics import step_ratio, summarize
from model.eval.paired import ClusterBootstrap, mcnemar
from model.io import atomic_write_text
from model.records import GameSpec, Trajectory

SEP = "~"


# -- the 8 symmetries of a square area --------------------------------------------------------------

@dataclass(frozen=True)
class Symmetry:
    """Mirror left-right (if `flip`), then turn `quarter_turns` times counter-clockwise (np.rot90).

    The transforms themselves are `model.env.symmetry`'s (the one place the project's symmetries
    live); this names them the way the dense games record them."""

    quarter_turns: int = 0
    flip: bool = False

    @property
    def name(self) -> str:
        return f"rot{90 * self.quarter_turns}" + ("-flip" if self.flip else "")

    @property
    def code(self) -> int:
        """The `model.env.symmetry` code of this symmetry."""
        return symmetry.from_rotation(self.quarter_turns, self.flip)

    @classmethod
    def parse(cls, name: str) -> "Symmetry":
        for s in SYMMETRIES:
            if s.name == name:
                return s
        raise ValueError(f"unknown symmetry {name!r}: one of {', '.join(s.name for s in SYMMETRIES)}")

    def cell(self, cell: Cell, n: int) -> Cell:
        """Where cell (row, col) of an n x n grid lands."""
        r, c = symmetry.to_source(int(cell[0]), int(cell[1]), symmetry.inverse(self.code), n, n)
        return int(r), int(c)

    def image(self, a: np.ndarray) -> np.ndarray:
        """The same transform of an image [..., H, W] (an area C x A x A, a mask A x A)."""
        return np.ascontiguousarray(symmetry.transform(np.asarray(a), self.code))


SYMMETRIES: tuple[Symmetry, ...] = tuple(Symmetry(k, f) for f in (False, True) for k in range(4))
IDENTITY = SYMMETRIES[0]


def check_symmetric(grid: Grid) -> None:
    """The 8 symmetries map the grid's patches onto each other only for a square grid centred in
    the area to the pixel."""
    extent = grid.rows * grid.patch + (grid.rows - 1) * grid.gap
    if grid.rows != grid.cols or (grid.area_px - extent) % 2:
        raise ValueError(f"the dense protocol needs a square grid centred in the area; this one is "
                         f"{grid.rows}x{grid.cols} with {grid.area_px - extent} px of margin")


def symmetric_area_id(area_id: str, sym: Symmetry) -> str:
    return f"{area_id}{SEP}{sym.name}"


def split_area_id(area_id: str) -> tuple[str, Symmetry]:
    base, sep, name = area_id.rpartition(SEP)
    return (base, Symmetry.parse(name)) if sep else (area_id, IDENTITY)


def symmetric_context(dataset: PreparedDataset, game: GameSpec, cache: dict | None = None) -> GameContext:
    """What an agent sees in a dense game: the area (and mask) under the game's symmetry."""
    base, sym = split_area_id(game.area_id)
    key = (base, sym)
    if cache is not None and key in cache:
        area, mask = cache[key]
    else:
        i = dataset.index_of(base)
        area = sym.image(dataset.areas[i])
        mask = sym.image(dataset.building_mask(i)) if dataset.building_class is not None and \
            dataset.masks is not None else None
        if cache is not None:
            cache.clear()          # games come area by area, symmetry by symmetry: one entry is enough
            cache[key] = (area, mask)
    return GameContext(area=area, grid=dataset.grid, start=game.start, goal=game.goal, max_moves=game.max_moves,
                       building_mask=mask)


# -- the games ------------------------------------------------------------------------------------

def chosen_pairs(grid: Grid, area_id: str, d: int, per_difficulty: int | None, seed: int) -> list[tuple[Cell, Cell]]:
    """Every (start, goal) pair at distance d, or `per_difficulty` of them drawn without replacement
    from a stream fixed by (seed, area id, d): the same pairs whatever else is in the dataset."""
    pairs = grid.pairs_at_distance(d)
    if per_difficulty is None or per_difficulty >= len(pairs):
        return pairs
    rng = np.random.default_rng([seed, zlib.crc32(area_id.encode()), d])
    return [pairs[j] for j in sorted(rng.choice(len(pairs), size=per_difficulty, replace=False))]


def dense_games(dataset: PreparedDataset, split: str, max_moves: int = 10, per_difficulty: int | None = None,
                seed: int = 0) -> list[GameSpec]:
    """The dense list: area by area, symmetry by symmetry, difficulty 1..max, pair by pair."""
    grid = dataset.grid
    check_symmetric(grid)
    n = grid.rows
    out = []
    for i in dataset.split_indices(split):
        area_id = dataset.area_ids[i]
        pairs = [p for d in range(1, grid.max_distance + 1) for p in chosen_pairs(grid, area_id, d, per_difficulty, seed)]
        for sym in SYMMETRIES:
            out += [GameSpec(dataset.hash, symmetric_area_id(area_id, sym), sym.cell(s, n), sym.cell(g, n), max_moves,
                             None, split) for s, g in pairs]
    return out


def source_of(dataset: PreparedDataset) -> dict[str, str]:
    """Area id -> the source image it was cut from (the bootstrap's cluster)."""
    return {a["id"]: str(a.get("source", a["id"])) for a in dataset.manifest["areas"]}


# -- running -------------------------------------------------------------------------------------

@dataclass(frozen=True)
class DenseOptions:
    split: str = "test"
    max_moves: tuple[int, ...] = (10,)
    per_difficulty: int | None = None   # pairs per difficulty per area (None: all of them)
    pair_seed: int = 0
    stochastic: bool = False
    seeds: int = 1                      # seeds per sampled agent: each game has its own stream already
    resamples: int = 2000
    bootstrap_seed: int = 0
    reference: str | None = None        # the agent the first paired table compares with (default: first)
    groups: tuple[tuple[str, tuple[str, ...]], ...] = ()   # (name, member agents): e.g. one agent's training seeds
    overwrite: bool = False
    progress: bool = True
    jobs: int = 1                       # runs played at once (model/eval/parallel.py)

    def __post_init__(self):
        if self.per_difficulty is not None and self.per_difficulty < 1:
            raise ValueError(f"--pairs-per-difficulty must be at least 1, got {self.per_difficulty}")
        EvalOptions(self.split, self.max_moves, self.stochastic, self.seeds, jobs=self.jobs)   # the same checks

    @property
    def eval_options(self) -> EvalOptions:
        return EvalOptions(split=self.split, max_moves=self.max_moves, stochastic=self.stochastic, seeds=self.seeds,
                           overwrite=self.overwrite, progress=self.progress, jobs=self.jobs)

    @property
    def protocol(self) -> dict:
        return {"protocol": "dense", "pairs_per_difficulty": self.per_difficulty, "pair_seed": self.pair_seed,
                "symmetries": [s.name for s in SYMMETRIES]}


class DenseFolder(EvalFolder):
    KEYS = ("dataset_hash", "split", "protocol", "pairs_per_difficulty", "pair_seed", "symmetries")

    def bind(self, dataset: PreparedDataset, split: str, protocol: dict | None = None) -> None:
        want = {"dataset": dataset.name, "dataset_path": str(dataset.path), "dataset_hash": dataset.hash,
                "split": split, **(protocol or {})}
        have = self._read("config.json", None)
        if have is None:
            atomic_write_text(self.root / "config.json", json.dumps(want, indent=1) + "\n")
            return
        for key in self.KEYS:
            if have.get(key) != want.get(key):
                raise ValueError(f"{self.root} holds a dense evaluation with {key} = {have.get(key)!r}; this one has "
                                 f"{want.get(key)!r}: use another --out")

    def write_unit(self, name: str, T: int, mode: str, agent: Agent, trajectories: list[Trajectory],
                   wall_s: float | None = None) -> None:
        super().write_unit(name, T, mode, agent, trajectories)
        if wall_s is not None:
            _, unit = self.unit_paths(name, T, mode)
            rec = json.loads(unit.read_text())
            rec["wall_s"] = wall_s
            atomic_write_text(unit, json.dumps(rec, indent=1) + "\n")


def play_dense(agent: Agent, dataset: PreparedDataset, games: list[GameSpec], mode: str, progress: bool = False,
               desc: str = "") -> list[Trajectory]:
    deterministic = mode == ARGMAX
    cache: dict = {}
    if games:   # warm-up, not timed
        play(agent, symmetric_context(dataset, games[0], cache), games[0], deterministic, game_rng(mode, 0))
    return [play(agent, symmetric_context(dataset, g, cache), g, deterministic, game_rng(mode, i))
            for i, g in enumerate(tqdm(games, desc=desc, leave=False, disable=not progress, unit="game"))]


def evaluate_dense(dataset: PreparedDataset | str | Path, specs: list[str | AgentSpec], out: Path,
                   opts: DenseOptions = DenseOptions()) -> dict:
    """The fixed lists (`out/fixed`) and the dense games (`out/dense`) for every agent; the paired
    report (`out/dense.json`, `out/dense.md`)."""
    ds = dataset if isinstance(dataset, PreparedDataset) else PreparedDataset.open(dataset)
    out = Path(out)
    agents = build_all(specs)
    if not agents:
        raise ValueError("no agents to evaluate")
    names = [a.name for _, a in agents]
    names += [n for n in DenseFolder(out / "dense").agents if n not in names]   # earlier calls' agents stay paired
    check_groups(opts.groups, names)        # before any game is played: a typo costs nothing
    evaluate(ds, [spec for spec, _ in agents], out / "fixed", opts.eval_options)
    games = {T: dense_games(ds, opts.split, T, opts.per_difficulty, opts.pair_seed) for T in opts.max_moves}
    folder = DenseFolder(out / "dense")
    folder.bind(ds, opts.split, opts.protocol)
    for spec, agent in agents:
        folder.claim(agent.name, identity(spec), opts.overwrite)
    eo = opts.eval_options
    plan = [(spec, agent, T, mode) for spec, agent in agents for T in opts.max_moves for mode in modes_for(agent, eo)]
    todo = [p for p in plan if opts.overwrite or not folder.done(p[1].name, p[2], p[3])]
    if opts.progress:
        tqdm.write(f"dense protocol: {len(games[opts.max_moves[0]])} games per run; "
                   f"{len(plan) - len(todo)} of {len(plan)} runs already in {folder.root}")
    if opts.jobs > 1 and len(todo) > 1:
        runs = [parallel_run(ds, spec, T, mode, folder.root, opts.split, (opts.per_difficulty, opts.pair_seed))
                for spec, _, T, mode in todo]
        for _ in tqdm(play_runs(runs, opts.jobs), total=len(runs), desc="dense runs", disable=not opts.progress,
                      unit="run"):
            pass
        return write_dense_report(out, ds, names, opts)
    for _, agent, T, mode in tqdm(todo, desc="dense runs", disable=not opts.progress, unit="run"):
        t0 = time.perf_counter()
        trajs = play_dense(agent, ds, games[T], mode, opts.progress, f"{agent.name} T={T} {mode}")
        folder.write_unit(agent.name, T, mode, agent, trajs, wall_s=time.perf_counter() - t0)
    return write_dense_report(out, ds, names, opts)


# -- the report ----------------------------------------------------------------------------------

def _runs(folder: EvalFolder, names: list[str], Ts) -> dict[tuple[str, int], dict]:
    """(agent, T) -> {"play", "modes", "per_mode": [trajectories per mode]} (argmax, or every seed)."""
    by: dict[tuple[str, int], list[dict]] = {}
    for u in folder.units():
        if u["agent"] in names and u["T"] in Ts:
            by.setdefault((u["agent"], u["T"]), []).append(u)
    out = {}
    for key, units in by.items():
        det = [u for u in units if u["mode"] == ARGMAX]
        use = det or sorted((u for u in units if u["mode"] != ARGMAX), key=lambda u: int(u["mode"][4:]))
        out[key] = {"play": "deterministic" if det else "stochastic", "modes": [u["mode"] for u in use],
                    "per_mode": [folder.trajectories(u) for u in use],
                    "wall_s": sum(u.get("wall_s") or 0.0 for u in use) or None}
    return out


def _per_game(per_mode: list[list[Trajectory]]) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray]:
    """Game keys, per-game success (mean over modes), and per game the sum of the step ratios of
    the modes that solved it and their count: pooled over modes, the step ratio is then
    sum / count over all games, as `summarize` pools it."""
    keys = [t.game.key for t in per_mode[0]]
    for ts in per_mode[1:]:
        if [t.game.key for t in ts] != keys:
            raise ValueError("the modes of one agent played different games")
    ok = np.array([[t.success for t in ts] for ts in per_mode], dtype=np.float64).mean(0)
    sr = np.array([[np.nan if step_ratio(t) is None else step_ratio(t) for t in ts] for ts in per_mode],
                  dtype=np.float64).reshape(len(per_mode), len(keys))
    return keys, ok, np.nansum(sr, axis=0), (~np.isnan(sr)).sum(axis=0).astype(np.float64)


def _pct(ci):
    return None if ci is None else (100 * ci[0], 100 * ci[1])


def check_groups(groups, names: list[str]) -> None:
    """Every member of every --group must be one of the agents (a misspelt one would drop the
    whole group from the report without a word)."""
    for g, members in groups:
        unknown = [m for m in members if m not in names]
        if unknown:
            raise ValueError(f"--group {g}: {', '.join(map(repr, unknown))} "
                             f"{'is not an agent' if len(unknown) == 1 else 'are not agents'} of this "
                             f"evaluation (its agents: {', '.join(names)})")


def dense_report(out: Path, ds: PreparedDataset, names: list[str], opts: DenseOptions) -> dict:
    out = Path(out)
    check_groups(opts.groups, names)
    fixed_f, dense_f = EvalFolder(out / "fixed"), DenseFolder(out / "dense")
    Ts = list(opts.max_moves)
    dense_runs, fixed_runs = _runs(dense_f, names, Ts), _runs(fixed_f, names, Ts)
    src = source_of(ds)
    results, pairs = [], []
    boot_info = {}
    for T in Ts:
        present = [n for n in names if (n, T) in dense_runs]
        if not present:
            continue
        games = dense_runs[present[0], T]["per_mode"][0]
        bases = [split_area_id(t.game.area_id)[0] for t in games]
        by_source = ClusterBootstrap([src.get(b, b) for b in bases], opts.resamples, opts.bootstrap_seed)
        by_area = ClusterBootstrap(bases, opts.resamples, opts.bootstrap_seed)
        boot_info = {"source_images": by_source.describe("source images"), "areas": by_area.describe("areas")}
        groups = {}
        for g, members in opts.groups:     # a group: its members' runs as if they were one agent's seeds
            if g in names or g in groups:
                raise ValueError(f"group name {g!r} is already an agent's or another group's name")
            if members and all(m in present for m in members):
                groups[g] = list(members)
                dense_runs[g, T] = {"play": "group", "modes": list(members), "wall_s": None,
                                    "per_mode": [dense_runs[m, T]["per_mode"][0] for m in members]}
                if all((m, T) in fixed_runs for m in members):
                    fixed_runs[g, T] = {"play": "group", "modes": list(members),
                                        "per_mode": [fixed_runs[m, T]["per_mode"][0] for m in members]}
        present = present + list(groups)
        per = {}
        for n in present:
            run = dense_runs[n, T]
            keys, ok, sr_sum, sr_n = _per_game(run["per_mode"])
            if keys != [t.game.key for t in games]:
                raise ValueError(f"{n} played other dense games than {present[0]} at T = {T}: rerun with --overwrite")
            per[n] = ok
            s = summarize([t for ts in run["per_mode"] for t in ts]).to_dict()
            fixed = fixed_runs.get((n, T))
            f_sum = summarize([t for ts in fixed["per_mode"] for t in ts]).to_dict() if fixed else None
            spread = None
            if n in groups:   # success % of each member (dense, fixed) and their sd
                f_each = [summarize(ts).success_pct for ts in fixed["per_mode"]] if fixed else []
                d_each = [100 * float(np.mean([t.success for t in ts])) for ts in run["per_mode"]]
                spread = {"members": groups[n], "dense_success_pct": d_each, "fixed_success_pct": f_each,
                          "dense_sd": float(np.std(d_each, ddof=1)) if len(d_each) > 1 else None,
                          "fixed_sd": float(np.std(f_each, ddof=1)) if len(f_each) > 1 else None}
            results.append({
                "agent": n, "T": T, "play": run["play"], "modes": run["modes"], "wall_s": run["wall_s"],
                "group": spread,
                "dense": {"games": len(keys), "success_pct": 100 * float(ok.mean()) if len(ok) else None,
                          "success_ci95_source_images": _pct(by_source.mean_ci(ok)),
                          "success_ci95_areas": _pct(by_area.mean_ci(ok)),
                          "step_ratio": float(sr_sum.sum() / sr_n.sum()) if sr_n.sum() else None,
                          "step_ratio_ci95_source_images": by_source.ratio_ci(sr_sum, sr_n),
                          "summary": s},
                "fixed": ({"play": fixed["play"], "modes": fixed["modes"], "summary": f_sum} if fixed else None)})
        for a, b in itertools.combinations(present, 2):
            if set(groups.get(a, [a])) & set(groups.get(b, [b])):
                continue          # a group against its own member is not a comparison
            d = per[a] - per[b]
            row = {"a": a, "b": b, "T": T,
                   "dense": {"games": len(d), "difference_pct": 100 * float(d.mean()),
                             "ci95_source_images": _pct(by_source.mean_ci(d)), "ci95_areas": _pct(by_area.mean_ci(d))},
                   "fixed": None}
            fa, fb = fixed_runs.get((a, T)), fixed_runs.get((b, T))
            if fa and fb and (a in groups or b in groups):   # a group's outcome is a share: no McNemar
                fok = [np.mean([[t.success for t in ts] for ts in f["per_mode"]], 0) for f in (fa, fb)]
                row["fixed"] = {"difference_pct": 100 * float(np.mean(fok[0] - fok[1])), "modes": None,
                                "a_only": None, "b_only": None, "p_value": None}
            elif fa and fb:   # McNemar on one outcome per game: argmax, or a sampled agent's first seed
                ta, tb = fa["per_mode"][0], fb["per_mode"][0]
                if [t.game.key for t in ta] == [t.game.key for t in tb]:
                    sa, sb = [t.success for t in ta], [t.success for t in tb]
                    row["fixed"] = {"difference_pct": 100 * (np.mean(sa) - np.mean(sb)), "modes": [fa["modes"][0],
                                    fb["modes"][0]], **mcnemar(sa, sb)}
            pairs.append(row)
    n_areas = len(ds.split_indices(opts.split))
    sources = sorted({src[ds.area_ids[i]] for i in ds.split_indices(opts.split)})
    return {"config": {"dataset": ds.name, "dataset_path": str(ds.path), "dataset_hash": ds.hash,
                       "split": opts.split, **opts.protocol, "areas": n_areas, "source_images": len(sources),
                       "games_per_run": {str(T): len(dense_games(ds, opts.split, T, opts.per_difficulty,
                                                                 opts.pair_seed)) for T in Ts},
                       "fixed_games_per_run": len(ds.games(opts.split)), "bootstrap": boot_info,
                       "reference": opts.reference or (names[0] if names else None),
                       "groups": {g: list(m) for g, m in opts.groups}},
            "agents": names, "results": results, "pairs": pairs}


def write_dense_report(out: Path, ds: PreparedDataset, names: list[str], opts: DenseOptions) -> dict:
    from model.eval.tables import dense_markdown

    rep = dense_report(out, ds, names, opts)
    atomic_write_text(Path(out) / "dense.json", json.dumps(rep, indent=1) + "\n")
    atomic_write_text(Path(out) / "dense.md", dense_markdown(rep))
    return rep
