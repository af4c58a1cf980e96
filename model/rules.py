"""The one set of game rules: grid geometry, the action table, outcomes and every transition.

The Gymnasium environment, evaluation's play loop, the batched training environment (tested
equal) and the web game all play by this module, so humans and agents cannot drift apart on
rules. It sits at the bottom of `model` (it imports nothing from the package), so the data
package, the environments and the shared game record can all build on it.
`model.env.grid` re-exports it under its older name.

Cells are (row, col) with row 0 at the top and col 0 at the left. A cell may lie outside the
grid: moves are never blocked, and an off-area cell shows a fill patch (black by default).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from enum import StrEnum

Cell = tuple[int, int]


# -- actions ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Action:
    """One of the 8 moves: its id, name, (row, col) delta, the keys that make it in the web game
    (`key` as shown on screen, `codes` as KeyboardEvent.code values) and its arrow glyph."""

    id: int
    name: str
    delta: tuple[int, int]
    key: str
    codes: tuple[str, ...]
    glyph: str

    def to_dict(self) -> dict:
        return {"id": self.id, "name": self.name, "delta": list(self.delta), "key": self.key,
                "codes": list(self.codes), "glyph": self.glyph}


# The thesis's action order: 0 = up, then clockwise. Keys: the QWE/A D/ZXC block around S, and
# the four arrow keys for the straight moves.
ACTION_TABLE: tuple[Action, ...] = (
    Action(0, "up", (-1, 0), "W", ("KeyW", "ArrowUp"), "↑"),
    Action(1, "up-right", (-1, 1), "E", ("KeyE",), "↗"),
    Action(2, "right", (0, 1), "D", ("KeyD", "ArrowRight"), "→"),
    Action(3, "down-right", (1, 1), "C", ("KeyC",), "↘"),
    Action(4, "down", (1, 0), "X", ("KeyX", "ArrowDown"), "↓"),
    Action(5, "down-left", (1, -1), "Z", ("KeyZ",), "↙"),
    Action(6, "left", (0, -1), "A", ("KeyA", "ArrowLeft"), "←"),
    Action(7, "up-left", (-1, -1), "Q", ("KeyQ",), "↖"),
)
ACTIONS: tuple[tuple[int, int], ...] = tuple(a.delta for a in ACTION_TABLE)
ACTION_NAMES: tuple[str, ...] = tuple(a.name for a in ACTION_TABLE)
N_ACTIONS = len(ACTION_TABLE)
JUMP = -1   # the action recorded for a jump agent's one move (it names a cell, not a direction)


def action_table() -> list[dict]:
    """The action table as JSON-ready dicts (what the browser is served)."""
    return [a.to_dict() for a in ACTION_TABLE]


# -- outcomes -----------------------------------------------------------------------------------
class Outcome(StrEnum):
    """How a game stands or ended. A str: members equal (and store as) their values."""

    PLAYING = "playing"
    SUCCESS = "success"            # reached the goal
    OUT_OF_MOVES = "out_of_moves"  # T moves made (or a jump that missed)
    TIMEOUT = "timeout"            # the clock ran out (web game)
    ABANDONED = "abandoned"        # left unfinished by its player (web game)

    @property
    def done(self) -> bool:
        return self is not Outcome.PLAYING


# The module-level names that older code imports; the same objects as the enum members.
PLAYING, SUCCESS, OUT_OF_MOVES, TIMEOUT, ABANDONED = (
    Outcome.PLAYING, Outcome.SUCCESS, Outcome.OUT_OF_MOVES, Outcome.TIMEOUT, Outcome.ABANDONED)
FINAL_OUTCOMES: tuple[Outcome, ...] = tuple(o for o in Outcome if o.done)


# -- geometry -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Grid:
    """Geometry of the search grid inside a square area of `area_px` pixels.

    The grid (rows x cols patches of `patch` px, `gap` px apart) is centred in the area; for the
    default 5x5 grid of 48 px patches with 4 px gaps it fills the 256 px area exactly.
    """

    rows: int = 5
    cols: int = 5
    patch: int = 48
    gap: int = 4
    area_px: int = 256

    def __post_init__(self) -> None:
        if self.rows < 2 or self.cols < 2:
            raise ValueError(f"grid must be at least 2x2, got {self.rows}x{self.cols}")
        if self.patch < 1 or self.gap < 0:
            raise ValueError(f"patch must be >= 1 and gap >= 0, got patch={self.patch} gap={self.gap}")
        for n, name in ((self.rows, "rows"), (self.cols, "cols")):
            extent = n * self.patch + (n - 1) * self.gap
            if extent > self.area_px:
                raise ValueError(
                    f"{n} {name} of {self.patch} px with {self.gap} px gaps need {extent} px, "
                    f"but the area is {self.area_px} px"
                )

    @property
    def stride(self) -> int:
        return self.patch + self.gap

    @property
    def offset(self) -> tuple[int, int]:
        """Top/left pixel of cell (0, 0): the grid is centred in the area."""
        h = self.rows * self.patch + (self.rows - 1) * self.gap
        w = self.cols * self.patch + (self.cols - 1) * self.gap
        return (self.area_px - h) // 2, (self.area_px - w) // 2

    @property
    def n_cells(self) -> int:
        return self.rows * self.cols

    @property
    def max_distance(self) -> int:
        return max(self.rows, self.cols) - 1

    def inside(self, cell: Cell) -> bool:
        r, c = cell
        return 0 <= r < self.rows and 0 <= c < self.cols

    def cells(self) -> list[Cell]:
        """All on-grid cells in row-major order."""
        return [(r, c) for r in range(self.rows) for c in range(self.cols)]

    def index(self, cell: Cell) -> int:
        """Row-major index of an on-grid cell."""
        if not self.inside(cell):
            raise ValueError(f"cell {cell} is outside the {self.rows}x{self.cols} grid")
        return cell[0] * self.cols + cell[1]

    def box(self, cell: Cell) -> tuple[int, int, int, int]:
        """Pixel box (top, left, height, width) of a cell's patch; off-area cells lie outside."""
        top0, left0 = self.offset
        return top0 + cell[0] * self.stride, left0 + cell[1] * self.stride, self.patch, self.patch

    def pairs_at_distance(self, d: int) -> list[tuple[Cell, Cell]]:
        """All ordered (start, goal) pairs at Chebyshev distance d: start row-major, then goal."""
        cells = self.cells()
        return [(s, g) for s, g in itertools.product(cells, cells) if chebyshev(s, g) == d]


def move(cell: Cell, action: int) -> Cell:
    if not 0 <= int(action) < N_ACTIONS:
        raise ValueError(f"unknown action {action!r}: actions are 0..{N_ACTIONS - 1}")
    dr, dc = ACTIONS[int(action)]
    return cell[0] + dr, cell[1] + dc


def chebyshev(a: Cell, b: Cell) -> int:
    """Difficulty of a game, and the fewest moves between two cells with diagonal moves."""
    return max(abs(a[0] - b[0]), abs(a[1] - b[1]))


def action_between(a: Cell, b: Cell) -> int:
    """The action that moves from cell a to its neighbour b."""
    d = (b[0] - a[0], b[1] - a[1])
    try:
        return ACTIONS.index(d)
    except ValueError:
        raise ValueError(f"cells {a} and {b} are not neighbours") from None


def privileged_mask(grid: Grid, cell: Cell, visited: set[Cell] | frozenset[Cell]) -> list[bool]:
    """Moves allowed to a privileged agent: stay inside, avoid visited cells; if every inside
    neighbour is visited, allow the revisits (an agent is never left without a move)."""
    inside = [grid.inside(move(cell, a)) for a in range(N_ACTIONS)]
    fresh = [ok and move(cell, a) not in visited for a, ok in enumerate(inside)]
    if any(fresh):
        return fresh
    if any(inside):
        return inside
    return [True] * N_ACTIONS  # only reachable from far outside the grid


# -- a game -------------------------------------------------------------------------------------
@dataclass
class GameState:
    """A game in progress: the only place where the position and the outcome change.

    `max_moves` is T. Transitions: `step` (one of the 8 moves; success on reaching the goal,
    out of moves after T), `jump` (a jump agent's single move to a named cell), `time_out`
    (the web game's clock ran out) and `abandon` (the player left). A finished game takes no
    more moves; `time_out` and `abandon` leave a finished game as it is.
    """

    grid: Grid
    start: Cell
    goal: Cell
    max_moves: int = 10
    position: Cell = field(init=False)
    path: list[Cell] = field(init=False)
    outcome: Outcome = field(init=False, default=Outcome.PLAYING)

    def __post_init__(self) -> None:
        self.start, self.goal = _cell(self.start), _cell(self.goal)
        for name, cell in (("start", self.start), ("goal", self.goal)):
            if not self.grid.inside(cell):
                raise ValueError(f"{name} {cell} is outside the {self.grid.rows}x{self.grid.cols} grid")
        if self.start == self.goal:
            raise ValueError(f"start and goal are the same cell {self.start}")
        if self.max_moves < 1:
            raise ValueError(f"max_moves (T) must be >= 1, got {self.max_moves}")
        self.position = self.start
        self.path = [self.start]

    @property
    def moves_made(self) -> int:
        return len(self.path) - 1

    @property
    def moves_left(self) -> int:
        return self.max_moves - self.moves_made

    @property
    def done(self) -> bool:
        return self.outcome != Outcome.PLAYING

    @property
    def difficulty(self) -> int:
        return chebyshev(self.start, self.goal)

    @property
    def visited(self) -> frozenset[Cell]:
        return frozenset(self.path)

    def _check_playing(self) -> None:
        if self.done:
            raise ValueError(f"the game is over ({self.outcome}); no more moves")

    def step(self, action: int) -> Cell:
        """One of the 8 moves (0 = up, then clockwise)."""
        self._check_playing()
        self.position = move(self.position, action)
        self.path.append(self.position)
        if self.position == self.goal:
            self.outcome = Outcome.SUCCESS
        elif self.moves_made >= self.max_moves:
            self.outcome = Outcome.OUT_OF_MOVES
        return self.position

    move = step

    def jump(self, cell: Cell) -> Cell:
        """A jump agent's (the Global baseline's) one move: straight to `cell`, which ends the
        game: success if it is the goal, out of moves otherwise. Only as the first move."""
        self._check_playing()
        if self.moves_made:
            raise ValueError(f"a jump is a game's only move; {self.moves_made} moves were made already")
        self.position = _cell(cell)
        self.path.append(self.position)
        self.outcome = Outcome.SUCCESS if self.position == self.goal else Outcome.OUT_OF_MOVES
        return self.position

    def time_out(self) -> None:
        """End the game because its clock ran out (web game only)."""
        if not self.done:
            self.outcome = Outcome.TIMEOUT

    def abandon(self) -> None:
        """End the game because its player left it (web game only)."""
        if not self.done:
            self.outcome = Outcome.ABANDONED


def _cell(cell) -> Cell:
    r, c = cell
    return int(r), int(c)
