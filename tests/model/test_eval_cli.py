"""`airloc eval` and `airloc inspect` end to end on the tiny dataset with untrained checkpoints."""

import json

import numpy as np
import pytest
import torch
from PIL import Image

from app.cli import main
from model import checkpoint
from model.eval import evaluate as ev
from model.nets.embedder import EmbedderConfig, PairEmbedder
from model.nets.policy import AgentConfig, AirLocPolicy
from model.records import load_trajectories


@pytest.fixture
def ckpts(tmp_path):
    torch.manual_seed(0)
    emb = checkpoint.save(tmp_path / "ck" / "embedder.pt", "embedder", EmbedderConfig(), PairEmbedder().state_dict())
    ag = checkpoint.save(tmp_path / "ck" / "airloc.pt", "agent", AgentConfig(), AirLocPolicy().state_dict())
    return emb, ag


def run_eval(ds, out, *agents, extra=()):
    return main(["eval", str(ds.path), "--split", "test", "--agents", *agents, "--out", str(out), "--quiet", *extra])


def test_eval_writes_json_markdown_and_replayable_trajectories(tiny_dataset, ckpts, tmp_path, capsys):
    emb, ag = ckpts
    out = tmp_path / "ev"
    agents = ["privileged-random", f"local:{emb}", f"privileged-local:{emb}", f"airloc:{ag}", f"privileged-airloc:{ag}"]
    assert run_eval(tiny_dataset, out, *agents, extra=["--T", "10", "100", "--seeds", "3"]) == 0
    printed = capsys.readouterr().out
    assert "| privileged-airloc | argmax | 100 |" in printed
    report = json.loads((out / "eval.json").read_text())
    assert report["config"]["dataset_hash"] == tiny_dataset.hash and report["config"]["split"] == "test"
    rows = {(r["agent"], r["T"]): r for r in report["results"]}
    names = ["privileged-random", "local", "privileged-local", "airloc", "privileged-airloc"]
    assert set(rows) == {(n, T) for n in names for T in (10, 100)}
    assert [r["agent"] for r in report["results"] if r["T"] == 10] == names          # spec order
    n_games = len(tiny_dataset.games("test"))
    pr = rows["privileged-random", 10]
    assert pr["play"] == "stochastic" and pr["seeds"] == 3 and pr["summary"]["games"] == 3 * n_games
    assert rows["airloc", 10]["play"] == "deterministic" and rows["airloc", 10]["summary"]["games"] == n_games
    md = (out / "results.md").read_text()
    assert "| Agent | Play | T | Games | Success % | 95% CI |" in md and "d = 4" in md
    assert f"{n_games} × 3" in md
    # the trajectories are the record: metrics recomputed from them match the report
    from model.eval.metrics import Summary, summarize

    trajs = load_trajectories(out / "trajectories" / "privileged-airloc" / "T100-argmax.jsonl")
    assert len(trajs) == n_games and all(t.actor == "privileged-airloc" for t in trajs)
    assert summarize(trajs) == Summary.from_dict(rows["privileged-airloc", 100]["summary"])
    assert all(len(t.steps) <= 100 for t in trajs) and {t.game.max_moves for t in trajs} == {100}
    # at T = 100 a privileged walker that avoids revisits visits all 25 cells: it always succeeds
    assert rows["privileged-random", 100]["summary"]["success_pct"] == 100.0
    for t in trajs:
        assert all(s.probs is not None and len(s.probs) == 8 and s.think_ms >= 0 for s in t.steps)


def test_eval_resumes_and_keeps_stochastic_runs_reproducible(tiny_dataset, ckpts, tmp_path, monkeypatch):
    emb, _ = ckpts
    out = tmp_path / "ev"
    assert run_eval(tiny_dataset, out, "privileged-random", extra=["--seeds", "2"]) == 0
    first = (out / "trajectories" / "privileged-random" / "T10-seed1.jsonl").read_text()

    played = []
    real = ev.play_unit
    monkeypatch.setattr(ev, "play_unit", lambda agent, ds, games, mode, *a, **k: played.append((agent.name, mode))
                        or real(agent, ds, games, mode, *a, **k))
    # rerun with one more seed and one more agent: only the missing runs are played
    assert run_eval(tiny_dataset, out, "privileged-random", f"local:{emb}", extra=["--seeds", "3"]) == 0
    assert played == [("privileged-random", "seed2"), ("local", "argmax")]
    assert (out / "trajectories" / "privileged-random" / "T10-seed1.jsonl").read_text() == first
    report = json.loads((out / "eval.json").read_text())
    assert [(r["agent"], r["seeds"]) for r in report["results"]] == [("privileged-random", 3), ("local", 0)]

    played.clear()
    assert run_eval(tiny_dataset, out, "privileged-random", f"local:{emb}", extra=["--seeds", "3"]) == 0
    assert played == []

    # a fresh folder replays the same seeds to the same games
    other = tmp_path / "ev2"
    assert run_eval(tiny_dataset, other, "privileged-random", extra=["--seeds", "2"]) == 0
    again = [t.to_dict() for t in load_trajectories(other / "trajectories" / "privileged-random" / "T10-seed1.jsonl")]
    for d in again:
        for s in d["steps"]:
            s["think_ms"] = None
    then = [t.to_dict() for t in load_trajectories(out / "trajectories" / "privileged-random" / "T10-seed1.jsonl")]
    for d in then:
        for s in d["steps"]:
            s["think_ms"] = None
    assert again == then
    seed0 = load_trajectories(other / "trajectories" / "privileged-random" / "T10-seed0.jsonl")
    assert [s.action for t in seed0 for s in t.steps] != [s.action for t in load_trajectories(
        other / "trajectories" / "privileged-random" / "T10-seed1.jsonl") for s in t.steps]


def test_stochastic_play_samples_and_seeds(tiny_dataset, ckpts, tmp_path):
    _, ag = ckpts
    out = tmp_path / "ev"
    assert run_eval(tiny_dataset, out, f"airloc:{ag}", extra=["--stochastic", "--seeds", "2", "--T", "20"]) == 0
    files = sorted(p.name for p in (out / "trajectories" / "airloc").iterdir())
    assert files == ["T20-seed0.jsonl", "T20-seed1.jsonl"]
    a, b = (load_trajectories(out / "trajectories" / "airloc" / f) for f in files)
    assert [s.action for t in a for s in t.steps] != [s.action for t in b for s in t.steps]
    # a sampled move is not always the argmax of an untrained, nearly uniform policy
    assert any(s.action != int(np.argmax(s.probs)) for t in a for s in t.steps)


def test_eval_refuses_mixing_and_changed_agents(tiny_dataset, ckpts, tmp_path, capsys):
    emb, ag = ckpts
    out = tmp_path / "ev"
    assert run_eval(tiny_dataset, out, f"local:{emb}") == 0
    assert run_eval(tiny_dataset, out, f"local:{emb}", extra=[]) == 0
    capsys.readouterr()
    # another split into the same folder
    assert main(["eval", str(tiny_dataset.path), "--split", "val", "--agents", "privileged-random",
                 "--out", str(out), "--quiet"]) == 2
    assert "use another --out" in capsys.readouterr().err
    # another checkpoint under the same name
    torch.manual_seed(1)
    emb2 = checkpoint.save(tmp_path / "other" / "embedder.pt", "embedder", EmbedderConfig(), PairEmbedder().state_dict())
    assert run_eval(tiny_dataset, out, f"local:{emb2}") == 2
    assert "different agent" in capsys.readouterr().err
    assert run_eval(tiny_dataset, out, f"local:{emb2}", extra=["--overwrite"]) == 0
    assert json.loads((out / "agents.json").read_text())["local"]["checkpoint"] == str(emb2)
    # bad input
    assert run_eval(tiny_dataset, out, "nonsense") == 2
    assert "unknown kind 'nonsense'" in capsys.readouterr().err
    assert main(["eval", str(tmp_path / "nowhere"), "--agents", "privileged-random", "--quiet"]) == 2
    assert "not a prepared dataset" in capsys.readouterr().err
    assert run_eval(tiny_dataset, out, "privileged-random", extra=["--T", "0"]) == 2


def test_eval_list_shows_the_agents_on_offer(capsys, monkeypatch, ckpts, tmp_path):
    import model.agents.registry as reg

    monkeypatch.setattr(reg, "CHECKPOINTS_DIR", tmp_path / "ck")
    assert main(["eval", "--list"]) == 0
    out = capsys.readouterr().out
    assert "privileged-random" in out and "privileged-local:" in out and "airloc:" in out


def test_inspect_draws_paths_first_steps_and_difficulty(tiny_dataset, ckpts, tmp_path, capsys):
    emb, ag = ckpts
    out = tmp_path / "ev"
    assert run_eval(tiny_dataset, out, "privileged-random", f"airloc:{ag}", f"local:{emb}", extra=["--seeds", "2"]) == 0
    assert main(["inspect", "paths", str(out), "--games", "3", "--out", str(tmp_path / "paths.png")]) == 0
    assert main(["inspect", "difficulty", str(out), "--out", str(tmp_path / "diff.png")]) == 0
    assert main(["inspect", "first-step", str(tiny_dataset.path), "--agent", f"privileged-airloc:{ag}", "--quiet",
                 "--json", "--out", str(tmp_path / "first.png")]) == 0
    for name in ("paths.png", "diff.png", "first.png"):
        img = Image.open(tmp_path / name)
        assert img.size[0] > 400 and img.size[1] > 300
        assert len(set(np.asarray(img.convert("RGB")).reshape(-1, 3)[::97].tobytes())) > 10   # not blank
    fs = json.loads((tmp_path / "first.json").read_text())
    assert fs["start"] == [0, 0] and len(fs["goals"]) == 24 and set(fs["by_distance"]) == {"1", "2", "3", "4"}
    # privileged from the corner: only right, down-right and down have mass
    for g in fs["goals"]:
        p = g["mean_probs"]
        assert sum(p) == pytest.approx(1) and p[0] == p[1] == p[5] == p[6] == p[7] == 0
    capsys.readouterr()
    assert main(["inspect", "recovery", str(out), "--agents", "airloc", "local", "--difficulty", "1"]) == 0
    table = capsys.readouterr().out.splitlines()
    assert table[0].startswith("| Agent | d | Games | Good first move %") and len(table) == 4
    n1 = sum(g.difficulty == 1 for g in tiny_dataset.games("test", 10))
    assert [r.split(" | ")[0:3] for r in table[2:]] == [["| airloc", "1", str(n1)], ["| local", "1", str(n1)]]
    assert main(["inspect", "paths", str(out), "--agents", "nobody"]) == 2
    assert main(["inspect", "first-step", str(tiny_dataset.path), "--agent", "privileged-random", "--start", "9", "9",
                 "--quiet"]) == 2


def test_recovery_splits_games_by_their_first_move():
    """By hand: at d = 1 a first move onto the goal, and a miss that still wins; at d = 2 a move
    closer that fails and a move away that wins. A game only one agent played is left out."""
    from model.eval.inspect import recovery
    from model.records import GameSpec, Step, Trajectory

    def traj(start, goal, cells, outcome, area="a"):
        g = GameSpec("h" * 64, area, start, goal)
        steps = [Step(t, a, 0, b) for t, (a, b) in enumerate(zip([start] + cells[:-1], cells))]
        return Trajectory("x", "agent", g, steps, outcome)

    games = [traj((2, 2), (2, 3), [(2, 3)], "success"),
             traj((2, 2), (1, 2), [(2, 1), (1, 1), (1, 2)], "success", "b"),
             traj((0, 0), (2, 2), [(1, 1)] * 10, "out_of_moves"),
             traj((0, 0), (0, 2), [(1, 0), (0, 1), (0, 2)], "success", "c")]
    mine = {t.game.key: t for t in games}
    other = {t.game.key: t for t in games[:3]}       # did not play the last game
    rows = {(r.agent, r.difficulty): r for r in recovery({"mine": mine, "other": other})}
    d1, d2 = rows["mine", 1], rows["mine", 2]
    assert (d1.games, d1.good_first, d1.success_pct, d1.after_good_pct, d1.after_other_pct) == (2, 1, 100, 100, 100)
    assert (d2.games, d2.good_first, d2.success_pct, d2.after_good_pct, d2.after_other_pct) == (1, 1, 0, 0, None)
    assert recovery({"mine": mine}, [2])[0].after_other_pct == 100   # alone, the last game counts
    with pytest.raises(ValueError, match="no game matches"):
        recovery({"mine": mine}, [4])


def test_gate_sweep_follows_the_embedder_where_it_is_sure(tiny_dataset, ckpts, capsys):
    """Gated at every move (a threshold below any softmax maximum), AiRLoc plays the Local agent
    of its own embedder move for move; off, it plays the dense games as `airloc eval` does."""
    from model.agents.local import LocalAgent
    from model.agents.registry import build
    from model.eval.dense import dense_games, play_dense
    from model.eval.inspect import gate_sweep

    emb, ag = ckpts
    agent = build(f"airloc:{ag}")
    off, everywhere = gate_sweep(agent, tiny_dataset, "val", [0.01])
    assert off.threshold is None and off.gated_moves == 0 and everywhere.gated_pct == 100
    assert agent.gate is None                     # the agent is left as it plays
    games = dense_games(tiny_dataset, "val", 10, 1)
    assert off.games == everywhere.games == len(games)
    local = LocalAgent(agent.policy.patch_emb, norm_mean=agent.cfg.norm_mean, norm_std=agent.cfg.norm_std)
    wins = lambda trajs, d: sum(t.success for t in trajs if t.game.difficulty == d)  # noqa: E731
    as_local = play_dense(local, tiny_dataset, games, "argmax")
    as_eval = play_dense(agent, tiny_dataset, games, "argmax")
    for d, (w, n) in everywhere.wins_by_difficulty.items():
        assert w == wins(as_local, d) and off.wins_by_difficulty[d][0] == wins(as_eval, d)
    assert everywhere.moves == sum(len(t.steps) for t in as_local)

    with pytest.raises(ValueError, match="not an AiRLoc agent"):
        gate_sweep(build(f"local:{emb}"), tiny_dataset, "val", [0.5])
    with pytest.raises(ValueError, match=r"probabilities in \(0, 1\]"):
        gate_sweep(agent, tiny_dataset, "val", [1.5])
    capsys.readouterr()
    assert main(["inspect", "gate", str(tiny_dataset.path), "--agents", f"airloc:{ag}=mine", "--thresholds", "0.01",
                 "--quiet"]) == 0
    table = capsys.readouterr().out.splitlines()
    assert table[0].startswith("| Agent | Gate | Games | Moves gated %") and len(table) == 4
    assert table[2].startswith(f"| mine | off | {len(games)} | 0.0 |")
    assert table[3].startswith(f"| mine | 0.01 | {len(games)} | 100.0 |")
