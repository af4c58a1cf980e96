"""Networks: shapes for 3/4 channels and other patch sizes, the position encoding's values, the
policy's LSTM step written out against nn.LSTM's, its two-part embedding against the whole one, the
pair network's input preparation."""

import math

import pytest
import torch

from model.nets.embedder import EmbedderConfig, EmbedderModelConfig, PairEmbedder, relative_offsets
from model.nets.policy import AgentConfig, AirLocPolicy
from model.nets.position import PositionConfig, encode
from model.nets.unet import UNet, UNetConfig


@pytest.mark.parametrize("channels,patch", [(3, 48), (4, 48), (3, 32), (4, 64), (3, 16)])
def test_embedder_shapes(channels, patch):
    net = PairEmbedder(EmbedderConfig(in_channels=channels, patch=patch))
    x = torch.rand(5, channels, patch, patch)
    s1c, s1g = net.stage1(x, x)
    assert s1c.shape == (5, 3 * channels, patch // 4, patch // 4)
    h, logits = net(x, torch.rand_like(x))
    assert h.shape == (5, 256) and logits.shape == (5, 8)
    assert net.fc_int.in_features == 2 * 18 * channels * (patch // 16) ** 2


def test_embedder_rejects_tiny_patches():
    with pytest.raises(ValueError, match="too small"):
        PairEmbedder(EmbedderConfig(patch=8))


def test_original_key_names_are_kept():
    keys = set(PairEmbedder().state_dict())
    assert {"start_double_conv1.block1.conv.weight", "goal_double_conv2.block2.conv.bias",
            "fc_int.weight", "fc_out.bias"} <= keys
    pol = set(AirLocPolicy().state_dict())
    assert {"patch_emb.fc_int.weight", "rnn.weight_ih_l0", "rnn.weight_hh_l0", "fc.weight"} <= pol


@pytest.mark.parametrize("seg", ["none", "gt"])
def test_policy_step_shapes(seg):
    ch = 4 if seg == "gt" else 3
    cfg = AgentConfig(embedder=EmbedderConfig(in_channels=ch), seg=seg)
    pol = AirLocPolicy(cfg)
    cur, goal = torch.rand(3, 3, 48, 48), torch.rand(3, 3, 48, 48)
    m = torch.ones(3, 1, 48, 48) if seg == "gt" else None
    logits, state, extra = pol.step(cur, goal, torch.tensor([[0, 0], [2, 3], [-1, 5]]), None, m, m)
    assert logits.shape == (3, 8) and extra["embedder_logits"].shape == (3, 8)
    assert state[0].shape == (1, 3, 256)


def test_unet_shapes():
    net = UNet(UNetConfig())
    out = net(torch.rand(2, 3, 48, 48))
    assert out.shape == (2, 2, 48, 48)
    m = net.eval().predict_mask(torch.rand(2, 3, 48, 48))
    assert m.shape == (2, 1, 48, 48) and set(m.unique().tolist()) <= {0.0, 1.0}


def test_position_encoding_values_by_hand():
    cfg = PositionConfig(dim=8, rate=0.01)      # 4 dims per axis: k = 0, 1 with w_k = exp(-0.02 k)
    pe = encode(torch.tensor([[2, 3]]), cfg)[0]
    w = [1.0, math.exp(-0.02)]
    want = [math.sin(2 * w[0]), math.cos(2 * w[0]), math.sin(2 * w[1]), math.cos(2 * w[1]),
            math.sin(3 * w[0]), math.cos(3 * w[0]), math.sin(3 * w[1]), math.cos(3 * w[1])]
    assert torch.allclose(pe, torch.tensor(want), atol=1e-6)
    # the product's default computes off-grid codes directly: row -1 is sin(-w), cos(-w)
    neg = encode(torch.tensor([[-1, 0]]), cfg)[0]
    assert torch.allclose(neg[:2], torch.tensor([math.sin(-1.0), math.cos(-1.0)]), atol=1e-6)


def test_position_encoding_original_table_mode():
    cfg = PositionConfig(dim=8, index="pixel_over_patch", table_rows=29, stride=52, patch=48)
    code = lambda p: encode(torch.tensor([[p, 0]]), cfg)[0, :4]  # noqa: E731
    # index = trunc(52 p / 48): 0..11 map to themselves (5 -> 5, 6 -> 6), 12 -> 13
    assert torch.allclose(code(12), torch.tensor([math.sin(13), math.cos(13), math.sin(13 * math.exp(-0.02)),
                                                  math.cos(13 * math.exp(-0.02))]), atol=1e-6)
    assert torch.allclose(code(5), encode(torch.tensor([[5, 0]]), PositionConfig(dim=8))[0, :4])
    # negatives wrap around the 29-row table: -1 -> row 28 (trunc(-52/48) = -1), -2 -> row 27
    assert torch.allclose(code(-1), torch.tensor([math.sin(28), math.cos(28), math.sin(28 * math.exp(-0.02)),
                                                  math.cos(28 * math.exp(-0.02))]), atol=1e-6)
    assert torch.allclose(code(-2), encode(torch.tensor([[27, 0]]), PositionConfig(dim=8))[0, :4], atol=1e-6)
    with pytest.raises(ValueError, match="outside the 29-row table"):
        encode(torch.tensor([[40, 0]]), cfg)


@pytest.mark.parametrize("use_lstm,residual,use_position", [(True, True, True), (False, True, True),
                                                             (True, False, False)])
def test_cell_lstm_equals_the_fused_reference_over_a_game(use_lstm, residual, use_position):
    """One core, one LSTM: its step written out ("cell", what training and trained agents run)
    gives the nn.LSTM module's ("fused", the reference) outputs, states and gradients over a game."""
    torch.manual_seed(0)
    kw = dict(use_lstm=use_lstm, residual=residual, use_position=use_position)
    fused, cell = AirLocPolicy(AgentConfig(lstm_step="fused", **kw)), AirLocPolicy(AgentConfig(lstm_step="cell", **kw))
    cell.load_state_dict(fused.state_dict())
    B, T = 4, 5
    e, lg = torch.randn(B, T, 256), torch.randn(B, T, 8)
    pos = torch.randint(-2, 7, (B, T, 2))
    sf = sc = None
    loss_f = loss_c = 0.0
    for t in range(T):
        of, _, sf = fused.core(e[:, t], lg[:, t], pos[:, t], sf)
        oc, _, sc = cell.core(e[:, t], lg[:, t], pos[:, t], sc)
        assert torch.allclose(oc, of, atol=1e-5)
        if use_lstm:
            assert sc[0].shape == sf[0].shape == (1, B, 256)
            assert all(torch.allclose(a, b, atol=1e-5) for a, b in zip(sc, sf))
        else:
            assert sc is None and sf is None
        loss_f, loss_c = loss_f + of.logsumexp(-1).sum(), loss_c + oc.logsumexp(-1).sum()
    loss_f.backward()
    loss_c.backward()
    grads = dict(fused.named_parameters())
    for n, p in cell.named_parameters():
        if p.grad is not None:
            assert torch.allclose(p.grad, grads[n].grad, atol=1e-4), n


def test_cell_lstm_step_equals_fused_step():
    torch.manual_seed(1)
    fused = AirLocPolicy(AgentConfig())
    cell = AirLocPolicy(AgentConfig(lstm_step="cell"))
    cell.load_state_dict(fused.state_dict())
    cur, goal = torch.rand(2, 3, 48, 48), torch.rand(2, 3, 48, 48)
    sf = sc = None
    with torch.no_grad():
        for t in range(4):
            pos = torch.tensor([[t, 0], [2, -1 + t]])
            lf, sf, _ = fused.step(cur, goal, pos, sf)
            lc, sc, _ = cell.step(cur, goal, pos, sc)
            assert torch.allclose(lf, lc, atol=1e-5) and sc[0].shape == sf[0].shape == (1, 2, 256)
    with pytest.raises(ValueError, match="lstm_step"):
        AgentConfig(lstm_step="x")


@pytest.mark.parametrize("seg", ["none", "gt"])
def test_embed_goal_and_embed_current_are_embed_in_two_parts(seg):
    """The public two-part embedding (the goal's features once per game, then each move's current
    patch against them) gives `embed`'s values bit for bit; with `pairs`, every pair of a table."""
    torch.manual_seed(2)
    cfg = AgentConfig(embedder=EmbedderConfig(in_channels=4 if seg == "gt" else 3), seg=seg)
    pol = AirLocPolicy(cfg).eval()
    cur, goal = torch.rand(3, 3, 48, 48), torch.rand(3, 3, 48, 48)
    cm, gm = ((torch.rand(3, 1, 48, 48) > 0.5).float() for _ in range(2)) if seg == "gt" else (None, None)
    with torch.no_grad():
        e, l = pol.embed(cur, goal, cm, gm)
        feats = pol.embed_goal(goal, gm)
        e2, l2 = pol.embed_current(cur, feats, cm)
        assert torch.equal(e, e2) and torch.equal(l, l2)
        i, j = torch.tensor([0, 0, 2, 1]), torch.tensor([1, 2, 0, 1])
        ep, lp = pol.embed_current(cur, feats, cm, pairs=(i, j))
        ref_e, ref_l = pol.embed(cur[i], goal[j], cm[i] if cm is not None else None, gm[j] if gm is not None else None)
        assert torch.allclose(ep, ref_e, atol=1e-5) and torch.allclose(lp, ref_l, atol=1e-5)
    assert set(pol.embedding_state()) == {k for k in pol.state_dict() if k.startswith("patch_emb.")}


def test_pair_model_config_prepares_inputs():
    cfg = EmbedderModelConfig(norm_mean=(0.5, 0.5, 0.5), norm_std=(0.25, 0.25, 0.25))
    x = cfg.prepare(torch.full((1, 3, 4, 4), 0.75))
    assert torch.allclose(x, torch.ones_like(x))
    seg = EmbedderModelConfig(net=EmbedderConfig(in_channels=4), seg="gt")
    assert seg.prepare(torch.zeros(1, 3, 4, 4), torch.ones(1, 1, 4, 4)).shape == (1, 4, 4, 4)
    with pytest.raises(ValueError, match="needs ground-truth building masks"):
        seg.prepare(torch.zeros(1, 3, 4, 4))
    with pytest.raises(ValueError, match="needs 4 input channels"):
        EmbedderModelConfig(seg="gt")


def test_relative_offsets():
    offs = relative_offsets(5, 5)
    assert len(offs) == 80 and (0, 0) not in offs and offs[0] == (-4, -4) and offs[-1] == (4, 4)
    assert len(relative_offsets(7, 7)) == 168
