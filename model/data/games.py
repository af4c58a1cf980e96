"""Fixed evaluation lists: one game per difficulty per area, so every actor plays the same games.

Games are drawn the way the AiRLoc reference rollouts were: one `random.Random` per list, and
for each area in order and each difficulty d, `choice()` over all ordered (start, goal) pairs
at Chebyshev distance d (start row-major, then goal row-major).
"""

from __future__ import annotations

import csv
import io
import random
from dataclasses import dataclass

from model.rules import Cell, Grid, chebyshev

GAME_COLUMNS = ["game_index", "area_id", "start_row", "start_col", "goal_row", "goal_col", "difficulty"]


@dataclass(frozen=True)
class ListedGame:
    game_index: int
    area_id: str
    start: Cell
    goal: Cell

    @property
    def difficulty(self) -> int:
        return chebyshev(self.start, self.goal)


def draw_games(area_ids: list[str], grid: Grid, seed) -> list[ListedGame]:
    rng = random.Random(seed)
    pairs = {d: grid.pairs_at_distance(d) for d in range(1, grid.max_distance + 1)}
    games = []
    for area_id in area_ids:
        for d in range(1, grid.max_distance + 1):
            start, goal = rng.choice(pairs[d])
            games.append(ListedGame(len(games), area_id, start, goal))
    return games


def games_to_csv(games: list[ListedGame]) -> str:
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow(GAME_COLUMNS)
    for g in games:
        w.writerow([g.game_index, g.area_id, *g.start, *g.goal, g.difficulty])
    return out.getvalue()


def games_from_csv(text: str, source: str = "game list") -> list[ListedGame]:
    rows = list(csv.DictReader(io.StringIO(text)))
    if rows and set(GAME_COLUMNS) - set(rows[0]):
        raise ValueError(f"{source}: missing columns {sorted(set(GAME_COLUMNS) - set(rows[0]))}")
    games = []
    for i, r in enumerate(rows, start=2):
        try:
            g = ListedGame(int(r["game_index"]), r["area_id"], (int(r["start_row"]), int(r["start_col"])),
                           (int(r["goal_row"]), int(r["goal_col"])))
        except (TypeError, ValueError) as e:
            raise ValueError(f"{source} line {i}: {e}") from None
        if g.difficulty != int(r["difficulty"]):
            raise ValueError(f"{source} line {i}: difficulty {r['difficulty']} does not match "
                             f"start {g.start} and goal {g.goal}")
        games.append(g)
    return games
