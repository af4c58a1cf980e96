"""`airloc train ... --seeds 0-1 --jobs 2`: each seed a process and a run of its own; a multi-seed
run that was interrupted (stopped by Ctrl-C, stopped early, or a seed that never saved) and then
resumed gives the checkpoints and logs of the uninterrupted one; finished seeds are skipped."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from model import checkpoint
from model.train import seeds as seeds_mod
from model.train.cli import add_arguments, from_namespace, given, to_argv
from model.train.embedder import EmbedderArgs
from model.train.reinforce import ReinforceArgs



@pytest.fixture(scope="module")
def ramp_dataset(tmp_path_factory):
    """Like test_train.py's smooth dataset: colour ramps, so a few steps learn something."""
    from model.data import importers
    from model.data.dataset import PreparedDataset
    from model.data.prepare import ImportOptions, build_dataset

    root = tmp_path_factory.mktemp("ramps")
    (root / "imgs").mkdir()
    rng = np.random.default_rng(0)
    for i in range(4):
        h, w = 510, 1010
        y, x = np.mgrid[0:h, 0:w].astype(np.float32)
        img = np.stack([x / w, y / h, 0.5 + 0.3 * np.sin(0.04 * x) * np.sin(0.04 * y)], -1)
        img = np.clip(img + 0.05 * rng.standard_normal((h, w, 3)), 0, 1)
        Image.fromarray((img * 220 + 20).astype(np.uint8)).save(root / "imgs" / f"r{i}.png")
    sources, info = importers.folder(root / "imgs")
    out = root / "ramps"
    build_dataset(out, "ramps", sources, info, ImportOptions(fractions=(0.5, 0.25, 0.25)), progress=False)
    return PreparedDataset.open(out)


@pytest.fixture(scope="module")
def embedder_ckpt(ramp_dataset, tmp_path_factory):
    from model.nets.embedder import EmbedderConfig, EmbedderModelConfig, PairEmbedder
    from model.train.data import channel_stats, load_split
    from model.train.embedder import init_weights

    mean, std = channel_stats(load_split(ramp_dataset, "train").areas)
    cfg = EmbedderModelConfig(net=EmbedderConfig(), norm_mean=mean, norm_std=std)
    torch.manual_seed(0)
    net = PairEmbedder(cfg.net)
    init_weights(net)
    return checkpoint.save(tmp_path_factory.mktemp("emb") / "emb.pt", "embedder", cfg, net.state_dict(),
                           {"dataset_hash": ramp_dataset.hash})


@pytest.fixture(autouse=True)
def runs_in_tmp(tmp_path, monkeypatch):
    monkeypatch.setenv("AIRLOC_RUNS", str(tmp_path / "runs"))


def _parse(cls, argv):
    import argparse

    p = argparse.ArgumentParser()
    add_arguments(p, cls)
    return p.parse_args(argv)


# -- the pieces ----------------------------------------------------------------------------------
def test_parse_seeds():
    assert seeds_mod.parse_seeds("0-4") == [0, 1, 2, 3, 4]
    assert seeds_mod.parse_seeds("3") == [3]
    assert seeds_mod.parse_seeds("0,2,5-6,2") == [0, 2, 5, 6]
    for bad in ("", "a", "4-2", "-1", "1-x"):
        with pytest.raises(ValueError, match="--seeds"):
            seeds_mod.parse_seeds(bad)


def test_seed_paths():
    assert seeds_mod.seed_path("ck/my.pt", 3) == Path("ck/my-seed3.pt")
    assert seeds_mod.seed_path("runs/agent-x", 0) == Path("runs/agent-x-seed0")


@pytest.mark.parametrize("cls, argv", [
    (ReinforceArgs, ["ds", "--embedder", "e.pt", "--fine-tune", "--no-residual", "--lr", "3e-4", "--seed", "4",
                     "--preset", "thesis", "--residual", "--norm-cap", "6", "--name", "a b", "--device", "auto"]),
    (ReinforceArgs, ["ds", "--embedder", "e.pt"]),
    (EmbedderArgs, ["ds", "--no-flips", "--offsets", "grid", "--lr", "0.1", "--run", "runs/x"]),
])
def test_to_argv_parses_back_to_the_same_args(cls, argv):
    ns = _parse(cls, argv)
    explicit = given(cls, ns)
    again = _parse(cls, to_argv(cls, explicit))
    assert given(cls, again) == explicit
    assert from_namespace(cls, again) == from_namespace(cls, ns)


def test_plan_names_each_seed_and_refuses_existing_runs(ramp_dataset, embedder_ckpt, tmp_path):
    explicit = {"dataset": str(ramp_dataset.path), "embedder": str(embedder_ckpt), "out": str(tmp_path / "my.pt"),
                "iters": 2}
    folder, runs = seeds_mod.plan("agent", ReinforceArgs, explicit, [0, 3], resume=False, overwrite=False)
    assert [r.seed for r in runs] == [0, 3] and [r.args.seed for r in runs] == [0, 3]
    assert runs[1].run == Path(os.environ["AIRLOC_RUNS"]) / "agent-ramps-airloc-seed3"
    assert runs[1].out == tmp_path / "my-seed3.pt" and runs[1].args.name == "airloc-seed3"
    assert folder == Path(os.environ["AIRLOC_RUNS"]) / "agent-ramps-airloc-seeds"
    runs[1].run.mkdir(parents=True)
    (runs[1].run / "args.json").write_text("{}")
    with pytest.raises(FileExistsError, match="--resume"):
        seeds_mod.plan("agent", ReinforceArgs, explicit, [0, 3], resume=False, overwrite=False)
    with pytest.raises(ValueError, match="--seed or --seeds"):
        seeds_mod.plan("agent", ReinforceArgs, {**explicit, "seed": 1}, [0], resume=False, overwrite=False)


def test_progress_of_a_resumed_seed_is_not_shown_twice(tmp_path, monkeypatch):
    """A resumed seed cuts its log.jsonl back to its checkpoint and writes on from there: the
    parent shows only the records after that, not the whole history again."""
    said = []
    monkeypatch.setattr(seeds_mod, "_say", said.append)
    run = tmp_path / "run"
    run.mkdir()
    sr = seeds_mod.SeedRun(seed=1, args=ReinforceArgs(dataset="d", embedder="e", iters=1000), argv=[], run=run, out=None, log=tmp_path / "l")
    recs = [json.dumps({"iter": i, "val_success_flips": i / 1000}) for i in (0, 250, 500)]
    (run / "log.jsonl").write_text("\n".join(recs) + "\n")
    seeds_mod._report_progress("agent", sr)
    assert [x.split("iter ")[1].split("/")[0] for x in said] == ["0", "250", "500"]
    (run / "log.jsonl").write_text("\n".join(recs[:2]) + "\n")                 # resumed from iter 250
    seeds_mod._report_progress("agent", sr)
    (run / "log.jsonl").write_text("\n".join(recs[:2] + [json.dumps({"iter": 500, "val_success_flips": 0.6})]) + "\n")
    seeds_mod._report_progress("agent", sr)
    assert [x.split("iter ")[1].split("/")[0] for x in said] == ["0", "250", "500", "500"]
    assert "0.6000" in said[-1]


def test_summary_mean_sd_and_median_seed(tmp_path):
    from model.nets.policy import AgentConfig

    runs = []
    for seed, score in [(0, 0.781), (1, 0.772), (2, 0.788), (3, 0.5)]:
        run = tmp_path / f"r-seed{seed}"
        meta = {"iter": 10 + seed, "val_success": 0.7, "val_success_flips": score}
        checkpoint.save(run / "best.pt", "agent", AgentConfig(), {}, meta)
        checkpoint.save(run / "final.pt", "agent", AgentConfig(), {}, {"iter": 20, "wall_s": 1.5})
        sr = seeds_mod.SeedRun(seed, None, [], run, None, tmp_path / f"seed{seed}.log")
        sr.rc = 0 if seed < 3 else 1         # seed 3 failed: not in the statistics
        runs.append(sr)
    s = seeds_mod.summarize("agent", runs)
    assert s["n"] == 3 and s["score_key"] == "val_success_flips"
    assert abs(s["mean"] - 0.780333) < 1e-6 and abs(s["sd"] - 0.008021) < 1e-6   # sample sd, as docs/training.md
    assert s["median_seed"] == 0 and s["median_seed_score"] == 0.781
    assert [r["status"] for r in s["seeds"]] == ["done", "done", "done", "failed (exit 1)"]
    assert s["seeds"][2]["best_iter"] == 12 and s["seeds"][2]["wall_s"] == 1.5
    text = seeds_mod.format_summary(s)
    assert "mean 0.7803 +- 0.0080 (sd)" in text and "median seed: 0 (0.7810)" in text
    # an even count: the lower of the two middle seeds
    runs[3].rc = 0
    assert seeds_mod.summarize("agent", runs)["median_seed"] == 1


# -- whole multi-seed runs -------------------------------------------------------------------------
def _argv(ds, emb, tmp_path, run, iters, *extra):
    return ["train", "agent", str(ds.path), "--embedder", str(emb), "--iters", str(iters), "--batch", "16",
            "--lr", "1e-3", "--val-every", "3", "--save-every", "3", "--val-flips", "1",
            "--cache-dir", str(tmp_path / "cache"), "--run", str(tmp_path / run), "--out", str(tmp_path / f"{run}.pt"),
            "--seeds", "0-1", "--jobs", "2", *extra]


def _same_runs(tmp_path, a: str, b: str, seeds=(0, 1)):
    strip = lambda p: [{k: v for k, v in json.loads(x).items() if k != "wall_s"}  # noqa: E731
                       for x in p.read_text().splitlines()]
    for k in seeds:
        ra, rb = tmp_path / f"{a}-seed{k}", tmp_path / f"{b}-seed{k}"
        for name in ("final.pt", "best.pt"):
            sa, sb = checkpoint.load(ra / name)["state_dict"], checkpoint.load(rb / name)["state_dict"]
            assert sa.keys() == sb.keys() and all(torch.equal(sa[x], sb[x]) for x in sa), (k, name)
        assert strip(ra / "log.jsonl") == strip(rb / "log.jsonl"), k
        pa, pb = checkpoint.load(tmp_path / f"{a}-seed{k}.pt"), checkpoint.load(tmp_path / f"{b}-seed{k}.pt")
        assert all(torch.equal(pa["state_dict"][x], pb["state_dict"][x]) for x in pa["state_dict"])
        assert pa["meta"]["name"] == pb["meta"]["name"] == f"airloc-seed{k}"


def test_resumed_multi_seed_run_equals_the_uninterrupted_one(ramp_dataset, embedder_ckpt, tmp_path, capsys):
    from app.cli import main

    ds, emb = ramp_dataset, embedder_ckpt
    assert main(_argv(ds, emb, tmp_path, "full", 6)) == 0
    out = capsys.readouterr().out
    assert "seed 0: iter 6/6" in out and "seed 1: done" in out and "median seed" in out
    summary = json.loads((tmp_path / "full-seeds" / "summary.json").read_text())
    assert [r["seed"] for r in summary["seeds"]] == [0, 1] and summary["n"] == 2
    assert summary["score_key"] == "val_success" and 0 <= summary["mean"] <= 1
    # the seeds really are different runs
    s0 = checkpoint.load(tmp_path / "full-seed0" / "final.pt")["state_dict"]
    s1 = checkpoint.load(tmp_path / "full-seed1" / "final.pt")["state_dict"]
    assert not torch.equal(s0["fc.weight"], s1["fc.weight"])
    assert checkpoint.load(tmp_path / "full-seed1" / "final.pt")["meta"]["train_args"]["seed"] == 1

    # interrupted: both seeds stopped after 3 of the 6 iterations, and seed 1 as if killed before
    # its first save (its folder holds only what a run writes at its start)
    assert main(_argv(ds, emb, tmp_path, "part", 3)) == 0
    for f in ("state.pt", "best.pt", "final.pt"):
        (tmp_path / "part-seed1" / f).unlink()
    (tmp_path / "part-seed1.pt").unlink()
    capsys.readouterr()
    assert main(_argv(ds, emb, tmp_path, "part", 6)) == 2            # existing runs: refused without --resume
    assert "--resume" in capsys.readouterr().err
    assert main(_argv(ds, emb, tmp_path, "part", 6, "--resume", "--lr", "0.5")) == 2   # other settings: refused
    assert "other settings (lr)" in capsys.readouterr().err
    assert main(_argv(ds, emb, tmp_path, "part", 6, "--resume")) == 0
    out = capsys.readouterr().out
    assert "seed 0: started (resuming)" in out and "seed 1: started (from scratch)" in out
    _same_runs(tmp_path, "full", "part")

    # resumed again: every seed has finished, nothing runs
    before = (tmp_path / "part-seed0" / "final.pt").stat().st_mtime_ns
    assert main(_argv(ds, emb, tmp_path, "part", 6, "--resume")) == 0
    out = capsys.readouterr().out
    assert "seed 0: finished before" in out and "seed 1: finished before" in out and "started" not in out
    assert (tmp_path / "part-seed0" / "final.pt").stat().st_mtime_ns == before


def test_ctrl_c_stops_every_seed_with_its_state_and_resume_finishes_them(ramp_dataset, embedder_ckpt, tmp_path):
    """SIGINT to the parent: each seed saves its state at its next iteration and stops; --resume
    then gives what an uninterrupted run gives."""
    ds, emb = ramp_dataset, embedder_ckpt
    iters = 120
    cmd = lambda run, *x: [sys.executable, "-m", "app.cli",  # noqa: E731
                           *_argv(ds, emb, tmp_path, run, iters, "--val-every", "40", "--save-every", "10", *x)]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    full = subprocess.run(cmd("full"), env=env, capture_output=True, text=True, timeout=600)
    assert full.returncode == 0, full.stdout + full.stderr

    # SIGINT back to its default in the child: a suite started in the background (nohup, `&` in a
    # script) hands SIG_IGN down, and a Python started with SIGINT ignored never sees Ctrl-C
    p = subprocess.Popen(cmd("cut"), env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    t0 = time.time()
    while not all((tmp_path / f"cut-seed{k}" / "state.pt").exists() for k in (0, 1)):
        assert p.poll() is None and time.time() - t0 < 300, p.stdout.read() if p.poll() is not None else "slow"
        time.sleep(0.05)
    p.send_signal(signal.SIGINT)
    out, _ = p.communicate(timeout=300)
    assert p.returncode == 130, out
    assert "continue with the same command and --resume" in out
    stopped = [torch.load(tmp_path / f"cut-seed{k}" / "state.pt", weights_only=True)["iter"] for k in (0, 1)]
    assert min(stopped) < iters, (stopped, out)     # stopped part-way (each at an iteration boundary)

    again = subprocess.run(cmd("cut", "--resume"), env=env, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stdout + again.stderr
    _same_runs(tmp_path, "full", "cut")


def test_a_failing_seed_is_reported(ramp_dataset, embedder_ckpt, tmp_path, capsys):
    from app.cli import main

    # every seed's --out lies under a file, where no checkpoint can be written: each run fails at its end
    (tmp_path / "blocked").write_text("")
    argv = ["train", "embedder", str(ramp_dataset.path), "--iters", "2", "--batch", "8", "--val-every", "2",
            "--run", str(tmp_path / "emb"), "--seeds", "0-1", "--jobs", "2"]
    assert main(argv + ["--out", str(tmp_path / "blocked" / "e.pt")]) == 1
    out = capsys.readouterr().out
    assert "FAILED" in out and "seed0.log" in out
    assert json.loads((tmp_path / "emb-seeds" / "summary.json").read_text())["seeds"][0]["status"].startswith("failed")
