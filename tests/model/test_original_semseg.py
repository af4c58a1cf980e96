"""The segmentation agent, its embedder and the U-Net of the authors' release have no reference
rollouts, so the converted checkpoints are checked against a direct functional computation on
the raw state dicts, written from WEIGHTS.md alone (plain torch ops, none of model/nets), on
real Dubai patches including off-grid ones. The same functional code is first checked on the
RGB agent against the reference rollouts, so it is known to be right."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from conftest import ORIGINAL, need

pytestmark = pytest.mark.shared

MEAN = torch.tensor([0.456, 0.462, 0.475]).view(3, 1, 1)
STD = torch.tensor([0.290, 0.296, 0.315]).view(3, 1, 1)
MOVES = [(-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1)]


# -- the functional original, from WEIGHTS.md sections 2, 3, 5, 8 -----------------------------
def f_unit(sd, p, x):
    return F.max_pool2d(F.relu(F.conv2d(x, sd[f"{p}.conv.weight"], sd[f"{p}.conv.bias"], padding=1)), 2)


def f_two(sd, p, x):
    return f_unit(sd, f"{p}.block2", f_unit(sd, f"{p}.block1", x))


def f_embedder(sd, cur, goal, pre=""):
    s1, g1 = f_two(sd, f"{pre}start_double_conv1", cur), f_two(sd, f"{pre}goal_double_conv1", goal)
    s2 = f_two(sd, f"{pre}start_double_conv2", torch.cat([s1, g1], 1))
    g2 = f_two(sd, f"{pre}goal_double_conv2", torch.cat([g1, s1], 1))
    h = F.relu(F.linear(torch.cat([s2, g2], 1).flatten(1), sd[f"{pre}fc_int.weight"], sd[f"{pre}fc_int.bias"]))
    return h, F.linear(h, sd[f"{pre}fc_out.weight"], sd[f"{pre}fc_out.bias"])


def f_double_conv(sd, p, x):
    for i in (0, 3):
        x = F.conv2d(x, sd[f"{p}.{i}.weight"], padding=1)
        bn = f"{p}.{i + 1}"
        x = F.relu(F.batch_norm(x, sd[f"{bn}.running_mean"], sd[f"{bn}.running_var"], sd[f"{bn}.weight"],
                                sd[f"{bn}.bias"], training=False, eps=1e-5))
    return x


def f_unet(sd, x):
    xs = [f_double_conv(sd, "inc.double_conv", x)]
    for i in range(1, 5):
        xs.append(f_double_conv(sd, f"down{i}.maxpool_conv.1.double_conv", F.max_pool2d(xs[-1], 2)))
    x = xs[-1]
    for i in range(1, 5):
        u = F.conv_transpose2d(x, sd[f"up{i}.up.weight"], sd[f"up{i}.up.bias"], stride=2)
        x = f_double_conv(sd, f"up{i}.conv.double_conv", torch.cat([xs[4 - i], u], 1))
    return F.conv2d(x, sd["outc.conv.weight"], sd["outc.conv.bias"])


def pe_table():
    p = torch.arange(29, dtype=torch.float32)[:, None]
    k = torch.arange(64, dtype=torch.float32)[None]
    ang = p * torch.exp(-0.02 * k)
    t = torch.empty(29, 128)
    t[:, 0::2], t[:, 1::2] = torch.sin(ang), torch.cos(ang)
    return t


def f_patch(area_norm, cell):
    """Normalised area crop; off-grid boxes lie wholly outside and are zero-padded to 0.0."""
    r, c = cell
    if not (0 <= r < 5 and 0 <= c < 5):
        return torch.zeros(3, 48, 48)
    return area_norm[:, 52 * r:52 * r + 48, 52 * c:52 * c + 48]


def f_rollout(sd, unet_sd, area01, start, goal, actions):
    """The original agent's probabilities along a given path (WEIGHTS.md section 2)."""
    area = (torch.as_tensor(np.array(area01)) - MEAN) / STD
    table = pe_table()

    def inp(cell):
        x = f_patch(area, cell)[None]
        if unet_sd is not None:
            x = torch.cat([x, f_unet(unet_sd, x).argmax(1, keepdim=True).float()], 1)
        return x

    h = c = torch.zeros(1, 256)
    goal_x, pos, out = inp(goal), start, []
    for a in actions:
        e, logit = f_embedder(sd, inp(pos), goal_x, "patch_emb.")
        # index = trunc(52 * cell / 48); negative indices count from the table's end
        idx = [int(52 * v / 48) for v in pos]
        x = torch.cat([e + torch.cat([table[idx[0]], table[idx[1]]])[None], logit], 1)
        gates = (x @ sd["rnn.weight_ih_l0"].T + sd["rnn.bias_ih_l0"] + h @ sd["rnn.weight_hh_l0"].T
                 + sd["rnn.bias_hh_l0"])
        i, f, g, o = gates.chunk(4, 1)
        c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
        h = torch.sigmoid(o) * torch.tanh(c)
        out.append(torch.softmax(F.linear(h, sd["fc.weight"], sd["fc.bias"]) + logit, 1)[0].double().numpy())
        pos = (pos[0] + MOVES[a][0], pos[1] + MOVES[a][1])
    return out


# -- fixtures -----------------------------------------------------------------------------------
def raw(rel):
    return torch.load(need(ORIGINAL / rel), map_location="cpu", weights_only=True)


@pytest.fixture(scope="module")
def semseg_ckpt(tmp_path_factory):
    from app.cli import main

    need(ORIGINAL)
    out = tmp_path_factory.mktemp("semseg")
    files = {"agent": out / "s.pt", "embedder": out / "e.pt", "unet": out / "u.pt"}
    assert main(["checkpoint", "import-original", str(ORIGINAL / "agent-semseg"), "--unet",
                 str(ORIGINAL / "unet" / "final_unet"), "--out", str(files["agent"])]) == 0
    assert main(["checkpoint", "import-original", str(ORIGINAL / "embedder-semseg"),
                 "--out", str(files["embedder"])]) == 0
    assert main(["checkpoint", "import-original", str(ORIGINAL / "unet"), "--out", str(files["unet"])]) == 0
    return files


# Areas with many buildings, so that the mask channel matters.
BUILT_UP = ["tile-4-images-image-part-008_x0_y0", "tile-7-images-image-part-002_x1000_y1000",
            "tile-8-images-image-part-001_x500_y0"]
# Paths that leave the grid on both sides (negative and past the edge) and come back.
PATHS = [((0, 0), (2, 2), [7, 0, 3, 3, 5, 6, 4, 2, 1, 2]),
         ((4, 4), (1, 1), [3, 4, 7, 7, 1, 2, 0, 6, 5, 6]),
         ((2, 1), (4, 0), [2, 1, 1, 0, 3, 4, 6, 7, 2, 2])]


def test_functional_reference_is_right_on_the_rgb_rollouts(dubai_dataset):
    """The functional code reproduces the original's recorded RGB probabilities (so it can judge
    the segmentation agent)."""
    from model.data.prepare import slug

    ref = json.loads(need(ORIGINAL / "reference-trajectories.json").read_text())
    sd = raw("agent-rgb/final_model")
    for g in (ref["games"][16], ref["forced_offgrid_probes"]["results"][1]):
        a = ref["areas"][g["area_index"]]
        area = dubai_dataset.areas[dubai_dataset.index_of(
            f"{slug(a['source'])}_x{a['crop_box_xywh'][0]}_y{a['crop_box_xywh'][1]}")]
        acts = [s["action"] for s in g["steps"]]
        got = f_rollout(sd, None, area, tuple(g["start"]), tuple(g["goal"]), acts)
        want = [s["probs"] for s in g["steps"]]
        assert np.abs(np.array(got) - np.array(want)).max() < 1e-5


def test_semseg_agent_matches_the_functional_original(dubai_dataset, semseg_ckpt):
    from model.agents.airloc import AirLocAgent
    from model.agents.play import context_for, play
    from model.records import GameSpec

    agent = AirLocAgent.from_checkpoint(semseg_ckpt["agent"])
    assert agent.name == "airloc-original-semseg" and agent.cfg.seg == "unet"
    sd, usd = raw("agent-semseg/final_model"), raw("unet/final_unet")
    ds = dubai_dataset
    usd_masked = 0
    worst = 0.0
    for area_id, (start, goal, acts) in zip(BUILT_UP, PATHS):
        i = ds.index_of(area_id)
        spec = GameSpec(ds.hash, ds.area_ids[i], start, goal, 10)
        traj = play(agent, context_for(ds, spec), spec, forced_actions=acts)
        want = f_rollout(sd, usd, ds.areas[i], start, goal, acts)
        assert [s.action for s in traj.steps] == acts
        assert any(not ds.grid.inside(s.from_cell) for s in traj.steps)
        area = (torch.as_tensor(np.array(ds.areas[i])) - MEAN) / STD
        seen = torch.stack([f_patch(area, s.from_cell) for s in traj.steps])
        usd_masked += int((f_unet(usd, seen).argmax(1) == 1).any((1, 2)).sum())
        worst = max(worst, float(np.abs(np.array([s.probs for s in traj.steps]) - np.array(want)).max()))
    assert worst < 1e-5, worst
    assert usd_masked >= 5    # the U-Net marked buildings on patches the agent saw


def test_semseg_embedder_and_unet_match_the_functional_original(dubai_dataset, semseg_ckpt):
    from model import checkpoint
    from model.agents.base import Observation
    from model.agents.local import LocalAgent
    from model.nets.unet import UNet

    ds = dubai_dataset
    i = ds.index_of(BUILT_UP[0])
    area = (torch.as_tensor(np.array(ds.areas[i])) - MEAN) / STD
    cells = [(0, 0), (1, 3), (4, 4), (2, 2), (-1, 2)]
    x = torch.stack([f_patch(area, c) for c in cells])

    ck = checkpoint.load(semseg_ckpt["unet"])
    unet = UNet(ck["config"].net).eval()
    unet.load_state_dict(ck["state_dict"])
    usd = raw("unet/final_unet")
    with torch.no_grad():
        assert torch.allclose(unet(x), f_unet(usd, x), atol=1e-5)
        masks = unet.predict_mask(x)
        assert torch.equal(masks, f_unet(usd, x).argmax(1, keepdim=True).float())
        assert masks.sum() > 0

    # The embedder through the Local baseline's own loading, the 4th channel being a mask.
    local = LocalAgent.from_checkpoint(semseg_ckpt["embedder"])
    assert local.needs_masks
    esd = raw("embedder-semseg/doerch_embedder")
    mask = ds.building_mask(i)
    assert mask.sum() > 0
    for a, b in [((0, 0), (1, 1)), ((3, 2), (4, 1)), ((2, 4), (2, 3)), ((1, 1), (2, 2))]:
        m = lambda c: mask[None, 52 * c[0]:52 * c[0] + 48, 52 * c[1]:52 * c[1] + 48]  # noqa: E731
        p = lambda c: np.array(ds.areas[i][:, 52 * c[0]:52 * c[0] + 48, 52 * c[1]:52 * c[1] + 48])  # noqa: E731
        obs = Observation(patch=p(a), goal=p(b), position=a, patch_mask=m(a), goal_mask=m(b))
        cat = lambda c: torch.cat([f_patch(area, c), torch.as_tensor(m(c))], 0)[None]  # noqa: E731
        _, want = f_embedder(esd, cat(a), cat(b))
        assert torch.allclose(local.logits(obs), want[0], atol=1e-5)
