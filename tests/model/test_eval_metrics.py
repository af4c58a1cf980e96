"""Metric definitions on hand-made trajectories, and the Wilson interval against known values."""

import math

import pytest

from model.eval.metrics import summarize, success_spread, wilson
from model.records import GameSpec, Step, Trajectory


def game(start, goal, T=10, area="a"):
    return GameSpec("h" * 16, area, start, goal, T, None, "test")


def traj(start, goal, cells, outcome, think=1.0, T=10, practice=False):
    """A trajectory through `cells` (the cells after each move)."""
    steps, prev = [], start
    for t, c in enumerate(cells):
        steps.append(Step(t, prev, 0, c, think_ms=think))
        prev = c
    return Trajectory("x", "agent", game(start, goal, T), steps, outcome, practice)


# d=1 solved in 1 move; d=2 solved in 4 moves; d=3 failed, ends 2 from the goal; d=1 failed, ends 1 away
GAMES = [
    traj((0, 0), (0, 1), [(0, 1)], "success", think=2.0),
    traj((0, 0), (2, 2), [(1, 0), (2, 0), (2, 1), (2, 2)], "success", think=4.0),
    traj((0, 0), (3, 3), [(0, 1)] * 10, "out_of_moves", think=1.0),
    traj((2, 2), (2, 3), [(1, 1), (1, 2), (2, 1), (3, 2), (1, 2), (2, 1), (3, 2), (1, 2), (2, 1), (1, 3)],
         "out_of_moves", think=1.0),
]


def test_summary_follows_the_definitions():
    s = summarize(GAMES)
    assert s.games == 4 and s.successes == 2
    assert s.success_pct == 50.0
    assert s.step_ratio == pytest.approx((1 / 1 + 2 / 4) / 2)          # successful games only: distance / moves
    assert s.moves_per_distance == pytest.approx((1 / 1 + 4 / 2) / 2)  # its inverse view, own name
    assert s.steps == pytest.approx((1 + 4 + 10 + 10) / 4)              # all games
    # failed games only: game 3 ends at (0, 1), goal (3, 3): max(3, 2) = 3; game 4 ends at (1, 3), goal (2, 3): 1
    assert s.residual_distance == pytest.approx((3 + 1) / 2)


def test_residual_distance_is_chebyshev_of_the_final_cell():
    s = summarize(GAMES[3:])
    assert s.residual_distance == 1.0
    assert s.step_ratio is None and s.success_pct == 0.0


def test_time_per_action_is_the_mean_over_moves_not_games():
    s = summarize(GAMES)
    assert s.ms_per_action == pytest.approx((1 * 2.0 + 4 * 4.0 + 20 * 1.0) / 25)


def test_success_per_difficulty_and_practice_games_left_out():
    practice = traj((0, 0), (0, 1), [(0, 1)], "success", practice=True)
    s = summarize(GAMES + [practice])
    assert s.games == 4
    assert {d: v["games"] for d, v in s.by_difficulty.items()} == {1: 2, 2: 1, 3: 1}
    assert s.by_difficulty[1]["success_pct"] == 50.0
    assert s.by_difficulty[2]["success_pct"] == 100.0 and s.by_difficulty[3]["success_pct"] == 0.0
    assert s.by_difficulty[1]["success_ci95"] == pytest.approx(tuple(100 * v for v in wilson(1, 2)))


def test_summary_round_trips_through_json_dicts():
    import json

    from model.eval.metrics import Summary

    s = summarize(GAMES)
    back = Summary.from_dict(json.loads(json.dumps(s.to_dict())))
    assert back == s


def test_empty_and_all_success_sets():
    s = summarize([])
    assert s.games == 0 and s.success_pct is None and s.success_ci95 is None and s.steps is None
    s = summarize(GAMES[:2])
    assert s.residual_distance is None


@pytest.mark.parametrize("k,n,lo,hi", [
    (5, 10, 0.2366, 0.7634),      # textbook Wilson values (e.g. Newcombe 1998, Brown-Cai-DasGupta 2001)
    (0, 10, 0.0, 0.2775),
    (10, 10, 0.7225, 1.0),
    (81, 263, 0.2553, 0.3662),    # Newcombe (1998), example (c)
])
def test_wilson_interval_matches_known_values(k, n, lo, hi):
    got = wilson(k, n)
    assert got[0] == pytest.approx(lo, abs=1e-4) and got[1] == pytest.approx(hi, abs=1e-4)


def test_wilson_matches_the_closed_form():
    z = 1.959963984540054
    for k, n in [(3, 7), (40, 176), (1, 1000)]:
        p = k / n
        centre = (p + z * z / (2 * n)) / (1 + z * z / n)
        half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
        assert wilson(k, n) == pytest.approx((centre - half, centre + half), abs=1e-9)


def test_wilson_rejects_bad_counts():
    assert wilson(0, 0) is None
    with pytest.raises(ValueError, match="successes must lie in 0..5"):
        wilson(6, 5)


def test_success_spread_over_seeds():
    a = [GAMES[0], GAMES[2]]            # 50 %
    b = [GAMES[0], GAMES[1]]            # 100 %
    assert success_spread([a, b]) == pytest.approx(math.sqrt(((50 - 75) ** 2 + (100 - 75) ** 2) / 1))
    assert success_spread([a]) == 0.0 and success_spread([]) is None
