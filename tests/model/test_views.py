"""Direction logits averaged over a pair's 8 symmetric views (model/nets/views.py): the tables by
hand, the average is equivariant as it must be, the policy and Local read the same values."""

import numpy as np
import pytest
import torch

from model.agents.base import Observation
from model.agents.local import LocalAgent
from model.env import symmetry
from model.nets.embedder import EmbedderConfig
from model.nets.policy import AgentConfig, AirLocPolicy
from model.nets.views import mean_over_views, stack_views, view_index
from model.rules import ACTIONS


def test_view_index_by_hand():
    t = view_index(8)
    assert t[0].tolist() == list(range(8))                  # the pair itself
    up, right = ACTIONS.index((-1, 0)), ACTIONS.index((0, 1))
    assert t[1, right] == ACTIONS.index((0, -1))            # mirrored left-right: right shows as left
    assert t[2, up] == ACTIONS.index((1, 0))                # mirrored top-bottom: up shows as down
    assert t[4, up] == ACTIONS.index((0, -1))               # transposed: up shows as left
    assert all(sorted(row.tolist()) == list(range(8)) for row in t)
    assert view_index(9)[:, 8].tolist() == [8] * 8          # "not a neighbour" does not turn


def test_mean_over_views_reads_each_view_back():
    # view s says "class action_to_view(k, s)" for a pair whose class is k: the mean says k
    k = 3
    logits = torch.zeros(8, 8)
    for s in range(8):
        logits[s, symmetry.action_to_view(k, s)] = 1.0
    got = mean_over_views(logits, view_index(8))
    assert got.shape == (1, 8) and got[0].argmax() == k and torch.allclose(got[0, k], torch.tensor(1.0))
    x = torch.arange(2 * 3 * 4 * 4, dtype=torch.float32).view(2, 3, 4, 4)
    v = stack_views(x)
    assert v.shape == (16, 3, 4, 4) and torch.equal(v[:2], x) and torch.equal(v[2 * 5:2 * 6], symmetry.transform(x, 5))


def _policy(symmetric=True, seg="none"):
    torch.manual_seed(3)
    cfg = AgentConfig(embedder=EmbedderConfig(in_channels=4 if seg == "gt" else 3), seg=seg,
                      symmetric_logits=symmetric, lstm_step="cell")
    pol = AirLocPolicy(cfg).eval()
    with torch.no_grad():
        for p in pol.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return pol


def test_symmetric_logits_turn_with_the_pair():
    """Turning both patches by s turns the averaged direction logits by s exactly (to rounding),
    which no single view of an embedder does."""
    pol, plain = _policy(), _policy(symmetric=False)
    cur, goal = torch.rand(4, 3, 48, 48), torch.rand(4, 3, 48, 48)
    with torch.no_grad():
        e, l = pol.embed(cur, goal)
        e0, l0 = plain.embed(cur, goal)
        assert torch.allclose(e, e0, atol=1e-5)                # the hidden vector is the pair's own
        assert not torch.allclose(l, l0, atol=1e-3)
        for s in range(1, 8):
            es, ls = pol.embed(symmetry.transform(cur, s), symmetry.transform(goal, s))
            assert torch.allclose(ls[:, view_index(8)[s]], l, atol=1e-5), s
            _, ps = plain.embed(symmetry.transform(cur, s), symmetry.transform(goal, s))
            assert not torch.allclose(ps[:, view_index(8)[s]], l0, atol=1e-3)


@pytest.mark.parametrize("seg", ["none", "gt"])
def test_local_reads_the_policys_symmetric_logits(seg):
    pol = _policy(seg=seg)
    agent = LocalAgent(pol.patch_emb, "sym", norm_mean=pol.cfg.norm_mean, norm_std=pol.cfg.norm_std, symmetric=True)
    rng = np.random.default_rng(0)
    cur, goal = rng.random((2, 3, 48, 48), dtype=np.float32)
    masks = (rng.random((2, 1, 48, 48)) > 0.5).astype(np.float32) if seg == "gt" else (None, None)
    obs = Observation(cur, goal, (1, 1), patch_mask=masks[0], goal_mask=masks[1])
    t = lambda a: torch.from_numpy(a)[None] if a is not None else None  # noqa: E731
    with torch.no_grad():
        _, l = pol.embed(t(cur), t(goal), t(masks[0]), t(masks[1]))
    assert torch.allclose(agent.logits(obs), l[0, :8], atol=1e-5)
    plain = LocalAgent(pol.patch_emb, "plain", norm_mean=pol.cfg.norm_mean, norm_std=pol.cfg.norm_std)
    assert not torch.allclose(plain.logits(obs), l[0, :8], atol=1e-3)


def test_symmetric_local_is_a_kind(tmp_path):
    from model import checkpoint
    from model.agents.baselines import Privileged
    from model.agents.registry import build
    from model.nets.embedder import EmbedderModelConfig, PairEmbedder

    path = checkpoint.save(tmp_path / "embedder-x.pt", "embedder", EmbedderModelConfig(), PairEmbedder().state_dict())
    a = build(f"symmetric-local:{path}")
    assert a.name == "symmetric-local-x" and a.views is not None
    b = build(f"privileged-symmetric-local:{path}")
    assert isinstance(b, Privileged) and b.name == "privileged-symmetric-local-x"
    assert build(f"local:{path}").views is None


def test_inspect_embedder_accuracy_one_view_is_the_training_validation(tiny_dataset, tmp_path, capsys):
    """`airloc inspect embedder`: with 1 view, the accuracy the embedder's training validates
    with (model/train/embedder.py: accuracy_on over grid_pairs); 8 views, a table row too."""
    from app.cli import main
    from model import checkpoint
    from model.eval.inspect import embedder_accuracy
    from model.nets.embedder import EmbedderModelConfig, PairEmbedder, load_pair_network
    from model.train.data import grid_pairs, load_split
    from model.train.embedder import accuracy_on, neighbour_offsets

    torch.manual_seed(0)
    net = PairEmbedder()
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.05 * torch.randn_like(p))
    path = checkpoint.save(tmp_path / "embedder.pt", "embedder", EmbedderModelConfig(), net.state_dict())
    rows = embedder_accuracy(path, tiny_dataset, ["test"], [1, 8])
    n, cfg, _ = load_pair_network(path)
    want = accuracy_on(n, cfg, grid_pairs(load_split(tiny_dataset, "test"), neighbour_offsets()))["val_acc"]
    assert [r.views for r in rows] == [1, 8] and rows[0].accuracy == pytest.approx(want)
    assert rows[0].pairs == rows[1].pairs > 0 and 0.0 <= rows[1].accuracy <= 1.0
    assert main(["inspect", "embedder", str(tiny_dataset.path), "--embedders", str(path), "--splits", "test",
                 "--views", "1", "8"]) == 0
    out = capsys.readouterr().out
    assert "| 1 view | 8 views |" in out and f"| test | {rows[0].pairs} | {rows[0].accuracy:.3f} | {rows[1].accuracy:.3f} |" in out
    with pytest.raises(ValueError, match="views"):
        embedder_accuracy(path, tiny_dataset, ["test"], [3])


def test_checkpoint_symmetric_makes_a_play_time_variant(tmp_path, capsys):
    from app.cli import main
    from model import checkpoint
    from model.agents.registry import build
    from model.nets.embedder import EmbedderModelConfig, PairEmbedder

    src = checkpoint.save(tmp_path / "airloc-x.pt", "agent", AgentConfig(lstm_step="cell"), _policy(False).state_dict(),
                          {"name": "airloc-x"})
    out = tmp_path / "sym.pt"
    assert main(["checkpoint", "symmetric", str(src), "--out", str(out)]) == 0
    a, b = checkpoint.load(src), checkpoint.load(out)
    assert b["config"].symmetric_logits and not a["config"].symmetric_logits
    assert all(torch.equal(a["state_dict"][k], b["state_dict"][k]) for k in a["state_dict"])
    assert b["meta"]["symmetric_play"]["from"] == str(src) and build(f"airloc:{out}").name == "airloc-x-symplay"
    emb = checkpoint.save(tmp_path / "embedder.pt", "embedder", EmbedderModelConfig(), PairEmbedder().state_dict())
    for args, says in [([str(src), "--out", str(out)], "exists (--overwrite replaces it)"),
                       ([str(out), "--out", str(tmp_path / "again.pt")], "already plays with symmetric logits"),
                       ([str(emb), "--out", str(tmp_path / "e.pt")], "of kind 'embedder', not an agent")]:
        capsys.readouterr()
        assert main(["checkpoint", "symmetric", *args]) != 0
        assert says in capsys.readouterr().err
    assert not (tmp_path / "again.pt").exists() and not (tmp_path / "e.pt").exists()
