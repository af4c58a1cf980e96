"""What the figures need: saved games picked for drawing, and first-move probabilities; and
the pair embedder's own accuracy on a split's neighbour pairs, one view or averaged over views.

The first-move probabilities are read off the one play loop (`play` with the first move
forced), so they are exactly what the agent would see and say in a game.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from model.agents.base import Agent, GameContext
from model.agents.play import play
from model.data.dataset import DatasetError, PreparedDataset
from model.env.grid import Cell, chebyshev
from model.records import GameSpec, Trajectory

# -- saved games ------------------------------------------------------------------------------

def load_eval_games(eval_dir: Path, T: int, agents: list[str] | None = None, dataset: str | None = None):
    """(dataset, {label: {game key: trajectory}}) for the runs at T in an eval folder. A sampled
    agent is drawn from its first seed (label "name (seed k)")."""
    from model.eval.evaluate import ARGMAX, EvalFolder
    from model.paths import resolve_dataset

    folder = EvalFolder(eval_dir)
    cfg = folder.config
    if not cfg:
        raise FileNotFoundError(f"{eval_dir} is not an evaluation folder (no config.json): run `airloc eval` first")
    ds = PreparedDataset.open(resolve_dataset(dataset) if dataset else cfg["dataset_path"])
    if ds.hash != cfg["dataset_hash"]:
        raise DatasetError(f"{ds.path} has hash {ds.hash[:12]}, but {eval_dir} evaluated {cfg['dataset_hash'][:12]}")
    units = [u for u in folder.units() if u["T"] == T and (agents is None or u["agent"] in agents)]
    if agents:
        missing = sorted(set(agents) - {u["agent"] for u in units})
        if missing:
            raise ValueError(f"no runs at T={T} in {eval_dir} for {', '.join(missing)}")
    chosen: dict[str, dict] = {}   # agent -> its argmax run, else its lowest seed
    for u in sorted(units, key=lambda u: (u["mode"] != ARGMAX, len(u["mode"]), u["mode"])):
        chosen.setdefault(u["agent"], u)
    if not chosen:
        raise ValueError(f"no runs at T={T} in {eval_dir}")
    order = {n: i for i, n in enumerate(folder.agents)}
    by_agent = {}
    for name, u in sorted(chosen.items(), key=lambda kv: order.get(kv[0], len(order))):
        label = name if u["mode"] == ARGMAX else f"{name} ({u['mode'].replace('seed', 'seed ')})"
        by_agent[label] = {t.game.key: t for t in folder.trajectories(u)}
    return ds, by_agent


def pick_games(by_agent: dict[str, dict[str, Trajectory]], n: int, difficulties: list[int] | None = None,
               keys: list[str] | None = None, seed: int = 0) -> list[str]:
    """Game keys every drawn agent played: the given ones, or `n` picked at random (seeded), taking
    the difficulties in turn so that each appears; sorted by difficulty."""
    common = set.intersection(*(set(g) for g in by_agent.values()))
    any_games = next(iter(by_agent.values()))
    if keys:
        missing = [k for k in keys if k not in common]
        if missing:
            raise ValueError(f"games not played by every agent drawn: {', '.join(missing)}")
        return list(keys)
    pool = sorted(k for k in common if not difficulties or any_games[k].game.difficulty in difficulties)
    if not pool:
        raise ValueError("no game matches (check --difficulty)")
    rng = np.random.default_rng(seed)
    by_d: dict[int, list[str]] = {}
    for k in rng.permutation(pool):
        by_d.setdefault(any_games[k].game.difficulty, []).append(str(k))
    picked = []
    while len(picked) < min(n, len(pool)):
        for d in sorted(by_d):
            if by_d[d] and len(picked) < n:
                picked.append(by_d[d].pop())
    return sorted(picked, key=lambda k: (any_games[k].game.difficulty, k))


# -- after the first move ---------------------------------------------------------------------

@dataclass
class Recovery:
    """One agent's games at one difficulty, split by their first move: a good first move lowers
    the Chebyshev distance to the goal (at d = 1 it reaches the goal)."""

    agent: str
    difficulty: int
    games: int
    good_first: int            # games whose first move was good
    wins_after_good: int
    wins_after_other: int

    @property
    def success_pct(self) -> float:
        return 100 * (self.wins_after_good + self.wins_after_other) / self.games

    @staticmethod
    def _pct(k: int, n: int) -> float | None:
        return 100 * k / n if n else None

    @property
    def good_first_pct(self) -> float:
        return 100 * self.good_first / self.games

    @property
    def after_good_pct(self) -> float | None:
        return self._pct(self.wins_after_good, self.good_first)

    @property
    def after_other_pct(self) -> float | None:
        return self._pct(self.wins_after_other, self.games - self.good_first)


def recovery(by_agent: dict[str, dict[str, Trajectory]], difficulties: list[int] | None = None) -> list[Recovery]:
    """Per agent and difficulty, on the games every agent played (paired): how often the first
    move is good, and the success after a good and after another first move. Where one agent
    leads another, this says whether it is the first look or the search after it."""
    common = set.intersection(*(set(g) for g in by_agent.values()))
    out = []
    for name, games in by_agent.items():
        rows: dict[int, list[int]] = {}
        for k in common:
            t = games[k]
            d = t.game.difficulty
            if (difficulties and d not in difficulties) or not t.steps:
                continue
            good = chebyshev(tuple(t.steps[0].to_cell), tuple(t.game.goal)) < d
            r = rows.setdefault(d, [0, 0, 0, 0])
            r[0] += 1
            r[1] += good
            r[2] += good and t.success
            r[3] += (not good) and t.success
        out += [Recovery(name, d, *rows[d]) for d in sorted(rows)]
    if not out:
        raise ValueError("no game matches (check --difficulty)")
    return out


# -- following the embedder where it is sure --------------------------------------------------

@dataclass
class GateRow:
    """An AiRLoc agent's dense games with the embedder gate at one threshold (None: off)."""

    threshold: float | None
    games: int
    moves: int
    gated_moves: int
    wins_by_difficulty: dict[int, tuple[int, int]]   # d -> (wins, games)

    @property
    def success_pct(self) -> float:
        return 100 * sum(w for w, _ in self.wins_by_difficulty.values()) / self.games

    @property
    def gated_pct(self) -> float:
        return 100 * self.gated_moves / self.moves if self.moves else 0.0


def gate_sweep(agent, dataset: PreparedDataset, split: str, thresholds: list[float], T: int = 10,
               per_difficulty: int | None = 1, progress: bool = False) -> list[GateRow]:
    """The dense games of `split` (model/eval/dense.py), played by the AiRLoc `agent` as it is and
    with its embedder gate at each threshold: wherever the embedder's softmax over the 8 directions
    reaches the threshold, the move is the embedder's best direction (what Privileged Local does
    at every move) instead of the policy head's. Says whether the agent would gain by trusting its
    embedder more where the embedder is sure (docs/training.md, "Levers")."""
    from model.agents.airloc import AirLocAgent
    from model.eval.dense import dense_games, symmetric_context
    from model.eval.evaluate import ARGMAX, game_rng

    if not isinstance(agent, AirLocAgent):
        raise ValueError(f"{agent.name} is not an AiRLoc agent: only AiRLoc has an embedder gate")
    bad = [t for t in thresholds if not 0 < t <= 1]
    if bad:
        raise ValueError(f"gate thresholds are probabilities in (0, 1], got {', '.join(map(str, bad))}")
    games = dense_games(dataset, split, T, per_difficulty)
    if not games:
        raise ValueError(f"dataset {dataset.name!r} has no games in split {split!r}")
    rows, cache = [], {}
    for th in [None, *thresholds]:
        agent.gate, agent.gated = th, 0
        try:   # the games `airloc eval --protocol dense` plays, with its random streams
            trajs = [play(agent, symmetric_context(dataset, g, cache), g, True, game_rng(ARGMAX, i))
                     for i, g in enumerate(tqdm(games, desc=f"{agent.name} gate {th or 'off'}", leave=False,
                                                disable=not progress, unit="game"))]
        finally:
            agent.gate = None
        wins: dict[int, list[int]] = {}
        for t in trajs:
            w = wins.setdefault(t.game.difficulty, [0, 0])
            w[0] += t.success
            w[1] += 1
        rows.append(GateRow(th, len(trajs), sum(len(t.steps) for t in trajs), agent.gated,
                            {d: (w[0], w[1]) for d, w in sorted(wins.items())}))
    return rows


# -- first-move probabilities -----------------------------------------------------------------

@dataclass
class FirstStepProbs:
    start: Cell
    goals: list[Cell]          # every other cell of the grid, row-major
    probs: np.ndarray          # [areas, goals, 8]: the agent's first-move distribution
    agent: str
    split: str

    @property
    def n_areas(self) -> int:
        return self.probs.shape[0]

    @property
    def mean(self) -> np.ndarray:
        """[goals, 8] averaged over areas."""
        return self.probs.mean(0)

    def distance(self, goal: Cell) -> int:
        return chebyshev(self.start, goal)

    def by_distance(self) -> dict[int, np.ndarray]:
        """{d: [8]} mean first-move distribution over areas and goals at Chebyshev distance d."""
        ds = np.array([self.distance(g) for g in self.goals])
        return {int(d): self.probs[:, ds == d].mean((0, 1)) for d in sorted(set(ds))}

    def to_dict(self) -> dict:
        return {"agent": self.agent, "split": self.split, "start": list(self.start), "areas": self.n_areas,
                "goals": [{"goal": list(g), "distance": self.distance(g), "mean_probs": self.mean[i].tolist()}
                          for i, g in enumerate(self.goals)],
                "by_distance": {str(d): p.tolist() for d, p in self.by_distance().items()}}


def first_step_probs(agent: Agent, dataset: PreparedDataset, split: str, start: Cell = (0, 0),
                     progress: bool = False) -> FirstStepProbs:
    """The agent's distribution over its first move from `start`, for every goal cell of every area."""
    if agent.kind != "walk":
        raise ValueError(f"{agent.name} does not walk: it has no first-move distribution")
    grid = dataset.grid
    start = tuple(start)
    if not grid.inside(start):
        raise ValueError(f"start {start} is outside the {grid.rows}x{grid.cols} grid")
    areas = dataset.split_indices(split)
    if not areas:
        raise ValueError(f"dataset {dataset.name!r} has no areas in split {split!r}")
    goals = [c for c in grid.cells() if c != start]
    with_masks = dataset.building_class is not None and dataset.masks is not None
    out = np.empty((len(areas), len(goals), 8))
    rng = np.random.default_rng(0)
    for i, ai in enumerate(tqdm(areas, desc=f"{agent.name} first moves", disable=not progress, unit="area")):
        mask = dataset.building_mask(ai) if with_masks else None
        for j, goal in enumerate(goals):
            game = GameSpec(dataset.hash, dataset.area_ids[ai], start, goal, 10, None, split)
            ctx = GameContext(dataset.areas[ai], grid, start, goal, 10, mask)
            out[i, j] = play(agent, ctx, game, True, rng, forced_actions=[0]).steps[0].probs
    return FirstStepProbs(start, goals, out, agent.name, split)


# -- the embedder's accuracy -------------------------------------------------------------------

@dataclass
class EmbedderAccuracy:
    split: str
    views: int          # 1: the pair as it is; 4: averaged over the flips; 8: over all symmetries
    pairs: int
    accuracy: float     # 8-way, on every grid-aligned neighbour pair of the split's areas


def embedder_accuracy(path, dataset: PreparedDataset, splits: list[str], views: list[int],
                      batch: int = 1024) -> list[EmbedderAccuracy]:
    """The 8-way accuracy of an embedder checkpoint on every neighbour pair of each split (no
    flips), its logits averaged over the first V symmetry codes for each V in `views` (the
    average `--symmetric-logits` and `symmetric-local` use with V = 8; model/nets/views.py)."""
    import torch

    from model.nets.embedder import load_pair_network
    from model.nets.views import view_index, view_mean_logits
    from model.train.data import grid_pairs, load_split
    from model.train.embedder import neighbour_offsets

    net, cfg, _ = load_pair_network(path, "embedder")
    if not net.cfg.directions:
        raise ValueError(f"{path}: not an 8-way embedder")
    bad = [v for v in views if v not in (1, 4, 8)]
    if bad:
        raise ValueError(f"views {bad}: choose 1, 4 or 8")
    out = []
    for split in splits:
        cur, goal, label, cm, gm = grid_pairs(load_split(dataset, split, with_masks=cfg.seg == "gt"), neighbour_offsets())
        for v in views:
            index = view_index(net.cfg.n_out, v)
            right = 0
            with torch.no_grad():
                for i in range(0, len(label), batch):
                    s = slice(i, i + batch)
                    c = cfg.prepare(cur[s], cm[s] if cm is not None else None)
                    g = cfg.prepare(goal[s], gm[s] if gm is not None else None)
                    right += int((view_mean_logits(net, c, g, index)[:, :8].argmax(1) == label[s]).sum())
            out.append(EmbedderAccuracy(split, v, len(label), right / len(label)))
    return out
