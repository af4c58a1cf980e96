"""Training: returns and their normalisation by hand, the embedding cache against live
embeddings, checkpoint round-trips, resume == uninterrupted, and short runs that learn."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from PIL import Image

from model import checkpoint
from model.agents.airloc import AirLocAgent
from model.agents.base import Observation
from model.agents.global_agent import GlobalAgent
from model.agents.play import context_for, play
from model.env.batched import BatchedEnv, patch_bank
from model.nets.embedder import load_pair_network
from model.nets.policy import AgentConfig, AirLocPolicy
from model.train import embedder as emb_train
from model.train import global_offsets, reinforce, unet as unet_train
from model.train.cache import CachedEmbedder, LiveEmbedder, build_cache, cached_embeddings
from model.train.data import PairSampler, channel_stats, crop, flip_offsets, load_split


# -- a small dataset with spatial structure that a few steps can learn: red grows to the right,
# green downwards (so the direction between two patches shows in their colours), blue is texture
def ramp_image(rng, w=1010, h=510):
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    img = np.stack([x / w, y / h, 0.5 + 0.3 * np.sin(0.04 * x) * np.sin(0.04 * y)], -1)
    img = np.clip(img + 0.05 * rng.standard_normal((h, w, 3)), 0, 1)
    mask = (img[..., 2] > 0.6).astype(np.uint8) * 255
    return (img * 220 + 20).astype(np.uint8), mask


@pytest.fixture(scope="module")
def smooth_dataset(tmp_path_factory):
    from model.data import importers
    from model.data.dataset import PreparedDataset
    from model.data.prepare import ImportOptions, build_dataset

    root = tmp_path_factory.mktemp("smooth")
    (root / "imgs").mkdir()
    (root / "masks").mkdir()
    rng = np.random.default_rng(0)
    for i in range(6):
        img, mask = ramp_image(rng)
        Image.fromarray(img).save(root / "imgs" / f"s{i}.png")
        Image.fromarray(mask).save(root / "masks" / f"s{i}.png")
    sources, info = importers.folder(root / "imgs", root / "masks")
    out = root / "smooth"
    build_dataset(out, "smooth", sources, info, ImportOptions(fractions=(0.5, 0.25, 0.25)), progress=False)
    return PreparedDataset.open(out)


@pytest.fixture(autouse=True)
def runs_in_tmp(tmp_path, monkeypatch):
    monkeypatch.setenv("AIRLOC_RUNS", str(tmp_path / "runs"))


# -- returns -------------------------------------------------------------------------------------
def test_discounted_returns_by_hand():
    r = torch.tensor([[0.0, 0.0, 3.0, 0.0], [-1.0, -1.0, -1.0, -1.0]])
    G = reinforce.discounted_returns(r, 0.9)
    assert torch.allclose(G[0], torch.tensor([2.43, 2.7, 3.0, 0.0]))
    assert torch.allclose(G[1], torch.tensor([-3.439, -2.71, -1.9, -1.0]))


def test_return_normalisation_by_hand():
    # three games: two of initial distance 1 (2 and 1 valid moves), one of distance 2 (2 moves)
    G = torch.tensor([[1.0, 3.0, 0.0], [5.0, 0.0, 0.0], [2.0, 4.0, 0.0]])
    valid = torch.tensor([[True, True, False], [True, False, False], [True, True, False]])
    d = torch.tensor([1, 1, 2])
    A = reinforce.normalise_returns(G, valid, d)
    # group d=1: values 1, 3, 5 -> mean 3, population std sqrt(8/3)
    s = (8 / 3) ** 0.5
    assert torch.allclose(A[0, :2], torch.tensor([-2 / s, 0.0]), atol=1e-6)
    assert torch.allclose(A[1, 0], torch.tensor(2 / s), atol=1e-6)
    # group d=2: values 2, 4 -> mean 3, std 1
    assert torch.allclose(A[2, :2], torch.tensor([-1.0, 1.0]))
    assert (A[~valid] == 0).all()
    # a group with one move has std 0: it becomes 0 (std replaced by 1), not NaN
    one = reinforce.normalise_returns(torch.tensor([[7.0]]), torch.tensor([[True]]), torch.tensor([3]))
    assert one.item() == 0.0
    # per-move groups ("current" distance) are [B, T]
    cur = reinforce.normalise_returns(G, valid, torch.tensor([[1, 2, 0], [1, 0, 0], [2, 2, 0]]))
    assert torch.allclose(cur[0, 0], torch.tensor(-1.0)) and torch.allclose(cur[1, 0], torch.tensor(1.0))


def test_game_sampler_draws_valid_games():
    from model.env.grid import Grid

    s = reinforce.GameSampler(Grid(), 7)
    area, start, goal, flip = s.sample(4000, torch.Generator().manual_seed(0))
    d = (start - goal).abs().max(1).values
    assert area.max() < 7 and flip.max() == 3 and start.min() >= 0 and goal.max() <= 4
    counts = torch.bincount(d, minlength=5)[1:]
    assert counts.min() > 900 and counts.max() < 1100   # uniform over difficulties 1..4


# -- data ----------------------------------------------------------------------------------------
def test_crop_and_flip_labels_agree_with_the_game(smooth_dataset):
    from model.env.patches import patch_at

    data = load_split(smooth_dataset, "train")
    g = data.grid
    a = data.areas
    # a grid cell cropped with a flip is the flipped patch of the mirrored cell, as the game shows it
    for f in range(4):
        top, left, _, _ = g.box((1, 3))
        p = crop(a, torch.tensor([0]), torch.tensor([top]), torch.tensor([left]), g.patch, torch.tensor([f]))[0]
        r, c = (g.rows - 1 - 1 if f & 2 else 1), (g.cols - 1 - 3 if f & 1 else 3)
        assert np.array_equal(p.numpy(), patch_at(a[0].numpy(), g, (r, c), flip=f))
    t = flip_offsets(emb_train.neighbour_offsets())
    assert t[1].tolist() == [0, 7, 6, 5, 4, 3, 2, 1]   # mirror left-right: up-right <-> up-left ...
    assert t[2].tolist() == [4, 3, 2, 1, 0, 7, 6, 5]


def test_pair_sampler_keeps_patches_inside_and_labels_right(smooth_dataset):
    data = load_split(smooth_dataset, "train")
    offs = emb_train.neighbour_offsets()
    s = PairSampler(data, offs, flips=False)
    gen = torch.Generator().manual_seed(0)
    cur, goal, label, _, _ = s.sample(64, gen)
    assert cur.shape == (64, 3, 48, 48) and label.max() < 8
    aligned = PairSampler(data, offs, aligned=True, flips=False)
    cur, goal, label, _, _ = aligned.sample(32, gen)
    # an aligned pair is a pair of grid patches: find it in the patch bank
    bank = patch_bank(data.areas, data.grid)
    flat = bank[:, :-1].reshape(-1, 3 * 48 * 48)
    for i in range(8):
        hit = (flat == cur[i].reshape(1, -1)).all(1).nonzero()
        assert len(hit) >= 1


def test_channel_stats():
    x = torch.stack([torch.zeros(3, 4, 4), torch.ones(3, 4, 4)])
    mean, std = channel_stats(x)
    assert np.allclose(mean, 0.5, atol=1e-12) and np.allclose(std, 0.5, atol=1e-12)


# -- cache -----------------------------------------------------------------------------------------
@pytest.mark.parametrize("seg,symmetric", [("none", False), ("gt", False), ("none", True), ("gt", True)])
def test_cached_embeddings_equal_live_embeddings(smooth_dataset, seg, symmetric):
    from model.nets.embedder import EmbedderConfig

    torch.manual_seed(0)
    data = load_split(smooth_dataset, "train", with_masks=True)
    g = data.grid
    cfg = AgentConfig(embedder=EmbedderConfig(in_channels=4 if seg == "gt" else 3), seg=seg,
                      norm_mean=(0.4, 0.5, 0.6), norm_std=(0.2, 0.3, 0.25), off_area_fill=(0.1, 0.2, 0.3),
                      symmetric_logits=symmetric)
    pol = AirLocPolicy(cfg).eval()
    bank = patch_bank(data.areas[:2], g, cfg.off_area_fill)
    mbank = patch_bank(data.masks[:2], g, (0.0,)) if seg == "gt" else None
    cache = build_cache(pol, bank, mbank, 4, progress=False)
    env = BatchedEnv(bank, g, 10, "simple", mbank)
    gen = torch.Generator().manual_seed(1)
    area, start, goal, flip = reinforce.GameSampler(g, 2).sample(48, gen)
    env.reset(area, start, goal, flip)
    cached, live = CachedEmbedder(cache), LiveEmbedder(pol, seg == "gt")
    cached.reset(env)
    live.reset(env)
    with torch.no_grad():
        for _ in range(6):   # random walks, leaving the area too
            env.pos = env.pos + torch.randint(-1, 2, env.pos.shape, generator=gen)
            ec, lc = cached(env)
            el, ll = live(env)
            cm, gm = env.mask_patches() if seg == "gt" else (None, None)
            e_ref, l_ref = pol.embed(env.patches(), env.goal_patches(), cm, gm)   # the inference path
            assert torch.allclose(ec, e_ref, atol=1e-5) and torch.allclose(lc, l_ref, atol=1e-5)
            assert torch.allclose(el, e_ref, atol=1e-5) and torch.allclose(ll, l_ref, atol=1e-5)


@pytest.mark.parametrize("symmetric", [False, True])
def test_live_embeddings_skip_finished_games(smooth_dataset, symmetric):
    """Fine-tuning embeds only the games still on: their rows equal the reference embedding,
    a finished game's row is zero, and the gradient reaches the embedder through the live rows."""
    torch.manual_seed(0)
    data = load_split(smooth_dataset, "train")
    g = data.grid
    pol = AirLocPolicy(AgentConfig(symmetric_logits=symmetric, freeze_embedder=False))
    env = BatchedEnv(patch_bank(data.areas[:2], g, pol.cfg.off_area_fill), g, 10, "simple")
    gen = torch.Generator().manual_seed(3)
    env.reset(*reinforce.GameSampler(g, 2, "pairs").sample(40, gen))
    live = LiveEmbedder(pol, False)
    live.reset(env)
    env.step(torch.randint(8, (40,), generator=gen))
    env.done[::3] = True                                 # a third of the games over, whatever happened
    assert 0 < int(env.done.sum()) < 40
    e, l = live(env)
    with torch.no_grad():
        e_ref, l_ref = pol.embed(env.patches(), env.goal_patches())
    on = ~env.done
    assert torch.allclose(e[on], e_ref[on], atol=1e-5) and torch.allclose(l[on], l_ref[on], atol=1e-5)
    assert not e[env.done].any() and not l[env.done].any()
    (e.sum() + l.sum()).backward()
    assert pol.patch_emb.fc_int.weight.grad is not None and pol.patch_emb.fc_int.weight.grad.abs().sum() > 0


def test_cache_file_is_reused_and_keyed(smooth_dataset, tmp_path):
    data = load_split(smooth_dataset, "val")
    pol = AirLocPolicy(AgentConfig())
    bank = patch_bank(data.areas[:1], data.grid)
    a = cached_embeddings(pol, bank, None, 1, tmp_path, progress=False)
    files = list(tmp_path.glob("embeddings-*.pt"))
    assert len(files) == 1
    b = cached_embeddings(pol, bank, None, 1, tmp_path, progress=False)
    assert torch.equal(a.hidden, b.hidden)
    with torch.no_grad():
        pol.patch_emb.fc_int.bias.add_(1.0)    # other weights: another cache
    d = cached_embeddings(pol, bank, None, 1, tmp_path, progress=False)
    assert len(list(tmp_path.glob("embeddings-*.pt"))) == 2
    sym = AirLocPolicy(dataclasses.replace(pol.cfg, symmetric_logits=True))
    sym.load_state_dict(pol.state_dict())
    c = cached_embeddings(sym, bank, None, 1, tmp_path, progress=False)   # other logits: another cache
    assert len(list(tmp_path.glob("embeddings-*.pt"))) == 3
    assert torch.allclose(c.hidden, d.hidden, atol=1e-5) and not torch.allclose(c.logits, d.logits, atol=1e-4)


# -- training runs -----------------------------------------------------------------------------
def _embedder(ds, tmp_path, iters=100, **kw):
    args = emb_train.EmbedderArgs(str(ds.path), iters=iters, batch=64, lr=3e-3, val_every=50, save_every=50,
                                  threads=1, run=str(tmp_path / "emb"), **kw)
    return emb_train.train(args, progress=False), args


@pytest.fixture(scope="module")
def trained_embedder(smooth_dataset, tmp_path_factory):
    """A short pretraining run (~100 steps), shared by the tests that need a useful embedder."""
    d = tmp_path_factory.mktemp("trained")
    path, _ = _embedder(smooth_dataset, d)
    return path, d / "emb"


def _untrained_embedder(ds, path, seg="none"):
    """An initialised (untrained) embedder checkpoint for ds, for tests that only need one to exist."""
    from model.nets.embedder import EmbedderConfig, EmbedderModelConfig

    mean, std = channel_stats(load_split(ds, "train").areas)
    cfg = EmbedderModelConfig(net=EmbedderConfig(in_channels=4 if seg == "gt" else 3), norm_mean=mean,
                              norm_std=std, seg=seg)
    torch.manual_seed(0)
    net = emb_train.PairEmbedder(cfg.net)
    emb_train.init_weights(net)
    return checkpoint.save(path, "embedder", cfg, net.state_dict(), {"dataset_hash": ds.hash})


def test_embedder_training_learns(smooth_dataset, trained_embedder):
    path, run = trained_embedder
    log = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    net, cfg, meta = load_pair_network(path, "embedder")
    # untrained, the validation accuracy is chance (1/8); a short run lifts it clearly
    untrained = emb_train.PairEmbedder(cfg.net)
    emb_train.init_weights(untrained)
    from model.train.data import grid_pairs

    pairs = grid_pairs(load_split(smooth_dataset, "val"), emb_train.neighbour_offsets())
    before = emb_train.accuracy_on(untrained.eval(), cfg, pairs)["val_acc"]
    after = emb_train.accuracy_on(net, cfg, pairs)["val_acc"]
    assert before < 0.2 and after > 0.4, (before, after, log)
    assert meta["dataset_hash"] == smooth_dataset.hash and meta["command"].startswith("airloc")
    assert cfg.norm_mean == channel_stats(load_split(smooth_dataset, "train").areas)[0]


def test_distillation_teaches_one_view_what_eight_gave_the_teacher(smooth_dataset, trained_embedder, tmp_path):
    """--distill: the student starts as the teacher (its iteration-0 validation is the teacher's)
    and, trained on the teacher's 8-view mean logits alone (weight 1), its single view moves
    toward them on validation pairs it never trained on."""
    import torch.nn.functional as F

    from model.nets.views import view_index, view_mean_logits
    from model.train.data import grid_pairs

    teacher_path, teacher_run = trained_embedder
    teacher, tcfg, _ = load_pair_network(teacher_path, "embedder")
    cur, goal, _, _, _ = grid_pairs(load_split(smooth_dataset, "val"), emb_train.neighbour_offsets())
    x_cur, x_goal = tcfg.prepare(cur), tcfg.prepare(goal)
    with torch.no_grad():
        target = F.log_softmax(view_mean_logits(teacher, x_cur, x_goal, view_index(8)), 1)

    def gap(net):   # KL(teacher's 8 views || one view of net) on the validation pairs
        with torch.no_grad():
            return float(F.kl_div(F.log_softmax(net(x_cur, x_goal)[1], 1), target, log_target=True,
                                  reduction="batchmean"))

    path, _ = _embedder(smooth_dataset, tmp_path, iters=60, distill=str(teacher_path), distill_weight=1.0)
    student, scfg, meta = load_pair_network(path, "embedder")
    log = [json.loads(x) for x in (tmp_path / "emb" / "log.jsonl").read_text().splitlines()]
    teacher_best = max(json.loads(x)["val_acc"] for x in (teacher_run / "log.jsonl").read_text().splitlines())
    assert log[0]["iter"] == 0 and log[0]["val_acc"] == pytest.approx(teacher_best)   # it starts as the teacher
    assert scfg.norm_mean == tcfg.norm_mean and meta["train_args"]["distill"] == str(teacher_path)
    assert gap(student) < 0.8 * gap(teacher), (gap(student), gap(teacher))
    with pytest.raises(ValueError, match="--far"):
        _embedder(smooth_dataset, tmp_path, iters=1, distill=str(teacher_path), far=0.3)
    with pytest.raises(ValueError, match="--distill-weight"):
        _embedder(smooth_dataset, tmp_path, iters=1, distill=str(teacher_path), distill_weight=1.5)


def test_the_far_class_is_learnt_and_the_agent_and_local_read_the_directions(smooth_dataset, tmp_path):
    """--far: a 9th class "not a neighbour" for pairs 2+ strides apart. It keeps its label under
    flips, a short run learns it, and the agent (core reads 9 logits, residual adds 8) and the
    Local agent (8 direction logits) are built from it and play."""
    from model.agents.local import LocalAgent
    from model.train.data import grid_pairs

    g = smooth_dataset.grid
    far = emb_train.far_offsets(g.rows, g.cols)
    assert len(far) == 72 and all(max(abs(a), abs(b)) >= 2 for a, b in far)
    offsets = emb_train.neighbour_offsets() + far
    classes = torch.tensor(list(range(8)) + [8] * len(far))
    s = PairSampler(load_split(smooth_dataset, "train"), offsets, classes=classes)
    _, _, label, _, _ = s.sample(512, torch.Generator().manual_seed(0))
    assert label.max() == 8 and abs(float((label == 8).float().mean()) - 72 / 80) < 0.05
    with pytest.raises(ValueError, match="into one class"):
        PairSampler(load_split(smooth_dataset, "train"), offsets, classes=torch.arange(80) % 9)

    path, _ = _embedder(smooth_dataset, tmp_path, iters=150, far=0.33)
    net, cfg, meta = load_pair_network(path, "embedder")
    assert cfg.net.far and cfg.net.n_out == 9 and meta["train_args"]["far"] == 0.33
    cur, goal, lab, _, _ = grid_pairs(load_split(smooth_dataset, "val"), offsets)
    v = emb_train.far_accuracy_on(net, cfg, (cur, goal, classes[lab], None, None))
    assert v["val_far"] > 0.6 and v["val_acc8"] > 0.3, v
    with pytest.raises(ValueError, match="--far"):
        _embedder(smooth_dataset, tmp_path, iters=1, far=1.0)

    best = reinforce.train(_agent_args(smooth_dataset, path, tmp_path, "far-agent", iters=4, val_every=2), progress=False)
    agent = AirLocAgent.from_checkpoint(best)
    assert agent.cfg.embedder.far and agent.policy.rnn.input_size == 256 + 9
    gm = smooth_dataset.games("val")[0]
    for a in (agent, LocalAgent.from_checkpoint(path)):
        traj = play(a, context_for(smooth_dataset, gm), gm)
        assert traj.outcome in ("success", "out_of_moves")


def test_resume_equals_uninterrupted_run(smooth_dataset, tmp_path):
    full = emb_train.EmbedderArgs(str(smooth_dataset.path), iters=6, batch=16, val_every=3, save_every=3,
                                  threads=1, run=str(tmp_path / "full"))
    emb_train.train(full, progress=False)
    half = emb_train.EmbedderArgs(**{**full.__dict__, "iters": 3, "run": str(tmp_path / "half")})
    emb_train.train(half, progress=False)
    with pytest.raises(FileExistsError, match="--resume"):
        emb_train.train(half, progress=False)
    emb_train.train(emb_train.EmbedderArgs(**{**half.__dict__, "iters": 6}), resume=True, progress=False)
    a = checkpoint.load(tmp_path / "full" / "final.pt")["state_dict"]
    b = checkpoint.load(tmp_path / "half" / "final.pt")["state_dict"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    with pytest.raises(ValueError, match="other settings"):
        emb_train.train(emb_train.EmbedderArgs(**{**half.__dict__, "lr": 0.5}), resume=True, progress=False)


def _agent_args(ds, emb, tmp_path, name, **kw):
    base = dict(iters=40, batch=32, lr=1e-3, lr_drop=1.0, val_every=20, save_every=20, threads=1, val_flips=1,
                run=str(tmp_path / name), cache_dir=str(tmp_path / "cache"))
    return reinforce.ReinforceArgs(str(ds.path), str(emb), **{**base, **kw})


@pytest.mark.parametrize("kw", [{}, {"baseline": "value"}], ids=["returns", "value-baseline"])
def test_agent_resume_equals_uninterrupted_and_round_trips(smooth_dataset, tmp_path, kw):
    """(With the value baseline the critic and its optimiser are part of the resumable state.)"""
    emb = _untrained_embedder(smooth_dataset, tmp_path / "emb.pt")
    full = _agent_args(smooth_dataset, emb, tmp_path, "full", iters=10, val_every=5, save_every=5, **kw)
    reinforce.train(full, progress=False)
    half = _agent_args(smooth_dataset, emb, tmp_path, "half", iters=5, val_every=5, save_every=5, **kw)
    reinforce.train(half, progress=False)
    reinforce.train(_agent_args(smooth_dataset, emb, tmp_path, "half", iters=10, val_every=5, save_every=5, **kw),
                    resume=True, progress=False)
    a = checkpoint.load(tmp_path / "full" / "final.pt")
    b = checkpoint.load(tmp_path / "half" / "final.pt")
    assert all(torch.equal(a["state_dict"][k], b["state_dict"][k]) for k in a["state_dict"])
    logs = [(tmp_path / n / "log.jsonl").read_text() for n in ("full", "half")]
    strip = lambda s: [{k: v for k, v in json.loads(x).items() if k != "wall_s"} for x in s.splitlines()]  # noqa: E731
    assert strip(logs[0]) == strip(logs[1])

    # round trip: the saved agent, loaded with nothing else, gives the trained policy's outputs
    cfg: AgentConfig = a["config"]
    assert isinstance(cfg, AgentConfig) and cfg.freeze_embedder and a["meta"]["dataset_hash"] == smooth_dataset.hash
    agent = AirLocAgent.from_checkpoint(tmp_path / "full" / "final.pt")
    pol = AirLocPolicy(cfg)
    pol.load_state_dict(a["state_dict"])
    x = torch.rand(2, 3, 48, 48)
    with torch.no_grad():
        ref, _, _ = pol.eval().step(x, x.flip(0), torch.tensor([[1, 1], [0, 4]]))
        got, _, _ = agent.policy.step(x, x.flip(0), torch.tensor([[1, 1], [0, 4]]))
    assert torch.equal(ref, got)


def test_validation_on_cache_equals_playing_the_games(smooth_dataset, tmp_path):
    """The success logged while training is what the agent scores when it plays the val games."""
    emb = _untrained_embedder(smooth_dataset, tmp_path / "emb.pt")
    best = reinforce.train(_agent_args(smooth_dataset, emb, tmp_path, "a", iters=20, val_flips=4), progress=False)
    meta = checkpoint.load(best)["meta"]
    assert 0 <= meta["val_success_flips"] <= 1
    agent = AirLocAgent.from_checkpoint(best)
    games = smooth_dataset.games("val")
    wins = [play(agent, context_for(smooth_dataset, gm), gm).outcome == "success" for gm in games]
    assert abs(np.mean(wins) - meta["val_success"]) < 1e-9


def _success_on_train_games(ds, ck_path, n=512):
    """Deterministic success of a saved agent on n random (unflipped) games of the train split."""
    ck = checkpoint.load(ck_path)
    pol = AirLocPolicy(ck["config"])
    pol.load_state_dict(ck["state_dict"])
    data = load_split(ds, "train")
    bank = patch_bank(data.areas, data.grid, ck["config"].off_area_fill)
    env = BatchedEnv(bank, data.grid, 10)
    area, start, goal, _ = reinforce.GameSampler(data.grid, len(data.areas)).sample(n, torch.Generator().manual_seed(5))
    emb = CachedEmbedder(build_cache(pol.eval(), bank, None, 1, progress=False))
    return reinforce.evaluate(pol, env, emb, (area, start, goal))["val_success"]


def test_short_agent_training_improves(smooth_dataset, trained_embedder, tmp_path):
    emb, _ = trained_embedder
    kw = dict(batch=64, lr=3e-3, val_every=150, residual=False)
    reinforce.train(_agent_args(smooth_dataset, emb, tmp_path, "start", iters=0, **kw), progress=False)
    reinforce.train(_agent_args(smooth_dataset, emb, tmp_path, "learn", iters=150, **kw), progress=False)
    before = _success_on_train_games(smooth_dataset, tmp_path / "start" / "final.pt")
    after = _success_on_train_games(smooth_dataset, tmp_path / "learn" / "final.pt")
    # with no residual, the untrained head moves blindly; 150 iterations teach it to follow the embedder
    assert after > before + 0.2, (before, after)


@pytest.mark.parametrize("variant", [dict(use_lstm=False, use_position=False, reward="per_step"),
                                     dict(freeze_embedder=False, reward="complex", norm_group="current"),
                                     dict(seg="gt", use_rgb=False),
                                     dict(baseline="value", entropy=0.01)])
def test_agent_variants_train_and_play(smooth_dataset, tmp_path, variant):
    seg = variant.get("seg", "none")
    emb = _untrained_embedder(smooth_dataset, tmp_path / "emb.pt", "gt" if seg != "none" else "none")
    best = reinforce.train(_agent_args(smooth_dataset, emb, tmp_path, "v", iters=4, val_every=2, **variant),
                           progress=False)
    agent = AirLocAgent.from_checkpoint(best)
    for k, v in variant.items():
        if k not in ("reward", "norm_group", "baseline", "entropy"):     # (training settings, not the agent's)
            assert getattr(agent.cfg, k) == v
    gm = smooth_dataset.games("val")[0]
    traj = play(agent, context_for(smooth_dataset, gm), gm)
    assert traj.outcome in ("success", "out_of_moves")


def test_a_learnt_residual_weight_trains_saves_and_plays(smooth_dataset, tmp_path):
    """--residual-weight learnt: move logits = head + w * l, with w learnt from 1 by the policy's
    optimiser; the checkpoint keeps w, and the player (its traced fast step too) uses it."""
    emb = _untrained_embedder(smooth_dataset, tmp_path / "emb.pt")
    best = reinforce.train(_agent_args(smooth_dataset, emb, tmp_path, "w", iters=6, val_every=3,
                                       residual_weight="learnt", lr=1e-2), progress=False)
    ck = checkpoint.load(best)
    assert ck["config"].residual_weight == "learnt"
    w = ck["state_dict"]["residual_w"]
    assert w.shape == () and float(w) != 1.0
    logged = [json.loads(x) for x in (tmp_path / "w" / "log.jsonl").read_text().splitlines()][1:]
    assert logged and logged[-1]["residual_w"] == round(float(checkpoint.load(tmp_path / "w" / "final.pt")["state_dict"]["residual_w"]), 4)
    pol = AirLocPolicy(ck["config"])
    pol.load_state_dict(ck["state_dict"])
    x = torch.rand(2, 3, 48, 48)
    with torch.no_grad():
        logits, _, extra = pol.eval().step(x, x.flip(0), torch.tensor([[1, 1], [0, 4]]))
    assert torch.allclose(logits, extra["head"] + w * extra["embedder_logits"][:, :8], atol=1e-6)
    agent = AirLocAgent.from_checkpoint(best)
    gm = smooth_dataset.games("val")[0]
    ctx = context_for(smooth_dataset, gm)
    agent.reset(ctx, np.random.default_rng(0))
    obs = Observation(ctx.area[:, :48, :48], ctx.area[:, 52:100, 52:100], (0, 0))
    with torch.no_grad():
        ref = torch.softmax(pol.step(torch.tensor(obs.patch)[None], torch.tensor(obs.goal)[None],
                                     torch.tensor([[0, 0]]))[0][0].double(), -1).numpy()
    assert np.allclose(agent.probs(obs), ref, atol=1e-5)
    assert play(agent, ctx, gm).outcome in ("success", "out_of_moves")
    # the default keeps no such weight: the committed checkpoints load as they were
    assert "residual_w" not in AirLocPolicy(AgentConfig()).state_dict()


def test_seg_unet_agent(smooth_dataset, tmp_path):
    u = unet_train.train(unet_train.UNetArgs(str(smooth_dataset.path), iters=30, batch=16, val_every=10,
                                             threads=1, run=str(tmp_path / "u")), progress=False)
    ck = checkpoint.load(u)
    assert ck["kind"] == "unet" and ck["meta"]["val_iou"] > 0
    emb = _untrained_embedder(smooth_dataset, tmp_path / "emb.pt", "gt")
    best = reinforce.train(_agent_args(smooth_dataset, emb, tmp_path, "s", iters=4, val_every=2, seg="unet",
                                       unet=str(u)), progress=False)
    agent = AirLocAgent.from_checkpoint(best)
    assert agent.cfg.seg == "unet" and not agent.needs_masks
    gm = smooth_dataset.games("val")[0]
    assert play(agent, context_for(smooth_dataset, gm), gm).outcome in ("success", "out_of_moves")
    with pytest.raises(ValueError, match="needs --unet"):
        reinforce.train(_agent_args(smooth_dataset, emb, tmp_path, "s2", seg="unet"), progress=False)


def test_global_classifier_and_agent(smooth_dataset, trained_embedder, tmp_path):
    emb, _ = trained_embedder
    best = global_offsets.train(global_offsets.GlobalArgs(str(smooth_dataset.path), iters=30, batch=64,
                                                          val_every=15, threads=1, init_embedder=str(emb),
                                                          run=str(tmp_path / "g")), progress=False)
    meta = checkpoint.load(best)["meta"]
    agent = GlobalAgent.from_checkpoint(best)
    assert agent.kind == "jump" and len(agent.offsets) == 80
    games = smooth_dataset.games("val")
    trajs = [play(agent, context_for(smooth_dataset, gm), gm) for gm in games]
    assert all(len(t.steps) == 1 and smooth_dataset.grid.inside(t.steps[0].to_cell) for t in trajs)
    assert abs(np.mean([t.outcome == "success" for t in trajs]) - meta["val_acc"]) < 1e-9
    with pytest.raises(NotImplementedError, match="jump agent"):
        agent.probs(None)


def test_global_on_another_grid_keeps_the_warm_starts_normalisation(smooth_dataset, trained_embedder,
                                                                     tmp_path):
    """A Global classifier for a 3x3 import of the same images, warm-started from the 5x5
    embedder (as docs/results/grids.md trains the 7x7 and 9x9 ones): the 3x3 split's own pixel
    statistics differ, and the run keeps the embedder's, which its first layer was trained on."""
    from model.data import importers
    from model.data.dataset import PreparedDataset
    from model.data.prepare import ImportOptions, build_dataset

    root = smooth_dataset.path.parent
    sources, info = importers.folder(root / "imgs", root / "masks")
    build_dataset(tmp_path / "s3", "s3", sources, info,
                  ImportOptions(world=300.0, area_px=152, grid_rows=3, grid_cols=3, fractions=(0.5, 0.25, 0.25)),
                  progress=False)
    ds3 = PreparedDataset.open(tmp_path / "s3")
    emb, _ = trained_embedder
    _, ecfg, _ = load_pair_network(emb)
    assert channel_stats(load_split(ds3, "train").areas)[0] != ecfg.norm_mean
    best = global_offsets.train(global_offsets.GlobalArgs(str(ds3.path), iters=4, batch=16, val_every=2,
                                                          threads=1, init_embedder=str(emb),
                                                          run=str(tmp_path / "g3")), progress=False)
    agent = GlobalAgent.from_checkpoint(best)
    assert (agent.cfg.norm_mean, agent.cfg.norm_std) == (ecfg.norm_mean, ecfg.norm_std)
    assert len(agent.offsets) == 24 and (agent.cfg.grid_rows, agent.cfg.grid_cols) == (3, 3)
    gm = ds3.games("val")[0]
    assert play(agent, context_for(ds3, gm), gm).outcome in ("success", "out_of_moves")
    seg_emb = _untrained_embedder(smooth_dataset, tmp_path / "seg.pt", "gt")
    with pytest.raises(ValueError, match="4 input channels"):
        global_offsets.train(global_offsets.GlobalArgs(str(ds3.path), iters=2, batch=16, threads=1,
                                                       init_embedder=str(seg_emb), run=str(tmp_path / "g4")),
                             progress=False)


def test_cli_trains_and_reports(smooth_dataset, tmp_path, capsys):
    from app.cli import main

    ds = str(smooth_dataset.path)
    out = tmp_path / "ck" / "emb.pt"
    assert main(["train", "embedder", ds, "--iters", "3", "--batch", "8", "--val-every", "3", "--quiet",
                 "--out", str(out)]) == 0
    assert checkpoint.load(out)["meta"]["command"].startswith("airloc")
    assert main(["train", "agent", ds, "--embedder", str(out), "--iters", "3", "--batch", "8",
                 "--val-every", "3", "--quiet", "--no-lstm", "--name", "nolstm"]) == 0
    assert "best checkpoint" in capsys.readouterr().out
    # a second start of the same run is refused with a clear message; a bad embedder path too
    assert main(["train", "agent", ds, "--embedder", str(out), "--iters", "3", "--quiet", "--name", "nolstm"]) == 2
    assert "--resume" in capsys.readouterr().err
    assert main(["train", "agent", ds, "--embedder", str(tmp_path / "nope.pt"), "--quiet"]) == 2
    assert "no such checkpoint" in capsys.readouterr().err


def test_the_value_baseline_learns_the_returns_and_leaves_the_policy_gradient_its_own():
    """The critic's squared error falls on returns it can predict (here: from the move's index),
    and its gradient never reaches the LSTM state it reads (detached)."""
    torch.manual_seed(0)
    critic = reinforce.ValueBaseline(hidden=4, max_moves=10)
    opt = torch.optim.Adam(critic.parameters(), lr=0.1)
    h = torch.randn(16, 10, 4, requires_grad=True)
    G = -(10 - torch.arange(10.0)).expand(16, -1)          # -1 per move left
    first = None
    for _ in range(600):
        loss = ((critic(h) - G) ** 2).mean()
        first = loss.item() if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.05 * first and h.grad is None


def test_symmetric_logits_train_save_and_play(smooth_dataset, tmp_path):
    """--symmetric-logits: the cache holds the 8-view mean of the logits, the checkpoint records
    the option, and the player reads the same logits as the policy's own step."""
    emb = _untrained_embedder(smooth_dataset, tmp_path / "emb.pt")
    best = reinforce.train(_agent_args(smooth_dataset, emb, tmp_path, "sym", iters=6, val_every=3,
                                       symmetric_logits=True), progress=False)
    ck = checkpoint.load(best)
    assert ck["config"].symmetric_logits and ck["meta"]["train_args"]["symmetric_logits"]
    agent = AirLocAgent.from_checkpoint(best)
    gm = smooth_dataset.games("val")[0]
    traj = play(agent, context_for(smooth_dataset, gm), gm)
    assert traj.outcome in ("success", "out_of_moves")
