"""Presets (model/train/presets.py): `--preset thesis|authors-code` sets the text's or the released
code's choices, a flag given explicitly wins, the checkpoint records the preset; and every switch
the presets need (position-encoding frequencies, LSTM on the 256-d embedding, no residual,
normalisation by the distance left, uniform pairs, fine-tuned embedder at its own lr, the released
code's reward, Global with all 80 jumps) trains a step on tiny data."""

from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np
import pytest
import torch

from model import checkpoint
from model.agents.airloc import AirLocAgent
from model.agents.global_agent import GlobalAgent
from model.agents.play import context_for, play
from model.env.rewards import reward
from model.nets.position import PositionConfig, encode, frequencies
from model.train import commands, global_offsets, presets, reinforce
from model.train.cli import from_namespace
from model.train.global_offsets import GlobalArgs
from model.train.reinforce import ReinforceArgs
from model.train.runs import Run
from test_train import _untrained_embedder, runs_in_tmp, smooth_dataset  # noqa: F401 (fixtures)

THESIS = dict(freeze_embedder=False, reward="simple", lr=1e-4, lr_drop=1.0, position_freq="power",
              logits_in_input=False, residual=False, norm_group="current", difficulty="pairs")
AUTHORS = dict(freeze_embedder=True, reward="per_step_goal", lr=1e-4, lr_drop=1.0, position_freq="exp",
               position_index="pixel_over_patch", position_table=29, logits_in_input=True, residual=True,
               norm_group="current", norm_cap=6, difficulty="pairs", off_area_fill="mean")


def _parser(name: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser()
    commands.register(p.add_subparsers(dest="command"))
    train = p._subparsers._group_actions[0].choices["train"]
    return train._subparsers._group_actions[0].choices[name]


def _agent(argv):
    return from_namespace(ReinforceArgs, _parser("agent").parse_args(["ds", "--embedder", "e.pt", *argv]))


# -- the presets and the command line ---------------------------------------------------------------
def test_presets_set_the_text_and_the_code():
    t, a, d = _agent(["--preset", "thesis"]), _agent(["--preset", "authors-code"]), _agent([])
    assert {k: getattr(t, k) for k in THESIS} == THESIS and t.preset == "thesis"
    assert {k: getattr(a, k) for k in AUTHORS} == AUTHORS and a.preset == "authors-code"
    assert d == ReinforceArgs("ds", "e.pt")     # no preset: the dataclass defaults, unchanged
    # everything a preset does not name stays the default
    for k in ("iters", "batch", "gamma", "max_moves", "seed", "use_lstm", "use_position", "use_rgb"):
        assert getattr(t, k) == getattr(d, k) == getattr(a, k)
    g = from_namespace(GlobalArgs, _parser("global").parse_args(["ds", "--preset", "thesis"]))
    assert g.jumps == "all" and from_namespace(GlobalArgs, _parser("global").parse_args(["ds"])).jumps == "inside"


def test_an_explicit_flag_wins_over_the_preset():
    a = _agent(["--preset", "thesis", "--lr", "1e-3", "--residual", "--no-fine-tune", "--norm-group", "initial"])
    assert (a.lr, a.residual, a.freeze_embedder, a.norm_group) == (1e-3, True, True, "initial")
    assert (a.position_freq, a.logits_in_input, a.difficulty) == ("power", False, "pairs")   # the rest: the preset
    # a flag equal to the default still counts as given
    assert _agent(["--preset", "authors-code", "--off-area-fill", "black"]).off_area_fill == "black"
    # the opposite flags exist for every switch and set the default back
    assert _agent(["--no-residual", "--residual"]).residual is True
    assert _agent(["--fine-tune"]).freeze_embedder is False and _agent(["--lstm"]).use_lstm is True
    rec = presets.record(a)
    assert rec == {"name": "thesis", "set_otherwise": {"lr": 1e-3, "residual": True, "freeze_embedder": True,
                                                       "norm_group": "initial"}}
    assert presets.record(ReinforceArgs("ds", "e")) == {"name": "default", "set_otherwise": {}}
    with pytest.raises(SystemExit):
        _agent(["--preset", "paper"])
    # in Python: the same rule
    assert presets.args(ReinforceArgs, "thesis", dataset="ds", embedder="e", lr=3e-4) == ReinforceArgs(
        "ds", "e", **{**THESIS, "lr": 3e-4}, preset="thesis")


# -- the network switches --------------------------------------------------------------------------
def test_position_frequencies_by_hand():
    exp = frequencies(128)
    assert torch.allclose(exp, torch.exp(-0.01 * torch.arange(0, 128, 2, dtype=torch.float32)))
    power = frequencies(128, freq="power")
    k = torch.arange(64, dtype=torch.float64)
    assert torch.allclose(power.double(), 1.0 / 100.0 ** (2 * k / 128), rtol=1e-6)
    assert power[0] == 1 and abs(power[-1].item() - 100 ** (-126 / 128)) < 1e-6
    pos = torch.tensor([[1, 3], [-1, 6]])
    e = encode(pos, PositionConfig(freq="power"))
    assert torch.allclose(e[0, 2:4], torch.tensor([np.sin(100 ** (-2 / 128)), np.cos(100 ** (-2 / 128))],
                                                  dtype=torch.float32), atol=1e-6)
    assert not torch.allclose(e, encode(pos, PositionConfig()))
    with pytest.raises(ValueError, match="frequencies"):
        PositionConfig(freq="linear")


def test_the_released_codes_reward():
    assert reward("per_step_goal", True, False, 3) == 2.0      # -1 for the move, +3 on top
    assert reward("per_step_goal", False, True, 3) == -1.0 and reward("per_step_goal", False, False, 1) == -1.0
    assert reward("per_step", True, False, 3) == 3.0           # the product's per_step: +3 instead


def test_uniform_pairs_sampling():
    from model.rules import Grid

    s = reinforce.GameSampler(Grid(), 3, "pairs")
    area, start, goal, _ = s.sample(60000, torch.Generator().manual_seed(0))
    d = (start - goal).abs().max(1).values
    share = torch.bincount(d, minlength=5)[1:].double() / len(d)
    assert torch.allclose(share, torch.tensor([144, 192, 168, 96], dtype=torch.float64) / 600, atol=0.01)


# -- short runs --------------------------------------------------------------------------------------
def _short(ds, emb, tmp_path, name, **kw):
    base = dict(iters=2, batch=8, val_every=2, save_every=2, threads=1, val_flips=1, run=str(tmp_path / name),
                cache_dir=str(tmp_path / "cache"))
    return {"dataset": str(ds.path), "embedder": str(emb), **base, **kw}


def test_train_agent_preset_thesis_records_the_preset(smooth_dataset, tmp_path, capsys):  # noqa: F811
    from app.cli import main

    emb = _untrained_embedder(smooth_dataset, tmp_path / "emb.pt")
    ds = str(smooth_dataset.path)
    assert main(["train", "agent", ds, "--embedder", str(emb), "--preset", "thesis", "--iters", "3", "--batch", "8",
                 "--val-every", "3", "--val-flips", "1", "--quiet", "--lr", "3e-4", "--name", "thesis",
                 "--run", str(tmp_path / "thesis")]) == 0
    ck = checkpoint.load(tmp_path / "thesis" / "best.pt")
    targs, cfg = ck["meta"]["train_args"], ck["config"]
    assert targs["preset"] == "thesis" and targs["lr"] == 3e-4
    assert {k: targs[k] for k in THESIS if k != "lr"} == {k: v for k, v in THESIS.items() if k != "lr"}
    assert ck["meta"]["preset"] == {"name": "thesis", "set_otherwise": {"lr": 3e-4}}
    assert (cfg.freeze_embedder, cfg.logits_in_input, cfg.residual, cfg.position.freq) == (False, False, False, "power")
    assert ck["state_dict"]["rnn.weight_ih_l0"].shape[1] == 256      # the LSTM reads the 256-d embedding only
    run_args = json.loads((tmp_path / "thesis" / "args.json").read_text())
    assert run_args["args"]["preset"] == "thesis"
    capsys.readouterr()
    assert main(["checkpoint", "info", str(tmp_path / "thesis" / "best.pt")]) == 0
    assert "preset: thesis (set otherwise: lr=0.0003)" in capsys.readouterr().out
    # it plays: the converted config alone gives the thesis network
    agent = AirLocAgent.from_checkpoint(tmp_path / "thesis" / "best.pt")
    gm = smooth_dataset.games("val")[0]
    assert play(agent, context_for(smooth_dataset, gm), gm).outcome in ("success", "out_of_moves")


def test_train_agent_preset_authors_code(smooth_dataset, tmp_path):  # noqa: F811
    emb = _untrained_embedder(smooth_dataset, tmp_path / "emb.pt")
    best = reinforce.train(presets.args(ReinforceArgs, "authors-code", **_short(smooth_dataset, emb, tmp_path, "a")),
                           progress=False)
    ck = checkpoint.load(best)
    cfg = ck["config"]
    assert ck["meta"]["preset"] == {"name": "authors-code", "set_otherwise": {}}
    assert (cfg.position.index, cfg.position.table_rows, cfg.position.freq) == ("pixel_over_patch", 29, "exp")
    assert cfg.logits_in_input and cfg.residual and cfg.freeze_embedder
    assert cfg.off_area_fill == tuple(cfg.norm_mean)        # off-area patches are 0 after normalisation
    assert ck["state_dict"]["rnn.weight_ih_l0"].shape[1] == 264


@pytest.mark.parametrize("variant", [
    dict(position_freq="power"),
    dict(logits_in_input=False),
    dict(residual=False),
    dict(norm_group="current", norm_cap=2),
    dict(difficulty="pairs"),
    dict(freeze_embedder=False, embedder_lr=1e-5),
    dict(reward="per_step_goal"),
    dict(position_index="pixel_over_patch", position_table=29),
])
def test_each_switch_trains_a_step(smooth_dataset, tmp_path, variant):  # noqa: F811
    emb = _untrained_embedder(smooth_dataset, tmp_path / "emb.pt")
    reinforce.train(ReinforceArgs(**_short(smooth_dataset, emb, tmp_path, "v", **variant)), progress=False)
    ck = checkpoint.load(tmp_path / "v" / "final.pt")
    assert ck["meta"]["iter"] == 2 and all(ck["meta"]["train_args"][k] == v for k, v in variant.items())
    log = [json.loads(x) for x in (tmp_path / "v" / "log.jsonl").read_text().splitlines()]
    assert log[-1]["iter"] == 2 and np.isfinite(log[-1]["train_loss"])
    # the switch reached the network where it is one
    cfg = ck["config"]
    if "position_freq" in variant:
        assert cfg.position.freq == "power"
    if "logits_in_input" in variant:
        assert not cfg.logits_in_input
    if "residual" in variant:
        assert not cfg.residual
    if "position_index" in variant:
        assert cfg.position.table_rows == 29
    if "embedder_lr" in variant:
        # the embedder moved, at its own rate (the head at --lr)
        start = checkpoint.load(emb)["state_dict"]
        moved = ck["state_dict"]["patch_emb.fc_int.weight"] - start["fc_int.weight"]
        assert 0 < moved.abs().max() < 1e-3 and not cfg.freeze_embedder


def test_embedder_lr_is_its_own_group_and_drops_too():
    from model.train.runs import step_lr

    a, b = torch.nn.Parameter(torch.zeros(1)), torch.nn.Parameter(torch.zeros(1))
    opt = torch.optim.Adam([{"params": [a], "base_lr": 1e-3}, {"params": [b], "lr": 1e-5, "base_lr": 1e-5}], lr=1e-3)
    step_lr(opt, 1e-3, 0.5, 10, 0)
    assert [g["lr"] for g in opt.param_groups] == [1e-3, 1e-5]
    step_lr(opt, 1e-3, 0.5, 10, 5)
    assert [g["lr"] for g in opt.param_groups] == pytest.approx([1e-4, 1e-6])


def test_resume_of_a_run_older_than_a_field(tmp_path):
    args = ReinforceArgs("ds", "e")
    run, _ = Run.start(tmp_path / "r", args)
    run.save_state({"iter": 1})
    saved = json.loads((run.path / "args.json").read_text())
    for k in ("preset", "norm_cap", "embedder_lr", "position_freq", "position_index", "position_table"):
        del saved["args"][k]          # as a run started before these switches existed
    (run.path / "args.json").write_text(json.dumps(saved))
    _, state = Run.start(tmp_path / "r", args, resume=True)
    assert state == {"iter": 1}
    with pytest.raises(ValueError, match="position_freq"):
        Run.start(tmp_path / "r", ReinforceArgs("ds", "e", position_freq="power"), resume=True)


# -- Global with all 80 jumps ------------------------------------------------------------------------
def test_global_with_all_jumps(smooth_dataset, tmp_path):  # noqa: F811
    best = global_offsets.train(presets.args(GlobalArgs, "thesis", dataset=str(smooth_dataset.path), iters=6,
                                             batch=32, val_every=3, threads=1, run=str(tmp_path / "g")),
                                progress=False)
    ck = checkpoint.load(best)
    assert ck["config"].jumps == "all" and ck["meta"]["preset"]["name"] == "thesis"
    assert ck["meta"]["val_acc"] == ck["meta"]["val_acc_unmasked"]
    agent = GlobalAgent.from_checkpoint(best)
    assert agent.jumps == "all"
    games = smooth_dataset.games("val")
    trajs = [play(agent, context_for(smooth_dataset, gm), gm) for gm in games]
    assert abs(np.mean([t.outcome == "success" for t in trajs]) - ck["meta"]["val_acc"]) < 1e-9
    # every one of the 80 offsets can be chosen, also those that leave the grid from this cell
    from model.agents.play import observe
    from model.rules import GameState

    gm = games[0]
    ctx = context_for(smooth_dataset, gm)
    obs = observe(ctx, GameState(ctx.grid, gm.start, gm.goal, gm.max_moves), agent.off_area_fill, False)
    assert (agent.offset_probs(obs) > 0).all()
    inside = GlobalAgent(agent.net, dataclasses.replace(ck["config"], jumps="inside"))
    p = inside.offset_probs(obs)
    assert (p == 0).any() and abs(p.sum() - 1) < 1e-9


def test_committed_checkpoints_keep_their_settings():
    """Old checkpoints name none of the new fields: they load as the defaults they ran with."""
    from model.paths import CHECKPOINTS_DIR

    assert checkpoint.load(CHECKPOINTS_DIR / "dubai" / "global.pt")["config"].jumps == "inside"
    cfg = checkpoint.load(CHECKPOINTS_DIR / "dubai" / "airloc.pt")["config"]
    assert cfg.position == PositionConfig(dim=256, stride=52, patch=48) and cfg.position.freq == "exp"
