"""The one game record: what a game is, and what any actor (human or agent) did in it.

Evaluation tables, study statistics, CSV exports and replays all read these records. What one
game's record says (success, moves, final cell, residual distance, step ratio, time used) is
defined here once, as properties; `model.eval.metrics` aggregates them over games.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, fields
from typing import Any

from model.rules import ABANDONED, SUCCESS, TIMEOUT, Cell, chebyshev

# A trajectory that stopped before its game ended (a policy probed along a shorter forced path,
# a stored game still in play): not an outcome of the rules, only of a record.
UNFINISHED = "unfinished"


@dataclass(frozen=True)
class GameSpec:
    """A game: which area of which dataset, start and goal cells, T and the time limit."""

    dataset_hash: str
    area_id: str
    start: Cell
    goal: Cell
    max_moves: int = 10
    time_limit_s: float | None = None
    split: str = ""

    @property
    def difficulty(self) -> int:
        return chebyshev(self.start, self.goal)

    @property
    def key(self) -> str:
        """A stable id of the game, shared by every actor that plays it."""
        return (f"{self.dataset_hash[:12]}:{self.area_id}:{self.start[0]},{self.start[1]}"
                f"->{self.goal[0]},{self.goal[1]}:T{self.max_moves}")


@dataclass
class Step:
    """One move: from-cell, action, to-cell, and whatever the actor's side could time or say."""

    t: int
    from_cell: Cell
    action: int
    to_cell: Cell
    probs: list[float] | None = None       # agents: the policy's distribution at this state
    reaction_ms: float | None = None       # humans: client-side time since the patch was shown
    time_left_s: float | None = None       # humans: server clock at the move
    think_ms: float | None = None          # agents: wall time to choose the action


@dataclass
class Trajectory:
    actor: str                 # participant id or agent name
    actor_kind: str            # "human" or "agent"
    game: GameSpec
    steps: list[Step] = field(default_factory=list)
    outcome: str = ""          # an Outcome value (success | out_of_moves | timeout | abandoned), or UNFINISHED
    practice: bool = False
    clock_s: float | None = None   # humans: seconds on the game's clock, start to end (at most the limit)

    @property
    def success(self) -> bool:
        return self.outcome == SUCCESS

    @property
    def result(self) -> bool | None:
        """Success (True) or failure (False) of a game that ended by the rules; None for a game
        abandoned (the player left mid-game: neither) or not ended."""
        return None if self.outcome in (ABANDONED, UNFINISHED, "") else self.success

    @property
    def timed_out(self) -> bool:
        return self.outcome == TIMEOUT

    @property
    def n_steps(self) -> int:
        return len(self.steps)

    @property
    def final_cell(self) -> Cell:
        return self.steps[-1].to_cell if self.steps else self.game.start

    @property
    def residual_distance(self) -> int:
        return chebyshev(self.final_cell, self.game.goal)

    @property
    def jumped(self) -> bool:
        """A Global-baseline game: one jump (action -1) instead of walking moves."""
        return any(s.action < 0 for s in self.steps)

    @property
    def step_ratio(self) -> float | None:
        """The fewest possible moves (Chebyshev distance) over the moves made, in (0, 1], 1 = a
        shortest path; successful walking games only (a jump is not a path: d / 1 would exceed 1)."""
        if not self.success or self.jumped or not self.steps:
            return None
        return self.game.difficulty / self.n_steps

    @property
    def moves_per_distance(self) -> float | None:
        """Moves made / Chebyshev distance (>= 1), on the games that have a step ratio (its inverse view)."""
        return None if self.step_ratio is None else self.n_steps / self.game.difficulty

    @property
    def time_used_s(self) -> float | None:
        """Seconds the game took: a human's time on the clock (`clock_s`); an agent's total time to
        choose its moves, to the microsecond. None when neither was measured."""
        if self.clock_s is not None:
            return self.clock_s
        ms = [s.think_ms for s in self.steps if s.think_ms is not None]
        return round(sum(ms) / 1000, 6) if ms else None

    def to_dict(self) -> dict[str, Any]:
        """The record as plain data (what `dataclasses.asdict` gives, plus the game's key and
        difficulty), built field by field: asdict's generic deep copy was a seventh of a dense
        evaluation's time. The probability lists are copied, so the dict shares nothing mutable."""
        g = self.game
        game = {name: getattr(g, name) for name in _GAME_FIELDS}
        game["key"], game["difficulty"] = g.key, g.difficulty
        steps = []
        for s in self.steps:
            d = {name: getattr(s, name) for name in _STEP_FIELDS}
            if d["probs"] is not None:
                d["probs"] = list(d["probs"])
            steps.append(d)
        return {name: game if name == "game" else steps if name == "steps" else getattr(self, name)
                for name in _TRAJECTORY_FIELDS}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Trajectory":
        g = dict(d["game"])
        g.pop("key", None)
        g.pop("difficulty", None)
        g["start"], g["goal"] = tuple(g["start"]), tuple(g["goal"])
        steps = [Step(**{**s, "from_cell": tuple(s["from_cell"]), "to_cell": tuple(s["to_cell"])})
                 for s in d["steps"]]
        return cls(actor=d["actor"], actor_kind=d["actor_kind"], game=GameSpec(**g), steps=steps,
                   outcome=d["outcome"], practice=d.get("practice", False), clock_s=d.get("clock_s"))


_GAME_FIELDS = tuple(f.name for f in fields(GameSpec))
_STEP_FIELDS = tuple(f.name for f in fields(Step))
_TRAJECTORY_FIELDS = tuple(f.name for f in fields(Trajectory))


def save_trajectories(path, trajectories: list[Trajectory]) -> None:
    from model.io import atomic_write_text

    atomic_write_text(path, "\n".join(json.dumps(t.to_dict()) for t in trajectories) + "\n")


def load_trajectories(path) -> list[Trajectory]:
    with open(path) as f:
        return [Trajectory.from_dict(json.loads(line)) for line in f if line.strip()]
