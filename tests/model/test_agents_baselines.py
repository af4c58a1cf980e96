"""Privileged masks, Privileged Random's seeding, the Local agent's argmax, and the agent registry."""

import numpy as np
import pytest
import torch

from model import checkpoint
from model.agents.base import Agent
from model.agents.baselines import Privileged, PrivilegedRandom
from model.agents.local import LocalAgent
from model.agents.play import context_for, play
from model.agents.registry import build, build_all, committed_checkpoints, offered_specs, parse_spec
from model.env.grid import GameState, Grid, privileged_mask
from model.env.patches import patch_at
from model.nets.embedder import EmbedderConfig, PairEmbedder
from model.nets.policy import AgentConfig, AirLocPolicy
from model.records import GameSpec

GRID = Grid()


class Stubborn(Agent):
    """Always wants the same move (to provoke leaving the area and revisits)."""

    name = "stubborn"

    def __init__(self, action):
        self.action = action

    def probs(self, obs):
        p = np.zeros(8)
        p[self.action] = 1.0
        return p


def fake_ctx(goal=(4, 4)):
    from model.agents.base import GameContext

    area = np.random.default_rng(0).random((3, 256, 256), dtype=np.float32)
    return GameContext(area, GRID, (0, 0), goal)


def check_privileged(traj):
    """Every move stays inside; a revisit only when every inside neighbour was visited."""
    state = GameState(GRID, traj.game.start, traj.game.goal, traj.game.max_moves)
    for s in traj.steps:
        allowed = privileged_mask(GRID, state.position, state.visited)
        assert allowed[s.action], (s, state.path)
        state.step(s.action)
        assert GRID.inside(state.position)


@pytest.mark.parametrize("action", range(8))
@pytest.mark.parametrize("deterministic", [True, False])
def test_privileged_wrapper_never_leaves_the_area_nor_revisits(action, deterministic):
    agent = Privileged(Stubborn(action))
    for i, (start, goal) in enumerate([((0, 0), (4, 4)), ((4, 4), (0, 4)), ((2, 2), (0, 0))]):
        g = GameSpec("h", "a", start, goal, 30, None, "test")
        t = play(agent, fake_ctx(goal), g, deterministic, np.random.default_rng(i))
        check_privileged(t)
        assert all(abs(sum(s.probs) - 1) < 1e-9 for s in t.steps)
        assert len({s.to_cell for s in t.steps}) >= min(len(t.steps), 8)   # it explores, not loops


def test_the_unprivileged_stubborn_agent_does_leave():
    t = play(Stubborn(0), fake_ctx(), GameSpec("h", "a", (0, 0), (4, 4), 3, None, "test"))
    assert not GRID.inside(t.steps[0].to_cell)


def test_privileged_random_is_seeded_and_truly_random():
    ctx = fake_ctx()
    g = GameSpec("h", "a", (0, 0), (4, 4), 10, None, "test")
    paths = lambda seed: [s.to_cell for s in play(PrivilegedRandom(), ctx, g, True, np.random.default_rng(seed)).steps]  # noqa: E731
    assert paths(7) == paths(7)                       # same seed, same game: same walk
    walks = {tuple(paths(s)) for s in range(30)}
    assert len(walks) > 20                            # different seeds: different walks
    t = play(PrivilegedRandom(), ctx, g, True, np.random.default_rng(1))
    check_privileged(t)
    # uniform over the allowed moves: from the corner (0, 0) the three inside moves, 1/3 each
    assert t.steps[0].probs == pytest.approx([0, 0, 1 / 3, 1 / 3, 1 / 3, 0, 0, 0])


def test_privileged_random_first_moves_are_uniform_over_seeds():
    ctx = fake_ctx()
    g = GameSpec("h", "a", (0, 0), (4, 4), 1, None, "test")
    first = [play(PrivilegedRandom(), ctx, g, True, np.random.default_rng(s)).steps[0].action for s in range(600)]
    counts = np.bincount(first, minlength=8)
    assert counts[[0, 1, 5, 6, 7]].sum() == 0
    assert all(150 < c < 250 for c in counts[[2, 3, 4]])   # about 200 each


# -- Local -----------------------------------------------------------------------------------

def test_local_agent_follows_the_embedder_argmax(tiny_dataset):
    torch.manual_seed(0)
    net = PairEmbedder(EmbedderConfig())
    mean, std = (0.4, 0.45, 0.5), (0.2, 0.25, 0.3)
    agent = LocalAgent(net, norm_mean=mean, norm_std=std)
    m = torch.tensor(mean).view(1, 3, 1, 1)
    s = torch.tensor(std).view(1, 3, 1, 1)
    ds = tiny_dataset
    moved = set()
    for g in ds.games("test", 10):
        ctx = context_for(ds, g)
        t = play(agent, ctx, g, True)
        for step in t.steps:
            cur = torch.from_numpy(patch_at(ctx.area, ds.grid, step.from_cell, agent.off_area_fill))[None]
            goal = torch.from_numpy(patch_at(ctx.area, ds.grid, g.goal, agent.off_area_fill))[None]
            with torch.no_grad():
                _, logits = net((cur - m) / s, (goal - m) / s)
            assert step.action == int(logits.argmax())
            assert step.probs == pytest.approx(torch.softmax(logits[0].double(), -1).tolist())
            moved.add(step.action)
    assert moved   # it played moves


def test_local_agent_moves_where_the_head_points():
    net = PairEmbedder(EmbedderConfig())
    with torch.no_grad():
        net.fc_out.weight.zero_()
        net.fc_out.bias.copy_(torch.tensor([0, 0, 0, 5.0, 0, 0, 0, 0]))   # always "down-right"
    t = play(LocalAgent(net), fake_ctx((4, 4)), GameSpec("h", "a", (0, 0), (4, 4), 10, None, "test"))
    assert [s.to_cell for s in t.steps] == [(1, 1), (2, 2), (3, 3), (4, 4)] and t.success
    assert t.step_ratio == 1.0


def test_local_from_checkpoint_reads_settings_and_refuses_other_kinds(tmp_path):
    net = PairEmbedder(EmbedderConfig())
    p = checkpoint.save(tmp_path / "embedder.pt", "embedder", EmbedderConfig(), net.state_dict(),
                        {"norm_mean": [0.1, 0.2, 0.3], "norm_std": [0.5, 0.5, 0.5], "off_area_fill": [0.1, 0.2, 0.3]})
    agent = LocalAgent.from_checkpoint(p)
    assert agent.off_area_fill == (0.1, 0.2, 0.3)
    assert agent.mean.flatten().tolist() == pytest.approx([0.1, 0.2, 0.3])
    a = checkpoint.save(tmp_path / "airloc.pt", "agent", AgentConfig(), AirLocPolicy().state_dict())
    with pytest.raises(checkpoint.CheckpointError, match="needs an embedder"):
        LocalAgent.from_checkpoint(a)
    with pytest.raises(ValueError, match="8-way embedder"):
        LocalAgent(PairEmbedder(EmbedderConfig(n_out=80)))


# -- registry --------------------------------------------------------------------------------

@pytest.fixture
def ckpts(tmp_path):
    torch.manual_seed(0)
    d = tmp_path / "checkpoints" / "tiny"
    emb = checkpoint.save(d / "embedder.pt", "embedder", EmbedderConfig(), PairEmbedder().state_dict())
    ag = checkpoint.save(d / "airloc-no-lstm.pt", "agent", AgentConfig(use_lstm=False),
                         AirLocPolicy(AgentConfig(use_lstm=False)).state_dict())
    named = checkpoint.save(d / "x.pt", "agent", AgentConfig(), AirLocPolicy().state_dict(),
                            {"name": "airloc-original-rgb"})
    g = checkpoint.save(d / "global.pt", "global", EmbedderConfig(n_out=80), PairEmbedder(EmbedderConfig(n_out=80)).state_dict())
    (d / "junk.pt").write_bytes(b"not a checkpoint")
    return {"embedder": emb, "agent": ag, "named": named, "global": g, "root": tmp_path / "checkpoints"}


def test_specs_parse_and_build_with_names_that_say_what_they_are(ckpts):
    e, a = ckpts["embedder"], ckpts["agent"]
    assert build("privileged-random").name == "privileged-random"
    assert build(f"local:{e}").name == "local"
    p = build(f"privileged-local:{e}")
    assert p.name == "privileged-local" and isinstance(p, Privileged) and isinstance(p.inner, LocalAgent)
    assert build(f"airloc:{a}").name == "airloc-no-lstm"
    assert build(f"privileged-airloc:{a}").name == "privileged-airloc-no-lstm"
    assert build(f"airloc:{ckpts['named']}").name == "airloc-original-rgb"     # the checkpoint's own name
    assert build(f"airloc:{a}=mine").name == "mine"
    # a bare checkpoint path: the kind follows from the checkpoint
    assert isinstance(build(str(e)), LocalAgent)
    assert build(str(ckpts["named"])).name == "airloc-original-rgb"
    assert build(f"privileged:{a}").name == "privileged-airloc-no-lstm"
    s = parse_spec(f"privileged-airloc:{a}=pa")
    assert s.privileged and s.base_kind.name == "airloc" and s.name == "pa"


@pytest.mark.parametrize("spec,msg", [
    ("wizard", "unknown kind 'wizard'"),
    ("local", "local needs a checkpoint"),
    ("privileged-random:x.pt", "takes no checkpoint"),
    ("airloc:/no/such.pt", "not found"),
    ("privileged-random=bad name", "may use letters"),
    ("", "empty agent spec"),
])
def test_bad_specs_say_what_is_wrong(spec, msg):
    with pytest.raises((ValueError, FileNotFoundError), match=msg):
        parse_spec(spec)


def test_spec_kind_must_match_the_checkpoint(ckpts):
    with pytest.raises(checkpoint.CheckpointError, match="not an agent"):
        build(f"airloc:{ckpts['embedder']}")
    with pytest.raises(ValueError, match="global does not walk"):
        parse_spec(f"privileged-global:{ckpts['global']}")


def test_duplicate_names_are_refused(ckpts):
    with pytest.raises(ValueError, match="both named 'local'"):
        build_all([f"local:{ckpts['embedder']}", f"local:{ckpts['embedder']}"])
    assert [a.name for _, a in build_all([f"local:{ckpts['embedder']}", f"local:{ckpts['embedder']}=local2"])] \
        == ["local", "local2"]


def test_committed_checkpoints_are_listed_with_their_specs(ckpts):
    entries = {e.path.name: e for e in committed_checkpoints(ckpts["root"])}
    assert "junk.pt" not in entries
    assert entries["embedder.pt"].kind == "embedder"
    assert [s.split(":")[0] for s in entries["embedder.pt"].specs] == ["local", "privileged-local"]
    assert [s.split(":")[0] for s in entries["airloc-no-lstm.pt"].specs] == ["airloc", "privileged-airloc"]
    assert [s.split(":")[0] for s in entries["global.pt"].specs] == ["global"]
    offered = offered_specs(ckpts["root"])
    assert offered[0] == "privileged-random" and len(offered) == 1 + 2 + 2 + 2 + 1
    for s in offered[1:]:
        if not s.startswith("global"):
            build(s)   # every offered spec builds


def test_local_with_a_mask_channel_reads_the_building_masks(tiny_dataset):
    torch.manual_seed(0)
    net = PairEmbedder(EmbedderConfig(in_channels=4))
    agent = LocalAgent(net)
    assert agent.needs_masks
    g = tiny_dataset.games("test", 10)[0]
    ctx = context_for(tiny_dataset, g)
    t = play(agent, ctx, g, True)
    mask = ctx.building_mask[None]
    cur = torch.cat([(torch.from_numpy(patch_at(ctx.area, GRID, g.start))[None] - 0.5) / 0.25,
                     torch.from_numpy(patch_at(mask, GRID, g.start, (0.0,)))[None]], 1)
    goal = torch.cat([(torch.from_numpy(patch_at(ctx.area, GRID, g.goal))[None] - 0.5) / 0.25,
                      torch.from_numpy(patch_at(mask, GRID, g.goal, (0.0,)))[None]], 1)
    with torch.no_grad():
        _, logits = net(cur, goal)
    assert t.steps[0].action == int(logits.argmax())
    ctx.building_mask = None
    with pytest.raises(ValueError, match="needs building masks"):
        play(agent, ctx, g, True)


def test_all_dir_expands_to_every_offered_agent(ckpts):
    from model.agents.registry import expand

    specs = expand(["privileged-random", f"all:{ckpts['root']}"])
    assert [s.split(":")[0] for s in specs] == ["privileged-random", "airloc", "privileged-airloc", "local",
                                                "privileged-local", "global", "airloc", "privileged-airloc"]
    names = [a.name for _, a in build_all([s for s in specs if not s.startswith("global")])]
    assert names == ["privileged-random", "airloc-no-lstm", "privileged-airloc-no-lstm", "local", "privileged-local",
                     "airloc-original-rgb", "privileged-airloc-original-rgb"]
    with pytest.raises(FileNotFoundError, match="no folder"):
        expand([f"all:{ckpts['root']}/nowhere"])


def test_global_refuses_a_grid_it_was_not_trained_for():
    """Its classes are its own grid's offsets (80 for 5x5): on a 7x7 game it would play, silently
    wrong (no offsets of 5 or 6, an "inside" mask of the wrong grid), so it refuses instead."""
    from model.agents.base import GameContext
    from model.agents.global_agent import GlobalAgent
    from model.paths import PROJECT_ROOT

    agent = GlobalAgent.from_checkpoint(PROJECT_ROOT / "checkpoints" / "dubai" / "global.pt")
    assert (agent.cfg.grid_rows, agent.cfg.grid_cols) == (5, 5)
    big = Grid(7, 7, 48, 4, 360)
    area = np.random.default_rng(0).random((3, 360, 360), dtype=np.float32)
    game = GameSpec("h", "a", (0, 0), (6, 6), 14)
    with pytest.raises(ValueError, match="5x5 grid .* cannot play a 7x7 grid"):
        play(agent, GameContext(area, big, (0, 0), (6, 6), 14), game)
    traj = play(agent, fake_ctx(), GameSpec("h", "a", (0, 0), (4, 4)))   # its own grid: plays
    assert len(traj.steps) == 1
