"""Step ratio by the work's definition: Chebyshev distance start -> goal / moves taken, over
successful games only, in (0, 1] and higher is better. Computed by hand for a few games."""

import json

import pytest

from model.eval.metrics import moves_per_distance, step_ratio, summarize
from model.eval.tables import markdown_report
from model.records import GameSpec, Step, Trajectory


def walk(start, goal, cells, outcome):
    steps, prev = [], start
    for t, c in enumerate(cells):
        steps.append(Step(t, prev, 0, c, think_ms=1.0))
        prev = c
    return Trajectory("a", "agent", GameSpec("h" * 16, "area", start, goal, 10, None, "test"), steps, outcome)


GAMES = [
    # d = 1 in 1 move: 1/1
    walk((0, 0), (0, 1), [(0, 1)], "success"),
    # d = 2 in 4 moves: 2/4
    walk((0, 0), (2, 2), [(1, 0), (2, 0), (2, 1), (2, 2)], "success"),
    # d = 4 in 5 moves: 4/5
    walk((0, 0), (4, 4), [(1, 1), (2, 2), (2, 3), (3, 3), (4, 4)], "success"),
    # d = 3 in 9 moves: 3/9
    walk((0, 0), (0, 3), [(1, 0), (2, 0), (2, 1), (1, 1), (0, 1), (1, 2), (2, 2), (1, 3), (0, 3)], "success"),
    # failed: no step ratio, but counted in steps and residual distance
    walk((0, 0), (3, 3), [(0, 1)] * 10, "out_of_moves"),
]
BY_HAND = [1 / 1, 2 / 4, 4 / 5, 3 / 9]


def test_step_ratio_by_hand():
    assert [step_ratio(t) for t in GAMES[:4]] == pytest.approx(BY_HAND)
    assert step_ratio(GAMES[4]) is None
    assert [t.step_ratio for t in GAMES[:4]] == pytest.approx(BY_HAND)   # the record's own property agrees
    s = summarize(GAMES)
    assert s.step_ratio == pytest.approx(sum(BY_HAND) / 4)               # = 0.6583...
    assert 0 < s.step_ratio <= 1
    assert s.moves_per_distance == pytest.approx((1 + 2 + 5 / 4 + 3) / 4)
    assert s.steps == pytest.approx((1 + 4 + 5 + 9 + 10) / 5)
    assert s.residual_distance == 3.0
    assert [moves_per_distance(t) for t in GAMES[:4]] == pytest.approx([1, 2, 5 / 4, 3])


def test_a_jump_has_no_step_ratio():
    """The Global baseline jumps once: d / 1 would exceed 1, so it is not a path's step ratio."""
    g = GameSpec("h" * 16, "area", (0, 0), (2, 2), 10, None, "test")
    t = Trajectory("global", "agent", g, [Step(0, (0, 0), -1, (2, 2), think_ms=1.0)], "success")
    assert step_ratio(t) is None and moves_per_distance(t) is None
    assert t.step_ratio is None and t.moves_per_distance is None      # the record's own properties agree
    s = summarize([t])
    assert s.success_pct == 100.0 and s.step_ratio is None and s.steps == 1.0


def test_report_table_carries_step_ratio_and_moves_per_distance_columns():
    s = summarize(GAMES).to_dict()
    report = {"config": {"dataset": "x", "split": "test"},
              "results": [{"agent": "a", "T": 10, "play": "deterministic", "seeds": 0, "summary": s}]}
    md = markdown_report(json.loads(json.dumps(report)))
    header = next(line for line in md.splitlines() if line.startswith("| Agent | Play"))
    row = next(line for line in md.splitlines() if line.startswith("| a |"))
    cols = [c.strip() for c in header.strip("|").split("|")]
    vals = [c.strip() for c in row.strip("|").split("|")]
    assert vals[cols.index("Step ratio")] == f"{sum(BY_HAND) / 4:.2f}" == "0.66"
    assert vals[cols.index("Moves per distance")] == "1.81"
