"""The thesis's metrics, computed from game records (`model.records.Trajectory`) only.

What one game says (success, moves, residual distance, step ratio, time used) is the record's
own property (model/records.py), the same for a human and an agent; here those are aggregated:

success %            share of games that end on the goal cell
step ratio           successful games only: Chebyshev distance start -> goal / moves made, in (0, 1],
                     1 = a shortest path (the work's definition; higher is better); a jump has none
moves per distance   successful games only: moves made / Chebyshev distance (>= 1; the inverse view,
                     kept under its own name)
steps                all games: moves made
residual distance    failed games only: Chebyshev distance final cell -> goal
ms per action        mean wall time an agent took to choose a move (humans: reaction time)
time used            all games: seconds per game (humans: on the clock; agents: time to choose)
success by difficulty, and a Wilson 95% interval for success (scipy's binomtest).

docs/evaluation.md states the same definitions; tests/model/test_eval_metrics.py checks them on
hand-made trajectories.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
from scipy.stats import binomtest

from model.records import Trajectory


def wilson(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float] | None:
    """Wilson score interval for a proportion, as fractions; None when there are no trials."""
    if n <= 0:
        return None
    if not 0 <= successes <= n:
        raise ValueError(f"successes must lie in 0..{n}, got {successes}")
    ci = binomtest(int(successes), int(n)).proportion_ci(confidence_level=confidence, method="wilson")
    return float(ci.low), float(ci.high)


def _mean(values) -> float | None:
    values = [v for v in values if v is not None]
    return float(np.mean(values)) if values else None


def _step_time_ms(step) -> float | None:
    return step.think_ms if step.think_ms is not None else step.reaction_ms


def is_jump(t: Trajectory) -> bool:
    """A Global-baseline game: one jump (action -1) instead of walking moves."""
    return t.jumped


def step_ratio(t: Trajectory) -> float | None:
    """Chebyshev distance start -> goal / moves made, on a successful walking game; else None
    (`Trajectory.step_ratio`: a jump, the Global baseline, is not a path and has none)."""
    return t.step_ratio


def moves_per_distance(t: Trajectory) -> float | None:
    """Moves made / Chebyshev distance start -> goal, on a successful walking game; else None."""
    return t.moves_per_distance


@dataclass
class Summary:
    """Metrics over a set of games. Means are None where no game qualifies (e.g. no failures)."""

    games: int
    successes: int
    success_pct: float | None
    success_ci95: tuple[float, float] | None      # in percent
    step_ratio: float | None                      # distance / moves over successful walking games, in (0, 1]
    steps: float | None
    residual_distance: float | None
    ms_per_action: float | None
    by_difficulty: dict[int, dict] = field(default_factory=dict)   # d -> {games, successes, success_pct, success_ci95}
    moves_per_distance: float | None = None       # moves / distance over the same games (not the step ratio)
    time_used_s: float | None = None              # seconds per game (`Trajectory.time_used_s`) over all games

    def to_dict(self) -> dict:
        d = asdict(self)
        d["by_difficulty"] = {str(k): v for k, v in self.by_difficulty.items()}
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Summary":
        d = dict(d)
        d["success_ci95"] = tuple(d["success_ci95"]) if d.get("success_ci95") else None
        d["by_difficulty"] = {int(k): {**v, "success_ci95": tuple(v["success_ci95"]) if v.get("success_ci95") else None}
                              for k, v in d.get("by_difficulty", {}).items()}
        return cls(**d)


def success_rate(trajectories: list[Trajectory]) -> tuple[int, int, float | None, tuple[float, float] | None]:
    n = len(trajectories)
    k = sum(t.success for t in trajectories)
    ci = wilson(k, n)
    return k, n, (100.0 * k / n if n else None), ((100 * ci[0], 100 * ci[1]) if ci else None)


def summarize(trajectories: list[Trajectory]) -> Summary:
    trajectories = [t for t in trajectories if not t.practice]
    k, n, pct, ci = success_rate(trajectories)
    by_d = {}
    for d in sorted({t.game.difficulty for t in trajectories}):
        kd, nd, pd, cid = success_rate([t for t in trajectories if t.game.difficulty == d])
        by_d[d] = {"games": nd, "successes": kd, "success_pct": pd, "success_ci95": cid}
    return Summary(
        games=n, successes=k, success_pct=pct, success_ci95=ci,
        step_ratio=_mean(t.step_ratio for t in trajectories),
        steps=_mean(t.n_steps for t in trajectories),
        residual_distance=_mean(t.residual_distance for t in trajectories if not t.success),
        ms_per_action=_mean(_step_time_ms(s) for t in trajectories for s in t.steps),
        by_difficulty=by_d,
        moves_per_distance=_mean(t.moves_per_distance for t in trajectories),
        time_used_s=_mean(t.time_used_s for t in trajectories))


def success_spread(per_seed: list[list[Trajectory]]) -> float | None:
    """Standard deviation of success % across seeds (0 for one seed, None for none)."""
    rates = [100.0 * sum(t.success for t in ts) / len(ts) for ts in per_seed if ts]
    return float(np.std(rates, ddof=1)) if len(rates) > 1 else (0.0 if rates else None)
