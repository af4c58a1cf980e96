"""The authors' released AiRLoc, imported with `airloc checkpoint import-original`, replays the
original code's own rollouts (../shared/original-airloc/reference-trajectories.json) in our
environment: same preprocessing (area tensor hashes), same positions and actions, action
probabilities within 1e-4, same embedder logits. Everything goes through the product's normal
paths: the CLI importer, `AirLocAgent.from_checkpoint`, `play()` and the registry."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest
import torch

from conftest import DUBAI, ORIGINAL, need

pytestmark = pytest.mark.shared

TOL = 1e-4


@pytest.fixture(scope="module")
def reference():
    return json.loads((need(ORIGINAL) / "reference-trajectories.json").read_text())


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    """The agent and the standalone embedder, converted through the CLI as a user would."""
    from app.cli import main

    need(ORIGINAL)
    out = tmp_path_factory.mktemp("original")
    agent, emb = out / "airloc-original-rgb.pt", out / "airloc-original-embedder-rgb.pt"
    assert main(["checkpoint", "import-original", str(ORIGINAL / "agent-rgb" / "final_model"),
                 "--embedder", str(ORIGINAL / "embedder-rgb"), "--out", str(agent)]) == 0
    assert main(["checkpoint", "import-original", str(ORIGINAL / "embedder-rgb" / "doerch_embedder"),
                 "--out", str(emb)]) == 0
    return {"agent": agent, "embedder": emb}


def area_id(area: dict) -> str:
    from model.data.prepare import slug

    x, y = area["crop_box_xywh"][:2]
    return f"{slug(area['source'])}_x{x}_y{y}"


def spec_for(ds, reference, entry) -> "GameSpec":  # noqa: F821
    from model.records import GameSpec

    area = reference["areas"][entry["area_index"]]
    assert area["area_index"] == entry["area_index"]
    return GameSpec(ds.hash, area_id(area), tuple(entry["start"]), tuple(entry["goal"]), 10)


def compare_steps(traj, ref_steps, label: str) -> float:
    """Positions and actions exactly, probabilities within TOL; returns the largest prob difference."""
    got = [(list(s.from_cell), s.action, list(s.to_cell)) for s in traj.steps]
    want = [(r["pos_before"], r["action"], r["pos_after"]) for r in ref_steps]
    assert got == want, f"{label}: moves differ\n ours {got}\n orig {want}"
    worst = 0.0
    for s, r in zip(traj.steps, ref_steps):
        d = float(np.abs(np.asarray(s.probs) - np.asarray(r["probs"], np.float64)).max())
        assert d <= TOL, f"{label} step {s.t}: probabilities differ by {d:.2e}\n ours {s.probs}\n orig {r['probs']}"
        worst = max(worst, d)
    return worst


def test_reference_areas_are_preprocessed_bit_for_bit(dubai_dataset, reference, converted):
    """Decoding, crop, antialiased resize, centre crop (the import) and normalisation (the converted
    agent's own config) give the original's exact float32 tensors."""
    from model.agents.airloc import AirLocAgent
    from model.data.prepare import read_rgb

    need(DUBAI)
    policy = AirLocAgent.from_checkpoint(converted["agent"]).policy
    ds = dubai_dataset
    assert len(reference["areas"]) == 10
    for area in reference["areas"]:
        x, y, w, h = area["crop_box_xywh"]
        crop = read_rgb(DUBAI / area["source"])[y:y + h, x:x + w]
        assert hashlib.sha256(np.ascontiguousarray(crop).tobytes()).hexdigest() == area["raw_crop_uint8_sha256"]
        a = torch.from_numpy(np.array(ds.areas[ds.index_of(area_id(area))]))[None]
        with torch.no_grad():
            t = policy.prepare(a)[0].contiguous().numpy()
        assert t.dtype == np.float32 and list(t.shape) == area["tensor_shape"]
        assert hashlib.sha256(t.tobytes()).hexdigest() == area["tensor_float32_sha256"], area["source"]


def test_every_reference_game_is_replayed_exactly(dubai_dataset, reference, converted):
    from model.agents.airloc import AirLocAgent
    from model.agents.play import context_for, play

    agent = AirLocAgent.from_checkpoint(converted["agent"])
    assert agent.name == "airloc-original-rgb"
    assert agent.off_area_fill == (0.456, 0.462, 0.475)
    games = reference["games"]
    assert len(games) == reference["summary"]["n_games"] == 40
    worst, successes = 0.0, 0
    for g in games:
        spec = spec_for(dubai_dataset, reference, g)
        traj = play(agent, context_for(dubai_dataset, spec), spec, deterministic=True)
        worst = max(worst, compare_steps(traj, g["steps"], f"game {g['game_id']}"))
        assert traj.success == g["success"] and traj.n_steps == g["n_steps"], f"game {g['game_id']}"
        assert list(traj.final_cell) == g["final_pos"]
        successes += traj.success
    assert successes == reference["summary"]["n_success"] == 20
    assert worst <= TOL


def test_forced_off_grid_probes(dubai_dataset, reference, converted):
    """Scripted paths that leave the grid on every side: off-area fill and position wrap-around."""
    from model.agents.airloc import AirLocAgent
    from model.agents.play import context_for, play
    from model.nets.position import axis_index

    agent = AirLocAgent.from_checkpoint(converted["agent"])
    results = reference["forced_offgrid_probes"]["results"]
    assert len(results) == 20
    offgrid = 0
    for r in results:
        spec = spec_for(dubai_dataset, reference, r)
        traj = play(agent, context_for(dubai_dataset, spec), spec, forced_actions=r["forced_actions"])
        compare_steps(traj, r["steps"], f"probe {r['probe']} area {r['area_index']}")
        assert traj.outcome == "out_of_moves"
        for s in r["steps"]:
            pos = torch.tensor([s["pos_before"]])
            idx = [int(axis_index(pos[:, i], agent.cfg.position)[0]) for i in (0, 1)]
            assert idx == s["pos_emb_index_row_col"], s
            offgrid += not s["patch_on_grid"]
    assert offgrid > 0


def test_standalone_embedder_logits(dubai_dataset, reference, converted):
    """The converted embedder, loaded as the Local baseline loads it, gives the original's logits."""
    from model.agents.local import LocalAgent
    from model.agents.play import context_for, observe
    from model.env.grid import GameState

    local = LocalAgent.from_checkpoint(converted["embedder"])
    assert local.off_area_fill == (0.456, 0.462, 0.475)
    worst = 0.0
    for g in reference["games"]:
        spec = spec_for(dubai_dataset, reference, g)
        ctx = context_for(dubai_dataset, spec)
        obs = observe(ctx, GameState(ctx.grid, spec.start, spec.goal), local.off_area_fill, False)
        got = local.logits(obs).numpy().astype(np.float64)
        worst = max(worst, float(np.abs(got - np.asarray(g["embedder_start_goal_logits"])).max()))
    assert worst <= TOL, f"embedder logits differ by up to {worst:.2e}"


def test_converted_agent_is_selectable_by_spec(dubai_dataset, reference, converted):
    """`airloc:PATH` (and the bare path) build the converted agent under its release name."""
    from model.agents import registry
    from model.agents.play import context_for, play

    for text in (f"airloc:{converted['agent']}", str(converted["agent"])):
        agent = registry.build(text)
        assert agent.name == "airloc-original-rgb"
    g = reference["games"][1]
    spec = spec_for(dubai_dataset, reference, g)
    compare_steps(play(agent, context_for(dubai_dataset, spec), spec), g["steps"], "game 1 via the registry")
    priv = registry.build(f"privileged-airloc:{converted['agent']}")
    assert priv.name == "privileged-airloc-original-rgb"
    local = registry.build(f"local:{converted['embedder']}")
    assert "original" in local.name


def test_files_saved_on_cuda_convert_on_a_cpu(tmp_path):
    """The embedders and the U-Net were saved on cuda:0; the import maps them to the CPU."""
    from model import checkpoint
    from model import original

    for rel in ("embedder-rgb/doerch_embedder", "embedder-semseg/doerch_embedder", "unet/final_unet"):
        path = need(ORIGINAL / rel)
        if not torch.cuda.is_available():
            with pytest.raises(RuntimeError, match="CUDA"):
                torch.load(path, weights_only=True)    # what a plain load does on this machine
        conv = original.convert(path)
        out = conv.save(tmp_path / f"{conv.name}.pt")
        ck = checkpoint.load(out)
        assert ck["meta"]["source"]["file"] == path.name
        assert all(v.device.type == "cpu" for v in ck["state_dict"].values())
