"""The committed checkpoints: each loads alone, says how it was made and on which data, and the
published Dubai numbers are what these files give today."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from model import checkpoint
from model.agents.registry import build
from model.eval.evaluate import ARGMAX, play_unit
from model.eval.metrics import summarize
from model.paths import PROJECT_ROOT

CHECKPOINTS = PROJECT_ROOT / "checkpoints"
FILES = sorted(CHECKPOINTS.glob("*/*.pt"))
RESULTS = PROJECT_ROOT / "docs" / "results" / "dubai-test.md"


def test_the_expected_checkpoints_are_committed():
    names = {p.relative_to(CHECKPOINTS).as_posix() for p in FILES}
    for need in ("dubai/embedder.pt", "dubai/airloc.pt", "dubai/global.pt", "synth/embedder.pt", "synth/airloc.pt"):
        assert need in names


@pytest.mark.parametrize("path", FILES, ids=lambda p: p.relative_to(CHECKPOINTS).as_posix())
def test_checkpoint_loads_alone_and_records_its_provenance(path: Path):
    ck = checkpoint.load(path)
    meta = ck["meta"]
    assert ck["kind"] in {"agent", "embedder", "global", "unet"}
    assert meta["dataset"] == path.parent.name and meta["split"] == "train"
    assert len(meta["dataset_hash"]) == 64
    assert meta["command"].startswith(f"airloc train {'agent' if ck['kind'] == 'agent' else ck['kind']} {meta['dataset']}")
    assert path.stat().st_size < 5_000_000   # small files


def test_dubai_checkpoints_were_trained_on_this_import(dubai_dataset):
    for path in FILES:
        if path.parent.name == "dubai":
            assert checkpoint.load(path)["meta"]["dataset_hash"] == dubai_dataset.hash, path


def _published_success(agent: str) -> float:
    for line in RESULTS.read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) >= 5 and cells[0] == agent and cells[1] == "argmax" and cells[2] == "10" and cells[3] == "176":
            return float(cells[4])
    raise AssertionError(f"{agent} has no argmax T = 10 row in {RESULTS}")


@pytest.mark.parametrize("spec, name", [
    ("airloc:checkpoints/dubai/airloc.pt", "airloc"),
    ("privileged-local:checkpoints/dubai/embedder.pt", "privileged-local"),
    ("global:checkpoints/dubai/global.pt", "global"),
])
def test_published_dubai_numbers_reproduce(dubai_dataset, spec, name):
    """Argmax play is deterministic, so the table in docs/results is exactly what the files give."""
    agent = build(spec)
    games = dubai_dataset.games("test", 10)
    s = summarize(play_unit(agent, dubai_dataset, games, ARGMAX))
    assert s.games == 176
    assert round(s.success_pct, 1) == _published_success(name)


def test_results_table_names_every_dubai_agent():
    text = RESULTS.read_text()
    for path in FILES:
        if path.parent.name == "dubai" and checkpoint.load(path)["kind"] == "agent":
            assert re.search(rf"^\| {re.escape(path.stem)} \| argmax \|", text, re.M), path.stem


@pytest.fixture(scope="module")
def default_dataset(tmp_path_factory):
    """The embedded default as a fresh machine generates it (about a minute on two cores)."""
    from model.data import synth
    from model.data.dataset import PreparedDataset

    return PreparedDataset.open(synth.ensure_default(tmp_path_factory.mktemp("fresh") / "synth", progress=False))


SYNTH_RESULTS = PROJECT_ROOT / "docs" / "results" / "synth-test.md"


def _published_row(results: Path, agent: str, games: int) -> list[str]:
    for line in results.read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) >= 10 and cells[0] == agent and cells[1] == "argmax" and cells[2] == "10" and cells[3] == str(games):
            return cells
    raise AssertionError(f"{agent} has no argmax T = 10 row in {results}")


@pytest.mark.parametrize("spec, name", [
    ("airloc:checkpoints/synth/airloc.pt", "airloc"),
    ("privileged-local:checkpoints/synth/embedder.pt", "privileged-local"),
    ("global:checkpoints/synth/global.pt", "global"),
])
def test_synth_checkpoints_replay_their_numbers_on_the_default_a_fresh_machine_generates(default_dataset, spec, name):
    """The demo study compares participants with these files, so on the data `airloc serve`
    generates they must play as published. (Not its hash: the generator's pixels can differ by
    one level between CPUs - the files were trained on data hashed 788f90fb..., an AMD EPYC
    machine generates 7ac4a1a0... - while every game plays out the same; docs/data.md.)"""
    s = summarize(play_unit(build(spec), default_dataset, default_dataset.games("test", 10), ARGMAX))
    row = _published_row(SYNTH_RESULTS, name, 108)
    assert s.games == 108
    assert f"{s.success_pct:.1f}" == row[4]
    assert (f"{s.step_ratio:.2f}" if s.step_ratio is not None else "–") == row[6]
    assert f"{s.steps:.2f}" == row[8]
    assert f"{s.residual_distance:.2f}" == row[9]


def test_demo_study_agents_build_and_play(default_dataset):
    from app.studies import load_study

    study = load_study(PROJECT_ROOT / "studies" / "demo.toml")
    assert any(s.startswith("airloc:checkpoints/synth/") for s in study.agents.compare)
    game = default_dataset.games("test", 10)[0]
    for spec in study.agents.compare:
        s = summarize(play_unit(build(spec), default_dataset, [game], ARGMAX))
        assert s.games == 1


def _open_on(path: Path, ds):
    """A committed study file opened on a prepared dataset at a test's own path (its `dataset`
    names one under datasets/, which `airloc data import` makes and a clean checkout lacks)."""
    from app.services.studies import open_study
    from app.studies import load_study

    defn = load_study(path)
    return open_study(defn.model_copy(update={"dataset": str(ds.path)}))


def _check_study(study, ds, n: int, T: int) -> None:
    """Its words and its rules agree with its grid; every agent it compares builds and plays."""
    d = study.definition
    assert (ds.grid.rows, ds.grid.cols) == (n, n) and d.games.max_moves == T
    assert f"a {n} x {n} grid of squares" in d.text.instructions
    assert f"at most {T} moves" in d.text.instructions
    assert n == 5 or d.text.screenshot != "game-screen.png"   # (that picture shows a 5x5 game)
    assert sum(d.games.per_difficulty.values()) == 12 and max(d.games.per_difficulty) == ds.grid.max_distance
    game = ds.games("test", T)[0]
    for a in study.agents:
        s = summarize(play_unit(build(a.spec), ds, [game], ARGMAX))
        assert s.games == 1


def test_dubai_study_opens_on_the_dubai_import(dubai_dataset):
    study = _open_on(PROJECT_ROOT / "studies" / "dubai.toml", dubai_dataset)
    names = {a.name for a in study.agents}
    assert {f"airloc-emb12k-seed{k}" for k in range(5)} <= names and "privileged-local-12k" in names
    assert {f"airloc-emb24k-symplay-seed{k}" for k in range(5)} <= names
    assert {f"airloc-emb24k-sym-seed{k}" for k in range(5)} <= names
    _check_study(study, dubai_dataset, 5, 10)


GRIDS_RESULTS = PROJECT_ROOT / "docs" / "results" / "grids.md"
# n: (source px per area, a float as the CLI gives it: the hash covers it; prepared px; T), docs/results/grids.md
GRIDS = {7: (700.0, 360, 14), 9: (900.0, 464, 18)}


@pytest.fixture(scope="module")
def dubai_grids(tmp_path_factory):
    """The shared Dubai images imported as 7x7 and 9x9 grids at the 5x5 import's ground scale."""
    from conftest import DUBAI, need
    from model.data import importers
    from model.data.dataset import PreparedDataset
    from model.data.prepare import ImportOptions, build_dataset

    sources, info = importers.dubai(need(DUBAI))
    out = {}
    for n, (world, px, _) in GRIDS.items():
        path = tmp_path_factory.mktemp("grids") / f"dubai-{n}x{n}"
        build_dataset(path, f"dubai-{n}x{n}", sources, info,
                      ImportOptions(world=world, area_px=px, grid_rows=n, grid_cols=n), progress=False)
        out[n] = PreparedDataset.open(path)
    return out


def test_dubai_7x7_study_opens_on_the_7x7_import(dubai_grids):
    """The 7x7 study's agents were trained on (or do not depend on) its grid: the study refuses
    one that cannot play it, e.g. the 5x5 Global."""
    from app.services.studies import StudyError, open_study
    from app.studies import load_study

    path, ds = PROJECT_ROOT / "studies" / "dubai-7x7.toml", dubai_grids[7]
    study = _open_on(path, ds)
    assert {f"airloc-7x7-seed{k}" for k in range(5)} <= {a.name for a in study.agents}
    _check_study(study, ds, 7, GRIDS[7][2])
    defn = load_study(path)
    wrong = [s.replace("dubai-7x7/global.pt", "dubai/global.pt") for s in defn.agents.compare]
    with pytest.raises(StudyError, match="5x5 grid .* cannot play a 7x7 grid"):
        open_study(defn.model_copy(update={"dataset": str(ds.path),
                                           "agents": defn.agents.model_copy(update={"compare": wrong})}))


def _grids_row(n: int, agent: str) -> list[str]:
    """The agent's row in the grids page's summary table for the n x n folder."""
    block = GRIDS_RESULTS.read_text().split(f"<!-- airloc results: summary runs/eval/grids-{n}x{n}-")[1]
    for line in block.split("<!-- /airloc results -->")[0].splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if cells[:2] == [agent, "argmax"]:
            return cells
    raise AssertionError(f"{agent} has no argmax row in the {n}x{n} summary of {GRIDS_RESULTS}")


@pytest.mark.parametrize("n", sorted(GRIDS))
@pytest.mark.parametrize("spec, name", [
    ("airloc:checkpoints/dubai/airloc.pt", "airloc"),
    ("privileged-local:checkpoints/dubai/embedder.pt", "privileged-local"),
])
def test_published_grid_numbers_reproduce(dubai_grids, n, spec, name):
    """The larger-grid page's fixed-list numbers are what the committed 5x5 files give on the
    7x7 and 9x9 imports (zero-shot; argmax play is deterministic)."""
    ds = dubai_grids[n]
    assert f"`{ds.hash[:16]}`" in GRIDS_RESULTS.read_text()
    T = GRIDS[n][2]
    s = summarize(play_unit(build(spec), ds, ds.games("test", T), ARGMAX))
    row = _grids_row(n, name)
    assert row[2] == str(T) and s.games == len(ds.games("test", T))
    assert f"{s.success_pct:.1f}" == row[3] and f"{s.step_ratio:.2f}" == row[5]


@pytest.mark.parametrize("n, kind, name", [(7, "airloc", "airloc-7x7-seed0"), (7, "airloc", "airloc-7x7-seed1"),
                                           (7, "airloc", "airloc-7x7-seed2"), (7, "airloc", "airloc-7x7-seed3"),
                                           (7, "airloc", "airloc-7x7-seed4"),
                                           (9, "airloc", "airloc-9x9-seed0"),
                                           (7, "global", "global"), (9, "global", "global")])
def test_published_grid_trained_numbers_reproduce(dubai_grids, n, kind, name):
    """The agents trained on the 7x7 and 9x9 imports replay the grids page's fixed-list numbers,
    and were trained on exactly that import."""
    ds = dubai_grids[n]
    path = CHECKPOINTS / f"dubai-{n}x{n}" / f"{name}.pt"
    assert checkpoint.load(path)["meta"]["dataset_hash"] == ds.hash
    T = GRIDS[n][2]
    s = summarize(play_unit(build(f"{kind}:{path}"), ds, ds.games("test", T), ARGMAX))
    row = _grids_row(n, name)
    assert row[2] == str(T) and f"{s.success_pct:.1f}" == row[3]
    if kind == "airloc":                 # (a Global jump has no step ratio: "–")
        assert f"{s.step_ratio:.2f}" == row[5]
