from model.env.grid import ACTIONS, GameState, Grid, action_between, chebyshev, move, privileged_mask

import pytest


def test_default_geometry_fills_the_area():
    g = Grid()
    assert g.offset == (0, 0)
    tops = sorted({g.box(c)[0] for c in g.cells()})
    assert tops == [0, 52, 104, 156, 208]
    assert g.box((4, 4)) == (208, 208, 48, 48)   # last cell ends at pixel 255


def test_gaps_are_where_they_should_be():
    g = Grid()
    covered = set()
    for c in g.cells():
        top, left, h, w = g.box(c)
        covered |= {(y, x) for y in range(top, top + h) for x in range(left, left + w)}
    gap_rows = {y for y in range(256) if (y % 52) >= 48}
    assert all((y, 10) not in covered for y in gap_rows)
    assert len(covered) == 25 * 48 * 48


def test_other_grids_are_centred_and_checked():
    g = Grid(7, 7, 32, 4, 256)
    assert g.offset == (4, 4)
    assert all(0 <= g.box(c)[0] and g.box(c)[0] + 32 <= 256 for c in g.cells())
    with pytest.raises(ValueError, match="need 360 px"):
        Grid(7, 7, 48, 4, 256)


def test_action_order_is_up_then_clockwise():
    assert ACTIONS[0] == (-1, 0) and ACTIONS[2] == (0, 1) and ACTIONS[4] == (1, 0) and ACTIONS[6] == (0, -1)
    for a in range(8):
        assert action_between((2, 2), move((2, 2), a)) == a
    with pytest.raises(ValueError, match="unknown action 8"):
        move((0, 0), 8)


def test_game_rules():
    s = GameState(Grid(), (0, 0), (2, 2), max_moves=3)
    assert s.difficulty == 2
    s.step(7)                       # off the area: allowed
    assert s.position == (-1, -1) and not s.done
    s.step(3)
    s.step(3)
    assert s.outcome == "out_of_moves" and s.position == (1, 1)
    s = GameState(Grid(), (0, 0), (1, 1))
    s.step(3)
    assert s.outcome == "success" and s.moves_made == 1
    with pytest.raises(ValueError, match="game is over"):
        s.step(0)


def test_pairs_at_distance_cover_every_game():
    g = Grid()
    total = sum(len(g.pairs_at_distance(d)) for d in range(1, 5))
    assert total == 25 * 24
    assert all(chebyshev(s, t) == 4 for s, t in g.pairs_at_distance(4))


def test_privileged_mask():
    g = Grid()
    m = privileged_mask(g, (0, 0), {(0, 0)})
    assert [a for a in range(8) if m[a]] == [2, 3, 4]
    m = privileged_mask(g, (0, 0), {(0, 0), (0, 1), (1, 1), (1, 0)})
    assert [a for a in range(8) if m[a]] == [2, 3, 4]     # all visited: revisits allowed
    m = privileged_mask(g, (0, 0), {(0, 0), (0, 1)})
    assert [a for a in range(8) if m[a]] == [3, 4]
