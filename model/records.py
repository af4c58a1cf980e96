"""The one game record: what a game is, and what any actor (human or agent) did in it.

Evaluation tables, study statistics, CSV exports and replays all read these records.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from typing import Any

from model.rules import SUCCESS, TIMEOUT, Cell, chebyshev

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

    @property
    def success(self) -> bool:
        return self.outcome == SUCCESS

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
    def step_ratio(self) -> float | None:
        """The fewest possible moves (Chebyshev distance) over the moves used, in (0, 1]; successful games only."""
        return self.game.difficulty / self.n_steps if self.success and self.n_steps else None

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["game"]["key"] = self.game.key
        d["game"]["difficulty"] = self.game.difficulty
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Trajectory":
        g = dict(d["game"])
        g.pop("key", None)
        g.pop("difficulty", None)
        g["start"], g["goal"] = tuple(g["start"]), tuple(g["goal"])
        steps = [Step(**{**s, "from_cell": tuple(s["from_cell"]), "to_cell": tuple(s["to_cell"])})
                 for s in d["steps"]]
        return cls(actor=d["actor"], actor_kind=d["actor_kind"], game=GameSpec(**g), steps=steps,
                   outcome=d["outcome"], practice=d.get("practice", False))


def save_trajectories(path, trajectories: list[Trajectory]) -> None:
    from model.io import atomic_write_text

    atomic_write_text(path, "\n".join(json.dumps(t.to_dict()) for t in trajectories) + "\n")


def load_trajectories(path) -> list[Trajectory]:
    with open(path) as f:
        return [Trajectory.from_dict(json.loads(line)) for line in f if line.strip()]
