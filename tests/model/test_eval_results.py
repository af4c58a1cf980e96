"""`airloc results PAGE.md`: the results pages' tables regenerated from eval folders (tiny data,
untrained checkpoints): blocks filled, the rest of the page kept, idempotent, --check."""

import json

import numpy as np
import pytest
import torch
from PIL import Image

from app.cli import main
from model import checkpoint
from model.eval.results import parse_spec, render_page
from model.nets.embedder import EmbedderConfig, PairEmbedder
from model.nets.policy import AgentConfig, AirLocPolicy


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    """A dense folder (three agents) and a fixed-list folder with argmax and sampled play at T = 10, 30."""
    from model.data import importers
    from model.data.prepare import ImportOptions, build_dataset

    root = tmp_path_factory.mktemp("results")
    src, masks = root / "imgs", root / "masks"
    src.mkdir()
    masks.mkdir()
    for i in range(4):
        rng = np.random.default_rng(i)
        Image.fromarray(rng.integers(20, 235, (510, 520, 3), dtype=np.uint8)).save(src / f"img{i}.png")
        Image.fromarray((rng.random((510, 520)) > 0.7).astype(np.uint8) * 255).save(masks / f"img{i}.png")
    sources, info = importers.folder(src, masks)
    ds = root / "small"
    build_dataset(ds, "small", sources, info, ImportOptions(fractions=(0.25, 0.25, 0.5)), progress=False)
    torch.manual_seed(0)
    emb = checkpoint.save(root / "embedder.pt", "embedder", EmbedderConfig(), PairEmbedder().state_dict())
    ag = checkpoint.save(root / "airloc.pt", "agent", AgentConfig(), AirLocPolicy().state_dict())
    dense, fixed = root / "dense", root / "fixed"
    agents = ["privileged-random", f"privileged-local:{emb}", f"airloc:{ag}"]
    assert main(["eval", str(ds), "--protocol", "dense", "--pairs-per-difficulty", "1", "--out", str(dense),
                 "--quiet", "--resamples", "100", "--reference", "airloc", "--agents", *agents]) == 0
    for extra in ([], ["--stochastic"]):
        assert main(["eval", str(ds), "--T", "10", "30", "--seeds", "2", "--out", str(fixed), "--quiet",
                     "--agents", *agents, *extra]) == 0
    return dense, fixed


def _page(dense, fixed):
    return (f"# A page\n\nProse stays.\n\n<!-- airloc results: summary {dense} reference=airloc -->\nold table\n"
            f"<!-- /airloc results -->\n\nMore prose.\n\n"
            f"<!-- airloc results: difficulty {dense} agents=airloc,privileged-random -->\n<!-- /airloc results -->\n"
            f"<!-- airloc results: play {fixed} T=30 agents=airloc,privileged-local,privileged-random -->\n"
            f"<!-- /airloc results -->\n"
            f"<!-- airloc results: main {fixed} T=10 -->\n<!-- /airloc results -->\n"
            f"<!-- airloc results: pairs {dense} reference=airloc -->\n<!-- /airloc results -->\n")


def test_results_page_is_regenerated_from_the_folders(folders, tmp_path, capsys):
    dense, fixed = folders
    page = tmp_path / "page.md"
    page.write_text(_page(dense, fixed))
    assert main(["results", str(page), "--check"]) == 1       # the blocks are not what the folders give
    assert main(["results", str(page)]) == 0
    text = page.read_text()
    assert text.startswith("# A page\n\nProse stays.\n\n") and "More prose." in text and "old table" not in text
    rep = json.loads((dense / "dense.json").read_text())
    rows = {r["agent"]: r for r in rep["results"]}
    summary = text.split("reference=airloc -->\n")[1].split("<!--")[0].splitlines()
    assert summary[0].startswith("| Agent | Play | T | Fixed success %") and "agent − airloc" in summary[0]
    assert [line.split(" | ")[0] for line in summary[2:]] == ["| privileged-random", "| privileged-local", "| airloc"]
    assert summary[4].startswith("| airloc | argmax | 10 |") and "| reference |" in summary[4]
    pl = next(line for line in summary if line.startswith("| privileged-local |"))
    pair = next(p for p in rep["pairs"] if {p["a"], p["b"]} == {"airloc", "privileged-local"})
    sign = 1 if pair["a"] == "privileged-local" else -1
    assert f"| {sign * pair['dense']['difference_pct'] + 0.0:+.1f} |" in pl
    assert f"| {rows['privileged-local']['dense']['success_pct']:.1f} |" in pl
    diff = text.split("agents=airloc,privileged-random -->\n")[1].split("<!--")[0].splitlines()
    assert [line.split(" | ")[0] for line in diff[2:]] == ["| airloc", "| privileged-random"]
    assert "fixed d = 1" in diff[0] and "dense d = 4" in diff[0]
    play = text.split("privileged-random -->\n", 2)[2].split("<!--")[0].splitlines()
    assert [line.split(" | ")[:2] for line in play[2:]] == [["| airloc", "30"], ["| privileged-local", "30"],
                                                            ["| privileged-random", "30"]]
    assert play[4].split(" | ")[2] == "–" and play[4].split(" | ")[6] == "2"   # always sampled: no argmax, 2 seeds
    main_rows = text.split(f"main {fixed} T=10 -->\n")[1].split("<!--")[0].splitlines()
    assert all(" | 10 | " in line for line in main_rows[2:])
    assert len(main_rows) == 2 + 5          # 2 walkers x (argmax, sampled) + Privileged Random
    # idempotent, and --check agrees
    assert render_page(text)[0] == text
    capsys.readouterr()
    assert main(["results", str(page), "--check"]) == 0
    assert "up to date" in capsys.readouterr().out


def test_bad_blocks_are_refused(folders, tmp_path, capsys):
    dense, _ = folders
    with pytest.raises(ValueError, match="KIND"):
        parse_spec(f"table {dense}")
    with pytest.raises(ValueError, match="unknown option"):
        parse_spec(f"summary {dense} colour=red")
    page = tmp_path / "p.md"
    page.write_text(f"<!-- airloc results: summary {dense} agents=nobody -->\n<!-- /airloc results -->\n")
    assert main(["results", str(page)]) == 2 and "no results for nobody" in capsys.readouterr().err
    page.write_text(f"<!-- airloc results: summary {tmp_path / 'none'} -->\n<!-- /airloc results -->\n")
    assert main(["results", str(page)]) == 2 and "not found" in capsys.readouterr().err
    page.write_text("no blocks\n")
    assert main(["results", str(page)]) == 2


@pytest.fixture(scope="module")
def grid_folders(tmp_path_factory):
    """Dense folders on a 5x5 and a 7x7 tiny dataset (the 7x7 at the same ground scale: 700 px areas
    prepared to 360 px), each with two untrained AiRLoc 'seeds' grouped, and Privileged Local."""
    from model.data import importers
    from model.data.prepare import ImportOptions, build_dataset

    root = tmp_path_factory.mktemp("grids")
    src = root / "imgs"
    src.mkdir()
    for i in range(4):
        pixels = np.random.default_rng(i).integers(20, 235, (705, 710, 3), dtype=np.uint8)
        Image.fromarray(pixels).save(src / f"img{i}.png")
    sources, info = importers.folder(src)
    ds5, ds7 = root / "small5", root / "small7"
    build_dataset(ds5, "small5", sources, info, ImportOptions(fractions=(0.25, 0.25, 0.5)), progress=False)
    build_dataset(ds7, "small7", sources, info, ImportOptions(world=700, area_px=360, grid_rows=7, grid_cols=7,
                                                               fractions=(0.25, 0.25, 0.5)), progress=False)
    emb = checkpoint.save(root / "embedder.pt", "embedder", EmbedderConfig(), PairEmbedder().state_dict())
    seeds = []
    for k in range(2):
        torch.manual_seed(k)
        seeds.append(checkpoint.save(root / f"airloc-s{k}.pt", "agent", AgentConfig(), AirLocPolicy().state_dict()))
    out = []
    for ds, T in ((ds5, 10), (ds7, 14)):
        d = root / f"dense-{ds.name}"
        assert main(["eval", str(ds), "--protocol", "dense", "--pairs-per-difficulty", "1", "--T", str(T),
                     "--out", str(d), "--quiet", "--resamples", "50", "--group", "ag=airloc-s0,airloc-s1",
                     "--agents", f"airloc:{seeds[0]}", f"airloc:{seeds[1]}", f"privileged-local:{emb}",
                     "privileged-random"]) == 0
        out.append(d)
    return out


def test_seeds_and_grids_blocks(grid_folders, tmp_path, capsys):
    d5, d7 = grid_folders
    page = tmp_path / "grids.md"
    page.write_text(f"<!-- airloc results: seeds {d7} group=ag reference=privileged-local -->\n"
                    f"<!-- /airloc results -->\n"
                    f"<!-- airloc results: grids {d5},{d7} group=ag reference=privileged-local "
                    f"agents=privileged-random,global -->\n<!-- /airloc results -->\n"
                    f"<!-- airloc results: difficulty {d7} -->\n<!-- /airloc results -->\n")
    assert main(["results", str(page)]) == 0
    text = page.read_text()
    rep5, rep7 = (json.loads((d / "dense.json").read_text()) for d in (d5, d7))
    rows7 = {r["agent"]: r for r in rep7["results"]}
    seeds = text.split("reference=privileged-local -->\n")[1].split("<!--")[0].splitlines()
    assert seeds[0].startswith("| ag (T = 14) |")
    assert [line.split(" | ")[0] for line in seeds[2:]] == ["| airloc-s0", "| airloc-s1", "| **mean ± sd over the 2**",
                                                            "| median"]
    a, b = (rows7[n]["fixed"]["summary"]["success_pct"] for n in ("airloc-s0", "airloc-s1"))
    assert f"**{(a + b) / 2:.1f} ± " in seeds[4]
    assert f"{(a + b) / 2:.1f} (between " in seeds[5]
    pair = next(p for p in rep7["pairs"] if {p["a"], p["b"]} == {"ag", "privileged-local"})
    sign = 1 if pair["a"] == "ag" else -1
    assert f"| {sign * pair['dense']['difference_pct'] + 0.0:+.1f} |" in seeds[4]
    grid = text.split("agents=privileged-random,global -->\n")[1].split("<!--")[0].splitlines()
    assert [line.split(" | ")[:2] for line in grid[2:]] == [["| 5 x 5", "10"], ["| 7 x 7", "14"]]
    assert grid[3].endswith("| not run |")                   # no Global on the 7x7 grid
    assert f"| {rep7['config']['fixed_games_per_run']} / {rep7['config']['games_per_run']['14']} |" in grid[3]
    assert f"| {rows7['privileged-local']['fixed']['summary']['success_pct']:.1f} |" in grid[3]
    diff = text.split(f"difficulty {d7} -->\n")[1].split("<!--")[0].splitlines()
    assert "fixed d = 6" in diff[0] and "dense d = 6" in diff[0]   # difficulties 1..6 on 7x7
    assert render_page(text)[0] == text
    capsys.readouterr()
    assert main(["results", str(page), "--check"]) == 0
    page.write_text(f"<!-- airloc results: seeds {d7} -->\n<!-- /airloc results -->\n")
    assert main(["results", str(page)]) == 2 and "needs group=NAME" in capsys.readouterr().err
    page.write_text(f"<!-- airloc results: seeds {d7} group=privileged-local -->\n<!-- /airloc results -->\n")
    assert main(["results", str(page)]) == 2 and "not a --group row" in capsys.readouterr().err
