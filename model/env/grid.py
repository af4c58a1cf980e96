"""The one set of game rules: grid geometry, moves, off-area cells, difficulty and the goal test.

The Gymnasium environment, the batched training environment and the web game all call this
module, so humans and agents cannot drift apart on rules.

Cells are (row, col) with row 0 at the top and col 0 at the left. A cell may lie outside the
grid: moves are never blocked, and an off-area cell shows a fill patch (black by default).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

# The thesis's action order: 0 = up, then clockwise.
ACTIONS: tuple[tuple[int, int], ...] = (
    (-1, 0),   # 0 up
    (-1, 1),   # 1 up-right
    (0, 1),    # 2 right
    (1, 1),    # 3 down-right
    (1, 0),    # 4 down
    (1, -1),   # 5 down-left
    (0, -1),   # 6 left
    (-1, -1),  # 7 up-left
)
ACTION_NAMES: tuple[str, ...] = (
    "up", "up-right", "right", "down-right", "down", "down-left", "left", "up-left",
)
N_ACTIONS = len(ACTIONS)

Cell = tuple[int, int]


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


# Outcomes of a game, shared by agents and humans (the web game adds "timeout").
PLAYING, SUCCESS, OUT_OF_MOVES, TIMEOUT = "playing", "success", "out_of_moves", "timeout"


@dataclass
class GameState:
    """A game in progress: the only place where a move changes the position and the outcome.

    `max_moves` is T. The game ends on reaching the goal (success) or after T moves.
    """

    grid: Grid
    start: Cell
    goal: Cell
    max_moves: int = 10
    position: Cell = field(init=False)
    path: list[Cell] = field(init=False)
    outcome: str = field(init=False, default=PLAYING)

    def __post_init__(self) -> None:
        self.start, self.goal = tuple(self.start), tuple(self.goal)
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
        return self.outcome != PLAYING

    @property
    def difficulty(self) -> int:
        return chebyshev(self.start, self.goal)

    @property
    def visited(self) -> frozenset[Cell]:
        return frozenset(self.path)

    def step(self, action: int) -> Cell:
        if self.done:
            raise ValueError(f"the game is over ({self.outcome}); no more moves")
        self.position = move(self.position, action)
        self.path.append(self.position)
        if self.position == self.goal:
            self.outcome = SUCCESS
        elif self.moves_made >= self.max_moves:
            self.outcome = OUT_OF_MOVES
        return self.position

    def time_out(self) -> None:
        """End the game because its clock ran out (web game only)."""
        if not self.done:
            self.outcome = TIMEOUT
