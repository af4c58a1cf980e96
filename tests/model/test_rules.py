"""The one rules module (model/rules.py): outcomes, the action table, every transition of
GameState, the batched environment stepping exactly as GameState does, and the package layering
(the rules import nothing of the package; model.data never imports model.env)."""

from __future__ import annotations

import ast
import json
from pathlib import Path

import numpy as np
import pytest
import torch

import model.env.grid as grid_alias
from model import rules
from model.env.batched import BatchedEnv, patch_bank
from model.rules import (ABANDONED, ACTION_NAMES, ACTION_TABLE, ACTIONS, JUMP, N_ACTIONS, OUT_OF_MOVES, PLAYING,
                         SUCCESS, TIMEOUT, GameState, Grid, Outcome, action_table)

MODEL = Path(rules.__file__).parent


def test_outcomes_are_strings_and_the_old_names_are_the_members():
    assert [o.value for o in Outcome] == ["playing", "success", "out_of_moves", "timeout", "abandoned"]
    assert (PLAYING, SUCCESS, OUT_OF_MOVES, TIMEOUT, ABANDONED) == tuple(Outcome)
    assert SUCCESS is Outcome.SUCCESS and SUCCESS == "success" and "timeout" == TIMEOUT
    assert str(Outcome.OUT_OF_MOVES) == "out_of_moves" and f"{Outcome.TIMEOUT}" == "timeout"
    assert json.dumps({"o": Outcome.SUCCESS}) == '{"o": "success"}'
    assert {"success": 1}[Outcome.SUCCESS] == 1 and Outcome("abandoned") is ABANDONED
    assert not PLAYING.done and all(o.done for o in rules.FINAL_OUTCOMES)
    # the old module name gives the same objects
    assert grid_alias.GameState is GameState and grid_alias.SUCCESS is SUCCESS and grid_alias.Grid is Grid


def test_the_action_table_is_the_one_source():
    assert N_ACTIONS == len(ACTION_TABLE) == 8
    assert ACTIONS == tuple(a.delta for a in ACTION_TABLE) and ACTION_NAMES == tuple(a.name for a in ACTION_TABLE)
    assert [a.id for a in ACTION_TABLE] == list(range(8))
    assert "".join(a.key for a in ACTION_TABLE) == "WEDCXZAQ"
    assert "".join(a.glyph for a in ACTION_TABLE) == "↑↗→↘↓↙←↖"
    codes = [c for a in ACTION_TABLE for c in a.codes]
    assert len(codes) == len(set(codes)) == 12
    t = action_table()
    assert json.loads(json.dumps(t)) == t
    assert t[2] == {"id": 2, "name": "right", "delta": [0, 1], "key": "D", "codes": ["KeyD", "ArrowRight"], "glyph": "→"}


def test_step_success_and_out_of_moves():
    s = GameState(Grid(), (0, 0), (2, 2), max_moves=3)
    assert s.outcome is PLAYING and s.moves_left == 3
    s.move(7)                             # `move` is `step`
    s.step(3)
    s.step(3)
    assert (s.outcome, s.position, s.path) == (OUT_OF_MOVES, (1, 1), [(0, 0), (-1, -1), (0, 0), (1, 1)])
    with pytest.raises(ValueError, match=r"game is over \(out_of_moves\)"):
        s.step(0)


def test_jump_is_a_whole_game():
    s = GameState(Grid(), (0, 0), (3, 4))
    assert s.jump((3, 4)) == (3, 4) and s.outcome is SUCCESS and s.moves_made == 1
    s = GameState(Grid(), (0, 0), (3, 4))
    s.jump(np.array([2, 4]))
    assert s.outcome is OUT_OF_MOVES and s.position == (2, 4) and type(s.position[0]) is int
    with pytest.raises(ValueError, match="game is over"):
        s.jump((3, 4))
    s = GameState(Grid(), (0, 0), (3, 4))
    s.step(4)
    with pytest.raises(ValueError, match="a jump is a game's only move"):
        s.jump((3, 4))


def test_time_out_and_abandon_end_only_a_game_in_play():
    for end, outcome in ((GameState.time_out, TIMEOUT), (GameState.abandon, ABANDONED)):
        s = GameState(Grid(), (0, 0), (2, 2))
        s.step(2)
        end(s)
        assert s.outcome is outcome and s.done and s.path == [(0, 0), (0, 1)]
        with pytest.raises(ValueError, match=f"game is over \\({outcome}\\)"):
            s.step(0)
        s = GameState(Grid(), (0, 0), (1, 1))
        s.step(3)
        end(s)                                # a finished game keeps its outcome
        assert s.outcome is SUCCESS


@pytest.mark.parametrize("grid", [Grid(), Grid(7, 7, 32, 4), Grid(3, 4, 48, 4, 256)], ids=["5x5", "7x7", "3x4"])
def test_batched_env_equals_game_state_on_random_actions(grid):
    rng = np.random.default_rng(1)
    B, T = 300, 7
    areas = rng.random((3, 3, grid.area_px, grid.area_px), dtype=np.float32)
    env = BatchedEnv(patch_bank(areas, grid), grid, max_moves=T)
    pairs = [(s, g) for d in range(1, grid.max_distance + 1) for s, g in grid.pairs_at_distance(d)]
    games = [pairs[i] for i in rng.integers(len(pairs), size=B)]
    start, goal = torch.tensor([s for s, _ in games]), torch.tensor([g for _, g in games])
    env.reset(torch.as_tensor(rng.integers(3, size=B)), start, goal)
    states = [GameState(grid, s, g, T) for s, g in games]
    # random walks, half of them nudged towards the goal so that many succeed
    for t in range(T + 2):
        actions = rng.integers(N_ACTIONS, size=B)
        for b, s in enumerate(states):
            if b % 2 and not s.done:
                dr, dc = np.sign(np.subtract(s.goal, s.position))
                if rng.random() < 0.8 and (dr, dc) != (0, 0):
                    actions[b] = ACTIONS.index((int(dr), int(dc)))
        env.step(torch.as_tensor(actions))
        for b, s in enumerate(states):
            if not s.done:
                s.step(int(actions[b]))
        assert [tuple(p) for p in env.pos.tolist()] == [s.position for s in states]
        assert env.outcomes() == [s.outcome for s in states]
        assert env.done.tolist() == [s.done for s in states]
        assert env.t.tolist() == [s.moves_made for s in states]
    assert {s.outcome for s in states} == {SUCCESS, OUT_OF_MOVES}
    assert any(not grid.inside(c) for s in states for c in s.path)      # some walks left the area


def test_play_steps_a_jump_through_game_state(env_dataset):
    from model.agents.base import Agent
    from model.agents.play import context_for, play
    from model.records import GameSpec

    class Jumper(Agent):
        name, kind = "jumper", "jump"

        def __init__(self, to):
            self.to = to

        def probs(self, obs):
            raise NotImplementedError

        def jump(self, obs):
            return self.to

    game = GameSpec(env_dataset.hash, env_dataset.area_ids[0], (0, 0), (3, 4), 10)
    ctx = context_for(env_dataset, game)
    hit, miss = play(Jumper((3, 4)), ctx, game), play(Jumper((4, 4)), ctx, game)
    assert hit.outcome == "success" and miss.outcome == "out_of_moves"
    assert [(s.t, s.from_cell, s.action, s.to_cell) for s in miss.steps] == [(0, (0, 0), JUMP, (4, 4))]


def _imports(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
        elif isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
    return out


def test_layering_rules_at_the_bottom_and_no_data_env_cycle():
    assert not {m for m in _imports(MODEL / "rules.py") if m == "model" or m.startswith("model.")}
    for p in sorted((MODEL / "data").glob("*.py")) + [MODEL / "records.py"]:
        bad = {m for m in _imports(p) if m == "model.env" or m.startswith("model.env.")}
        assert not bad, (p.name, bad)
