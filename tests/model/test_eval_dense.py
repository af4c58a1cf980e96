"""The dense protocol (`airloc eval --protocol dense`) on a tiny dataset with untrained checkpoints:
the symmetries keep each game the same game, and the paired tables are produced."""

import json

import numpy as np
import pytest
import torch
from PIL import Image

from app.cli import main
from model import checkpoint
from model.env.grid import chebyshev
from model.env.patches import patch_at
from model.eval import dense as dn
from model.eval.paired import ClusterBootstrap, mcnemar
from model.nets.embedder import EmbedderConfig, PairEmbedder
from model.nets.policy import AgentConfig, AirLocPolicy


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory):
    """Five 520 x 510 images (one area each) with masks; the test split holds three source images."""
    from model.data import importers
    from model.data.dataset import PreparedDataset
    from model.data.prepare import ImportOptions, build_dataset

    root = tmp_path_factory.mktemp("dense")
    src, masks = root / "imgs", root / "masks"
    src.mkdir()
    masks.mkdir()
    for i in range(5):
        rng = np.random.default_rng(i)
        Image.fromarray(rng.integers(20, 235, (510, 520, 3), dtype=np.uint8)).save(src / f"img{i}.png")
        Image.fromarray((rng.random((510, 520)) > 0.7).astype(np.uint8) * 255).save(masks / f"img{i}.png")
    sources, info = importers.folder(src, masks)
    build_dataset(root / "small", "small", sources, info, ImportOptions(fractions=(0.2, 0.2, 0.6)), progress=False)
    return PreparedDataset.open(root / "small")


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory):
    d = tmp_path_factory.mktemp("ck")
    torch.manual_seed(0)
    emb = checkpoint.save(d / "embedder.pt", "embedder", EmbedderConfig(), PairEmbedder().state_dict())
    ag = checkpoint.save(d / "airloc.pt", "agent", AgentConfig(), AirLocPolicy().state_dict())
    return emb, ag


def test_the_eight_symmetries_are_distinct_and_biject_the_cells():
    cells = [(r, c) for r in range(5) for c in range(5)]
    images = {s.name: s.cell for s in dn.SYMMETRIES}
    assert len(images) == 8
    maps = {tuple(s.cell(c, 5) for c in cells) for s in dn.SYMMETRIES}
    assert len(maps) == 8 and all(sorted(m) == cells for m in maps)
    a = np.arange(2 * 7 * 7).reshape(2, 7, 7)
    for s in dn.SYMMETRIES:      # the cell map is the image map, pixel by pixel
        t = s.image(a)
        assert np.array_equal(t, np.rot90(a[..., ::-1] if s.flip else a, s.quarter_turns, axes=(-2, -1)))
        for r in range(7):
            for c in range(7):
                assert t[(slice(None),) + s.cell((r, c), 7)].tolist() == a[:, r, c].tolist()
    assert dn.split_area_id(dn.symmetric_area_id("x~y", dn.SYMMETRIES[5])) == ("x~y", dn.SYMMETRIES[5])


def test_a_symmetric_game_is_the_same_game(small_dataset):
    ds = small_dataset
    grid = ds.grid
    games = dn.dense_games(ds, "test", 10, per_difficulty=2, seed=0)
    n_areas = len(ds.split_indices("test"))
    assert len(games) == n_areas * 4 * 2 * 8
    by_area = {}
    for g in games:
        base, sym = dn.split_area_id(g.area_id)
        by_area.setdefault((base, g.difficulty), {}).setdefault(sym, []).append(g)
    for (base, d), per_sym in by_area.items():
        assert len(per_sym) == 8
        i = ds.index_of(base)
        area, mask = ds.areas[i], ds.building_mask(i)
        originals = per_sym[dn.IDENTITY]
        for sym, gs in per_sym.items():
            assert len(gs) == len(originals) == 2
            for g0, g in zip(originals, gs):
                # the same search problem: cells transformed together, the distance kept ...
                assert (g.start, g.goal) == (sym.cell(g0.start, 5), sym.cell(g0.goal, 5))
                assert chebyshev(g.start, g.goal) == chebyshev(g0.start, g0.goal) == d
                # ... and what the agent sees at the goal (and anywhere) is the transformed area's patch,
                # which is the original patch under the same transform
                ctx = dn.symmetric_context(ds, g)
                assert np.array_equal(ctx.area, sym.image(area))
                for cell0 in (g0.goal, g0.start, (0, 0), (2, 3)):
                    want = sym.image(patch_at(area, grid, cell0))
                    assert np.array_equal(patch_at(ctx.area, grid, sym.cell(cell0, 5)), want)
                    assert np.array_equal(patch_at(ctx.building_mask[None], grid, sym.cell(cell0, 5), (0.0,)),
                                          sym.image(patch_at(mask[None], grid, cell0, (0.0,))))
    # the K pairs are fixed by the seed, whatever else runs
    assert dn.dense_games(ds, "test", 10, 2, 0) == games and dn.dense_games(ds, "test", 10, 2, 1) != games
    every = dn.dense_games(ds, "test", 10)
    assert len(every) == n_areas * 8 * 25 * 24


def test_cluster_bootstrap_and_mcnemar():
    clusters = ["a"] * 4 + ["b"] * 4 + ["c"] * 2
    bs = ClusterBootstrap(clusters, resamples=500, seed=0)
    ok = np.array([1, 1, 1, 1, 0, 0, 0, 0, 1, 0], float)
    lo, hi = bs.mean_ci(ok)
    assert 0 <= lo < ok.mean() < hi <= 1
    assert bs.mean_ci(np.ones(10)) == (1.0, 1.0)
    assert ClusterBootstrap(["a"] * 3).mean_ci(np.ones(3)) is None      # one cluster: no interval
    t = mcnemar([1, 1, 0, 0, 1], [1, 0, 0, 0, 0])
    assert (t["both"], t["a_only"], t["b_only"], t["neither"]) == (1, 2, 0, 2) and t["p_value"] == pytest.approx(0.5)


def test_a_group_naming_no_agent_is_refused_before_playing(small_dataset, ckpts, tmp_path, capsys):
    emb, _ = ckpts
    out = tmp_path / "dense"
    args = ["eval", str(small_dataset.path), "--protocol", "dense", "--pairs-per-difficulty", "1", "--out", str(out),
            "--quiet", "--group", "both=privileged-local,privileged-locl",
            "--agents", "privileged-random", f"privileged-local:{emb}"]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "--group both: 'privileged-locl' is not an agent of this evaluation" in err
    assert not (out / "dense").exists() or not any((out / "dense").iterdir())     # nothing was played


def test_dense_eval_writes_the_paired_tables_and_resumes(small_dataset, ckpts, tmp_path, monkeypatch, capsys):
    emb, ag = ckpts
    out = tmp_path / "dense"
    args = ["eval", str(small_dataset.path), "--protocol", "dense", "--pairs-per-difficulty", "1", "--out", str(out),
            "--quiet", "--resamples", "200", "--group", "both=privileged-local,airloc",
            "--agents", "privileged-random", f"privileged-local:{emb}", f"airloc:{ag}"]
    assert main(args) == 0
    printed = capsys.readouterr().out
    rep = json.loads((out / "dense.json").read_text())
    names = ["privileged-random", "privileged-local", "airloc"]
    n_areas = len(small_dataset.split_indices("test"))
    assert rep["agents"] == names and rep["config"]["source_images"] == 3
    assert rep["config"]["games_per_run"] == {"10": n_areas * 4 * 8}
    assert [r["agent"] for r in rep["results"]] == names + ["both"]
    rows = {r["agent"]: r for r in rep["results"]}
    both = rows.pop("both")        # the group: per game, the mean of its members
    assert both["play"] == "group" and both["group"]["members"] == ["privileged-local", "airloc"]
    assert both["dense"]["success_pct"] == pytest.approx(
        (rows["privileged-local"]["dense"]["success_pct"] + rows["airloc"]["dense"]["success_pct"]) / 2)
    assert both["group"]["dense_success_pct"] == pytest.approx(
        [rows["privileged-local"]["dense"]["success_pct"], rows["airloc"]["dense"]["success_pct"]])
    assert both["dense"]["step_ratio"] == pytest.approx(both["dense"]["summary"]["step_ratio"])   # pooled
    for r in rows.values():
        assert r["dense"]["step_ratio"] == pytest.approx(r["dense"]["summary"]["step_ratio"])
        d = r["dense"]
        assert d["games"] == n_areas * 32 and d["summary"]["games"] == d["games"]
        lo, hi = d["success_ci95_source_images"]
        assert lo <= d["success_pct"] <= hi
        assert d["step_ratio"] is None or 0 < d["step_ratio"] <= 1
        assert r["fixed"]["summary"]["games"] == len(small_dataset.games("test"))
    assert [(p["a"], p["b"]) for p in rep["pairs"]] == [(names[0], names[1]), (names[0], names[2]),
                                                        (names[0], "both"), (names[1], names[2])]
    for p in rep["pairs"]:
        assert p["dense"]["ci95_source_images"] is not None
        assert (p["fixed"]["p_value"] is None) == (p["b"] == "both")   # no McNemar on a group's shares
    # paired: every agent played exactly the same dense games
    keys = {n: [json.loads(line)["game"]["key"] for line in
                (out / "dense" / "trajectories" / n / "T10-seed0.jsonl" if n == names[0] else
                 out / "dense" / "trajectories" / n / "T10-argmax.jsonl").read_text().splitlines()] for n in names}
    assert keys[names[0]] == keys[names[1]] == keys[names[2]]
    md = (out / "dense.md").read_text()
    assert md in printed
    assert "## Paired differences in success against privileged-random" in md
    assert "## Every pair: paired difference in success" in md and "McNemar p" in md
    assert "| privileged-random | privileged-local | 10 |" in md
    # a rerun plays nothing again; the report is the same
    played = []
    real = dn.play_dense
    monkeypatch.setattr(dn, "play_dense", lambda *a, **k: played.append(a[0].name) or real(*a, **k))
    assert main(args) == 0
    assert played == [] and json.loads((out / "dense.json").read_text())["pairs"] == rep["pairs"]
    # another K is another evaluation: refused in the same folder
    assert main(args[:5] + ["2"] + args[6:]) == 2
    assert "pairs_per_difficulty" in capsys.readouterr().err


def _games(folder):
    """Every run's games as played (moves, cells, probabilities, outcome), without the timings."""
    out = {}
    for f in sorted((folder / "trajectories").rglob("*.jsonl")):
        rows = [json.loads(line) for line in f.read_text().splitlines()]
        out[str(f.relative_to(folder))] = [(r["game"]["key"], r["outcome"],
                                            [(s["action"], s["to_cell"], s.get("probs")) for s in r["steps"]])
                                           for r in rows]
    return out


def test_jobs_play_the_same_games_as_one_process(small_dataset, ckpts, tmp_path, monkeypatch):
    """`--jobs 2`: the runs in two spawned processes, the games and the report those of one process."""
    from model.eval import evaluate as ev

    emb, ag = ckpts
    base = ["eval", str(small_dataset.path), "--protocol", "dense", "--pairs-per-difficulty", "1", "--quiet",
            "--resamples", "200", "--agents", "privileged-random", f"privileged-local:{emb}", f"airloc:{ag}"]
    assert main(base + ["--out", str(tmp_path / "one")]) == 0

    def not_here(*a, **k):
        raise AssertionError("a run was played in the parent process")
    with monkeypatch.context() as mp:      # the workers are spawned: this process must play nothing
        mp.setattr(dn, "play_dense", not_here)
        mp.setattr(ev, "play_unit", not_here)
        assert main(base + ["--out", str(tmp_path / "two"), "--jobs", "2"]) == 0
    for part in ("dense", "fixed"):
        one, two = _games(tmp_path / "one" / part), _games(tmp_path / "two" / part)
        assert one and one == two
    rep1, rep2 = (json.loads((tmp_path / d / "dense.json").read_text()) for d in ("one", "two"))
    assert rep1["pairs"] == rep2["pairs"]
    assert [r["dense"]["success_pct"] for r in rep1["results"]] == [r["dense"]["success_pct"] for r in rep2["results"]]
    # the fixed lists alone, too
    fixed = ["eval", str(small_dataset.path), "--quiet", "--agents", f"privileged-local:{emb}", f"airloc:{ag}"]
    assert main(fixed + ["--out", str(tmp_path / "f1")]) == 0
    assert main(fixed + ["--out", str(tmp_path / "f2"), "--jobs", "2"]) == 0
    assert _games(tmp_path / "f1") == _games(tmp_path / "f2") != {}
    assert main(fixed + ["--out", str(tmp_path / "f3"), "--jobs", "0"]) == 2
