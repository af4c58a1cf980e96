"""The game record's plain-data form: what `dataclasses.asdict` would give (plus the game's key
and difficulty), sharing nothing mutable with the record, and read back to an equal record."""

import dataclasses
import json

from model.records import GameSpec, Step, Trajectory, load_trajectories, save_trajectories


def record():
    game = GameSpec("h" * 16, "img_3:r1", (0, 0), (2, 1), 10, 60.0, "test")
    steps = [Step(0, (0, 0), 3, (1, 1), probs=[0.125] * 8, think_ms=0.5),
             Step(1, (1, 1), 4, (2, 1), reaction_ms=812.0, time_left_s=41.5)]
    return Trajectory("p-17", "human", game, steps, "success", practice=True, clock_s=18.5)


def test_to_dict_is_asdict_with_key_and_difficulty():
    t = record()
    want = dataclasses.asdict(t)
    want["game"]["key"], want["game"]["difficulty"] = t.game.key, 2
    assert t.to_dict() == want
    assert json.dumps(t.to_dict()) == json.dumps(want)      # same field order, same JSON


def test_to_dict_shares_nothing_mutable():
    t = record()
    d = t.to_dict()
    d["steps"][0]["probs"][0] = 1.0
    d["steps"].append({})
    assert t.steps[0].probs[0] == 0.125 and len(t.steps) == 2


def test_saved_records_read_back_equal(tmp_path):
    t = record()
    save_trajectories(tmp_path / "t.jsonl", [t, t])
    assert load_trajectories(tmp_path / "t.jsonl") == [t, t]
