"""--device auto|cpu|cuda: cpu runs (the tested default), auto is cpu where torch sees no GPU, cuda
without one is refused with a message that says why; state and checkpoints are CPU tensors; the
agents' per-game inference path gives the full step's probabilities bit for bit.
The CUDA runs at the end need a GPU (skipped here)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from model import checkpoint
from model.device import DeviceError, resolve, to_cpu

HAS_CUDA = torch.cuda.is_available()
no_cuda = pytest.mark.skipif(HAS_CUDA, reason="this machine has CUDA")
needs_cuda = pytest.mark.skipif(not HAS_CUDA, reason="needs a CUDA GPU")


@pytest.fixture(autouse=True)
def runs_in_tmp(tmp_path, monkeypatch):
    monkeypatch.setenv("AIRLOC_RUNS", str(tmp_path / "runs"))
    monkeypatch.delenv("AIRLOC_AGENT_DEVICE", raising=False)


def test_resolve():
    assert resolve("cpu") == torch.device("cpu") and resolve(None) == torch.device("cpu")
    assert resolve("auto").type == ("cuda" if HAS_CUDA else "cpu")
    with pytest.raises(DeviceError, match="unknown device"):
        resolve("tpu")


@no_cuda
def test_cuda_without_a_gpu_says_why():
    with pytest.raises(DeviceError) as e:
        resolve("cuda")
    msg = str(e.value)
    assert "--device cuda: CUDA is not available" in msg and "--device cpu" in msg
    assert ("no CUDA support" in msg) == (torch.version.cuda is None)
    with pytest.raises(DeviceError, match="AIRLOC_AGENT_DEVICE cuda"):
        resolve("cuda", what="AIRLOC_AGENT_DEVICE")


def test_to_cpu_keeps_structure():
    state = {"a": torch.ones(2), "b": [torch.zeros(1), 3, "x"], "c": (1.5, {"d": torch.arange(3)})}
    out = to_cpu(state)
    assert out["b"][1:] == [3, "x"] and out["c"][0] == 1.5 and torch.equal(out["c"][1]["d"], torch.arange(3))
    assert out["a"] is state["a"]     # CPU tensors are written as they are


# -- training and evaluation from the command line -------------------------------------------------
@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    from conftest import write_image
    from model.data import importers
    from model.data.dataset import PreparedDataset
    from model.data.prepare import ImportOptions, build_dataset

    root = tmp_path_factory.mktemp("dev")
    for i in range(3):
        write_image(root / "imgs" / f"i{i}.png", size=(1020, 510), seed=i)
    sources, info = importers.folder(root / "imgs")
    build_dataset(root / "d", "d", sources, info, ImportOptions(fractions=(0.34, 0.33, 0.33)), progress=False)
    return PreparedDataset.open(root / "d")


def _train(main, ds, tmp_path, device, tag):
    emb = tmp_path / f"emb-{tag}.pt"
    assert main(["train", "embedder", str(ds.path), "--iters", "3", "--batch", "8", "--val-every", "3", "--quiet",
                 "--device", device, "--run", str(tmp_path / f"e-{tag}"), "--out", str(emb)]) == 0
    agent = tmp_path / f"agent-{tag}.pt"
    assert main(["train", "agent", str(ds.path), "--embedder", str(emb), "--iters", "4", "--batch", "8",
                 "--val-every", "2", "--save-every", "2", "--quiet", "--device", device, "--cache-dir",
                 str(tmp_path / "cache"), "--run", str(tmp_path / f"a-{tag}"), "--out", str(agent)]) == 0
    return emb, agent


def test_device_cpu_and_auto_train_the_same_and_evaluate(ds, tmp_path, capsys):
    from app.cli import main

    emb, agent = _train(main, ds, tmp_path, "cpu", "cpu")
    ck = checkpoint.load(agent)
    assert ck["meta"]["train_args"]["device"] == "cpu"
    state = torch.load(tmp_path / "a-cpu" / "state.pt", map_location="cpu", weights_only=True)
    assert all(t.device.type == "cpu" for t in state["policy"].values())
    if not HAS_CUDA:    # auto is cpu here: the same run, bit for bit
        _, agent2 = _train(main, ds, tmp_path, "auto", "auto")
        a, b = ck["state_dict"], checkpoint.load(agent2)["state_dict"]
        assert all(torch.equal(a[k], b[k]) for k in a)
    # a resume may move a run to another device (it only changes where it computes)
    assert main(["train", "agent", str(ds.path), "--embedder", str(emb), "--iters", "6", "--batch", "8",
                 "--val-every", "2", "--save-every", "2", "--quiet", "--device", "auto", "--cache-dir",
                 str(tmp_path / "cache"), "--run", str(tmp_path / "a-cpu"), "--out", str(agent), "--resume"]) == 0
    assert checkpoint.load(tmp_path / "a-cpu" / "final.pt")["meta"]["iter"] == 6
    capsys.readouterr()
    assert main(["eval", str(ds.path), "--split", "val", "--agents", f"airloc:{agent}", f"local:{emb}",
                 "--device", "cpu", "--quiet", "--out", str(tmp_path / "ev")]) == 0
    assert "airloc" in capsys.readouterr().out


@no_cuda
@pytest.mark.parametrize("argv", [
    ["train", "embedder", "DS", "--iters", "2"],
    ["train", "global", "DS", "--iters", "2"],
    ["train", "unet", "DS", "--iters", "2"],
    ["train", "agent", "DS", "--embedder", "EMB", "--iters", "2"],
    ["train", "agent", "DS", "--embedder", "EMB", "--iters", "2", "--seeds", "0-1"],
    ["eval", "DS", "--agents", "privileged-random", "--split", "val"],
])
def test_device_cuda_without_cuda_is_refused_clearly(ds, tmp_path, capsys, argv):
    from app.cli import main

    emb = tmp_path / "emb.pt"
    if "EMB" in argv:
        _train_embedder_only(main, ds, tmp_path, emb)
    argv = [str(ds.path) if a == "DS" else str(emb) if a == "EMB" else a for a in argv]
    capsys.readouterr()
    assert main(argv + ["--device", "cuda", "--quiet"] if argv[0] == "train" else argv + ["--device", "cuda"]) == 2
    err = capsys.readouterr().err
    assert "--device cuda: CUDA is not available" in err and "use --device cpu" in err.lower()
    assert not list((tmp_path / "runs").glob("*/state.pt"))      # nothing started


def _train_embedder_only(main, ds, tmp_path, emb):
    assert main(["train", "embedder", str(ds.path), "--iters", "2", "--batch", "8", "--val-every", "2", "--quiet",
                 "--run", str(tmp_path / "e"), "--out", str(emb)]) == 0


def test_registry_device_and_the_web_setting(monkeypatch, tmp_path):
    from model.agents import registry
    from model.agents.airloc import AirLocAgent
    from model.nets.policy import AgentConfig, AirLocPolicy

    cfg = AgentConfig(lstm_step="cell")
    path = checkpoint.save(tmp_path / "a.pt", "agent", cfg, AirLocPolicy(cfg).state_dict(), {"name": "a"})
    agent = registry.build(f"airloc:{path}")
    assert isinstance(agent, AirLocAgent) and agent.device.type == "cpu"
    monkeypatch.setenv("AIRLOC_AGENT_DEVICE", "auto")
    assert registry.build(f"privileged-airloc:{path}").inner.device.type == ("cuda" if HAS_CUDA else "cpu")
    if not HAS_CUDA:
        monkeypatch.setenv("AIRLOC_AGENT_DEVICE", "cuda")
        with pytest.raises(DeviceError, match="AIRLOC_AGENT_DEVICE cuda: CUDA is not available"):
            registry.build(f"airloc:{path}")
        assert registry.build(f"airloc:{path}", device="cpu").device.type == "cpu"   # given explicitly: wins

    from app.settings import Settings

    assert Settings().agent_device in ("auto", "cpu", "cuda")
    with pytest.raises(ValueError):
        Settings(agent_device="gpu")


# -- the inference path: per-game features, functional layers, the same numbers ------------------
def test_relu_max_pool_equals_max_pool_of_relu():
    from model.nets.policy import _relu_max_pool

    g = torch.Generator().manual_seed(0)
    for shape in [(1, 6, 48, 48), (3, 9, 24, 24), (2, 54, 6, 6), (1, 4, 7, 6)]:
        y = torch.randn(shape, generator=g)
        y[y.abs() < 0.3] = 0.0
        want = F.max_pool2d(torch.relu(y), 2, 2)
        assert torch.equal(_relu_max_pool(y, torch.nn.MaxPool2d(2, 2)), want)
    y = torch.randn(1, 2, 9, 9, generator=g)     # another pool: max_pool2d itself
    assert torch.equal(_relu_max_pool(y, torch.nn.MaxPool2d(3, 2, 1)), F.max_pool2d(torch.relu(y), 3, 2, 1))


def _configs():
    from model.nets.embedder import EmbedderConfig
    from model.nets.policy import AgentConfig
    from model.nets.position import PositionConfig

    yield AgentConfig(lstm_step="cell")
    yield AgentConfig(lstm_step="fused")
    yield AgentConfig(lstm_step="cell", use_lstm=False, residual=False)
    yield AgentConfig(lstm_step="cell", use_position=False, logits_in_input=False)
    yield AgentConfig(lstm_step="fused", position=PositionConfig(index="pixel_over_patch", table_rows=29))
    yield AgentConfig(lstm_step="cell", seg="gt", embedder=EmbedderConfig(in_channels=4))
    yield AgentConfig(lstm_step="cell", seg="unet", embedder=EmbedderConfig(in_channels=4), use_rgb=False)
    yield AgentConfig(lstm_step="cell", symmetric_logits=True)
    yield AgentConfig(lstm_step="cell", seg="gt", embedder=EmbedderConfig(in_channels=4), symmetric_logits=True)


@pytest.mark.parametrize("cfg", list(_configs()), ids=lambda c: f"{c.lstm_step}-seg{c.seg}-pos{c.use_position}"
                         f"-lstm{c.use_lstm}-{c.position.index}" + ("-symmetric" if c.symmetric_logits else ""))
def test_agent_moves_equal_the_full_policy_step_bit_for_bit(cfg):
    """AirLocAgent computes the goal's features once per game and runs the layers as functions:
    the probabilities are those of AirLocPolicy.step on the pair, exactly."""
    from model.agents.airloc import AirLocAgent
    from model.agents.base import GameContext
    from model.agents.play import play
    from model.env.grid import Grid
    from model.nets.policy import AirLocPolicy
    from model.records import GameSpec

    torch.manual_seed(1)
    pol = AirLocPolicy(cfg)
    with torch.no_grad():       # weights that give a spread of outputs (not the init's near-zeros)
        for p in pol.parameters():
            p.add_(0.05 * torch.randn_like(p))
    agent = AirLocAgent(pol, "a")
    assert agent.frozen is not None          # on the CPU: the traced step, checked here against the full one
    rng = np.random.default_rng(0)
    grid = Grid()
    for i in range(6):
        pairs = grid.pairs_at_distance(1 + i % 4)
        s, g = pairs[rng.integers(len(pairs))]
        area = rng.random((3, 256, 256), dtype=np.float32)
        mask = (rng.random((256, 256)) > 0.6).astype(np.float32)
        ctx = GameContext(area, grid, s, g, building_mask=mask)
        tr = play(agent, ctx, GameSpec("r", f"r{i}", s, g), deterministic=False, rng=np.random.default_rng(i))
        # the same moves, each computed as one full step on the (current, goal) pair
        from model.agents.play import observe
        from model.rules import GameState

        st = GameState(grid, s, g, 10)
        state = None
        for step in tr.steps:
            o = observe(ctx, st, agent.off_area_fill, cfg.seg == "gt")
            t = lambda a: torch.from_numpy(np.ascontiguousarray(a))[None]  # noqa: E731
            masks = (t(o.patch_mask), t(o.goal_mask)) if cfg.seg == "gt" else (None, None)
            with torch.no_grad():
                logits, state, _ = pol.step(t(o.patch), t(o.goal), torch.tensor([o.position]), state, *masks)
            want = torch.softmax(logits[0].double(), -1).numpy()
            assert np.array_equal(np.asarray(step.probs), want), (i, step.t)
            st.step(step.action)


def test_the_traced_step_can_be_switched_off(monkeypatch):
    from model.agents.airloc import AirLocAgent
    from model.nets.policy import AgentConfig, AirLocPolicy

    monkeypatch.setenv("AIRLOC_AGENT_JIT", "0")
    assert AirLocAgent(AirLocPolicy(AgentConfig(lstm_step="cell")), "a").frozen is None


def test_agent_moves_between_devices():
    from model.agents.airloc import AirLocAgent
    from model.nets.policy import AgentConfig, AirLocPolicy

    agent = AirLocAgent(AirLocPolicy(AgentConfig(lstm_step="cell")), "a", device="auto")
    assert agent.device.type == ("cuda" if HAS_CUDA else "cpu")
    assert next(agent.policy.parameters()).device.type == agent.device.type
    assert agent.to("cpu").device.type == "cpu"


# -- on a GPU (skipped without one) --------------------------------------------------------------
@needs_cuda
def test_cuda_training_runs_and_saves_cpu_tensors(ds, tmp_path):
    from app.cli import main

    emb, agent = _train(main, ds, tmp_path, "cuda", "cuda")
    for path in (emb, agent, tmp_path / "a-cuda" / "final.pt"):
        assert all(t.device.type == "cpu" for t in checkpoint.load(path)["state_dict"].values())
    state = torch.load(tmp_path / "a-cuda" / "state.pt", map_location="cpu", weights_only=True)
    assert all(t.device.type == "cpu" for t in state["policy"].values())
    # the same games, drawn by the CPU generator: close to the CPU run (other kernels round otherwise)
    _, cpu_agent = _train(main, ds, tmp_path, "cpu", "cpu2")
    a, b = checkpoint.load(agent)["state_dict"], checkpoint.load(cpu_agent)["state_dict"]
    assert all(torch.allclose(a[k], b[k], atol=1e-2) for k in a)   # 4 Adam steps of lr 1e-3 at most apart


@needs_cuda
def test_cuda_agent_plays_like_the_cpu_agent():
    from model.agents.airloc import AirLocAgent
    from model.agents.base import GameContext
    from model.agents.play import play
    from model.env.grid import Grid
    from model.nets.policy import AgentConfig, AirLocPolicy
    from model.records import GameSpec

    torch.manual_seed(0)
    pol = AirLocPolicy(AgentConfig(lstm_step="cell"))
    cpu, gpu = AirLocAgent(pol, "a"), AirLocAgent(AirLocPolicy(pol.cfg), "b", device="cuda")
    gpu.policy.load_state_dict(pol.state_dict())
    grid = Grid()
    area = np.random.default_rng(0).random((3, 256, 256), dtype=np.float32)
    for s, g in grid.pairs_at_distance(2)[:5]:
        ctx = GameContext(area, grid, s, g)
        a, b = play(cpu, ctx, GameSpec("r", "x", s, g)), play(gpu, ctx, GameSpec("r", "x", s, g))
        for x, y in zip(a.steps, b.steps):
            assert np.allclose(x.probs, y.probs, atol=1e-5)
