"""The Gymnasium environment and the batched environment: API, rules, rewards, flips, other
grids, rendering, and identical trajectories for identical actions."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from model.env.batched import BatchedEnv, patch_bank
from model.env.grid import ACTIONS, Grid
from model.env.gym_env import ENV_ID, AirLocEnv
from model.env.patches import flip_action, patch_at


def test_check_env(env_dataset):
    # through gym.make, so the checker also sees the spec (and the render modes)
    check_env(gym.make(ENV_ID, dataset=env_dataset, split="train").unwrapped, skip_render_check=False)
    check_env(gym.make(ENV_ID, dataset=env_dataset, with_mask=True, reward="per_step").unwrapped)


def test_gymnasium_make(env_dataset):
    env = gym.make(ENV_ID, dataset=str(env_dataset.path), split="val", max_moves=6)
    obs, info = env.reset(seed=0)
    assert set(obs) == {"patch", "goal", "position"}
    assert obs["patch"].shape == (3, 48, 48) and obs["patch"].dtype == np.float32
    assert env.action_space.n == 8
    assert info["area_index"] in env_dataset.split_indices("val")
    assert env.unwrapped.max_moves == 6
    env.close()


def test_seeded_reset_is_reproducible(env_dataset):
    env = AirLocEnv(env_dataset)
    a = [env.reset(seed=11)[1] for _ in range(1)] + [env.reset()[1] for _ in range(5)]
    b = [env.reset(seed=11)[1] for _ in range(1)] + [env.reset()[1] for _ in range(5)]
    assert [(i["area_id"], i["start"], i["goal"]) for i in a] == [(i["area_id"], i["start"], i["goal"]) for i in b]
    d = env.reset(seed=1, options={"difficulty": 3})[1]
    assert d["difficulty"] == 3


def test_fixed_game_replay(env_dataset):
    env = AirLocEnv(env_dataset, split="test")
    game = env_dataset.games("test")[2]
    obs, info = env.reset(options={"area": game.area_id, "start": game.start, "goal": game.goal})
    i = env_dataset.index_of(game.area_id)
    area = env_dataset.areas[i]
    assert info["area_id"] == game.area_id and info["start"] == game.start and info["goal"] == game.goal
    np.testing.assert_array_equal(obs["patch"], patch_at(area, env_dataset.grid, game.start))
    np.testing.assert_array_equal(obs["goal"], patch_at(area, env_dataset.grid, game.goal))
    assert tuple(obs["position"]) == game.start
    # the index works as well as the id, and bad options are refused
    assert env.reset(options={"area": i, "start": (0, 0), "goal": (1, 1)})[1]["area_id"] == game.area_id
    with pytest.raises(ValueError, match="give both start and goal"):
        env.reset(options={"start": (0, 0)})
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(options={"area": i, "start": (0, 0), "goal": (1, 1), "colour": 1})
    with pytest.raises(ValueError, match="outside the 5x5 grid"):
        env.reset(options={"area": i, "start": (0, 5), "goal": (1, 1)})


def _path_to(start, goal):
    """Greedy actions that walk from start to goal."""
    pos, acts = start, []
    while pos != goal:
        d = (int(np.sign(goal[0] - pos[0])), int(np.sign(goal[1] - pos[1])))
        acts.append(ACTIONS.index(d))
        pos = (pos[0] + d[0], pos[1] + d[1])
    return acts


@pytest.mark.parametrize("scheme,win,lose,step", [("simple", 3.0, -1.0, 0.0), ("complex", 3.0 + 3, -1.0, 0.0),
                                                 ("per_step", 3.0, -1.0, -1.0)])
def test_termination_truncation_and_rewards(env_dataset, scheme, win, lose, step):
    env = AirLocEnv(env_dataset, reward=scheme, max_moves=5)
    env.reset(options={"area": 0, "start": (0, 0), "goal": (3, 3)})     # difficulty 3
    rewards = []
    for a in _path_to((0, 0), (3, 3)):
        obs, r, term, trunc, info = env.step(a)
        rewards.append(r)
    assert term and not trunc and info["outcome"] == "success"
    assert rewards == [step, step, win]
    np.testing.assert_array_equal(obs["patch"], obs["goal"])
    # failing: T moves without reaching the goal; truncated on the T-th move, not before
    env.reset(options={"area": 0, "start": (0, 0), "goal": (3, 3)})
    out = [env.step(6) for _ in range(5)]                   # walk left, off the area
    assert [o[2] for o in out] == [False] * 5 and [o[3] for o in out] == [False] * 4 + [True]
    assert [o[1] for o in out] == [step] * 4 + [lose]
    assert tuple(out[-1][0]["position"]) == (0, -5) and not out[-1][0]["patch"].any()   # off-area is black
    assert out[-1][4]["outcome"] == "out_of_moves"
    with pytest.raises(ValueError, match="game is over"):
        env.step(0)


def test_off_area_fill_is_configurable(env_dataset):
    env = AirLocEnv(env_dataset, off_area_fill=(0.456, 0.462, 0.475))
    env.reset(options={"area": 0, "start": (0, 0), "goal": (2, 2)})
    obs = env.step(0)[0]
    want = np.broadcast_to(np.float32([0.456, 0.462, 0.475])[:, None, None], (3, 48, 48))
    np.testing.assert_array_equal(obs["patch"], want)


@pytest.mark.parametrize("flip", [1, 2, 3])
def test_flip_mirrors_cells_and_patches(env_dataset, flip):
    env = AirLocEnv(env_dataset)
    g = env_dataset.grid
    area = np.asarray(env_dataset.areas[0])
    obs, info = env.reset(options={"area": 0, "start": (1, 0), "goal": (3, 4), "flip": flip})
    assert info["flip"] == flip
    r, c = (g.rows - 1 - 1 if flip & 2 else 1), (g.cols - 1 if flip & 1 else 0)
    want = patch_at(area, g, (r, c))
    if flip & 1:
        want = want[:, :, ::-1]
    if flip & 2:
        want = want[:, ::-1, :]
    np.testing.assert_array_equal(obs["patch"], want)
    # a move in the flipped grid is the mirrored move in the original one
    obs2 = env.step(2)[0]                                          # right, in the flipped view
    r2, c2 = (r + ACTIONS[flip_action(2, flip)][0], c + ACTIONS[flip_action(2, flip)][1])
    w2 = patch_at(area, g, (r2, c2))
    w2 = w2[:, :, ::-1] if flip & 1 else w2
    w2 = w2[:, ::-1, :] if flip & 2 else w2
    np.testing.assert_array_equal(obs2["patch"], w2)
    img = env.render()
    assert img.ndim == 3 and img.shape[2] == 3 and img.dtype == np.uint8


def test_seven_by_seven_grid(env_dataset):
    g = Grid(7, 7, 32, 4)
    env = AirLocEnv(env_dataset, grid=g, max_moves=12)
    check_env(gym.make(ENV_ID, dataset=env_dataset, grid=g, max_moves=12).unwrapped)
    obs, info = env.reset(seed=3, options={"difficulty": 6})
    assert obs["patch"].shape == (3, 32, 32) and info["difficulty"] == 6
    obs, info = env.reset(options={"area": 1, "start": (6, 6), "goal": (0, 0)})
    np.testing.assert_array_equal(obs["patch"], patch_at(np.asarray(env_dataset.areas[1]), g, (6, 6)))
    top, left, _, _ = g.box((6, 6))
    assert (top, left) == (4 + 6 * 36, 4 + 6 * 36)
    for a in _path_to((6, 6), (0, 0)):
        _, r, term, trunc, _ = env.step(a)
    assert term and r == 3.0


def test_render_draws_the_trajectory(env_dataset):
    env = AirLocEnv(env_dataset)
    env.reset(options={"area": 0, "start": (2, 2), "goal": (0, 4)})
    before = env.render()
    env.step(1)
    after = env.render()
    m = env.grid.stride
    assert before.shape == ((256 + 2 * m) * 2, (256 + 2 * m) * 2, 3)
    assert (before != after).any()           # the path grew
    assert AirLocEnv(env_dataset).render() is None   # nothing to draw before reset


def test_mask_observations(env_dataset):
    env = AirLocEnv(env_dataset, with_mask=True)
    obs, _ = env.reset(options={"area": 0, "start": (0, 0), "goal": (4, 4)})
    bm = env_dataset.building_mask(0)[None]
    np.testing.assert_array_equal(obs["patch_mask"], patch_at(bm, env.grid, (0, 0), (0.0,)))
    obs = env.step(0)[0]
    assert obs["patch_mask"].shape == (1, 48, 48) and not obs["patch_mask"].any()


# ---- batched environment equals the Gymnasium one ----------------------------------------------
@pytest.mark.parametrize("scheme", ["simple", "complex", "per_step"])
@pytest.mark.parametrize("grid", [Grid(), Grid(7, 7, 32, 4)], ids=["5x5", "7x7"])
def test_batched_equals_gymnasium(env_dataset, scheme, grid):
    rng = np.random.default_rng(0)
    T = 6 if grid.rows == 5 else 9
    areas = np.asarray(env_dataset.areas)
    bank = patch_bank(areas, grid)
    masks = np.stack([env_dataset.building_mask(i)[None] for i in range(len(areas))])
    mbank = patch_bank(masks, grid, fill=(0.0,))
    B = 96
    area = rng.integers(0, len(areas), B)
    pairs = [grid.pairs_at_distance(int(d)) for d in rng.integers(1, grid.max_distance + 1, B)]
    games = [p[rng.integers(len(p))] for p in pairs]
    start = np.array([s for s, _ in games])
    goal = np.array([g for _, g in games])
    flip = rng.integers(0, 4, B)
    # biased random walks: half the games wander (and leave the area), half head for the goal
    actions = rng.integers(0, 8, (T, B))
    for b in range(0, B, 2):
        walk = _path_to(tuple(start[b]), tuple(goal[b]))
        if rng.random() < 0.7:
            walk = [int(rng.integers(8))] + walk
        actions[:len(walk[:T]), b] = walk[:T]

    benv = BatchedEnv(bank, grid, max_moves=T, reward=scheme, mask_bank=mbank)
    benv.reset(torch.as_tensor(area), torch.as_tensor(start), torch.as_tensor(goal), torch.as_tensor(flip))
    genvs = []
    for b in range(B):
        e = AirLocEnv(env_dataset, grid=grid, max_moves=T, reward=scheme, with_mask=True)
        obs, _ = e.reset(options={"area": int(area[b]), "start": tuple(start[b]), "goal": tuple(goal[b]),
                                  "flip": int(flip[b])})
        genvs.append([e, obs, False])
    _compare(benv, genvs)
    outcomes = set()
    for t in range(T):
        r, term, trunc, active = benv.step(torch.as_tensor(actions[t]))
        for b, ge in enumerate(genvs):
            e, _, done = ge
            assert bool(active[b]) == (not done)
            if done:
                assert r[b] == 0 and not term[b] and not trunc[b]
                continue
            obs, gr, gterm, gtrunc, info = e.step(int(actions[t, b]))
            assert float(r[b]) == gr and bool(term[b]) == gterm and bool(trunc[b]) == gtrunc
            ge[1], ge[2] = obs, gterm or gtrunc
            if ge[2]:
                outcomes.add(info["outcome"])
        _compare(benv, genvs)
    assert all(ge[2] for ge in genvs) and bool(benv.done.all())
    assert outcomes == {"success", "out_of_moves"}
    assert bool((benv.pos < 0).any() | (benv.pos >= grid.rows).any())   # some games left the area
    assert [bool(s) for s in benv.success] == [ge[0].state.outcome == "success" for ge in genvs]
    # stepping finished games changes nothing
    pos = benv.pos.clone()
    r, term, trunc, active = benv.step(torch.zeros(B, dtype=torch.long))
    assert not active.any() and not r.any() and torch.equal(benv.pos, pos)


def _compare(benv: BatchedEnv, genvs):
    patches, goals = benv.patches(), benv.goal_patches()
    mp, mg = benv.mask_patches()
    for b, (e, obs, _) in enumerate(genvs):
        assert tuple(benv.pos[b].tolist()) == tuple(obs["position"]) == e.state.position
        np.testing.assert_array_equal(patches[b].numpy(), obs["patch"])
        np.testing.assert_array_equal(goals[b].numpy(), obs["goal"])
        np.testing.assert_array_equal(mp[b].numpy(), obs["patch_mask"])
        np.testing.assert_array_equal(mg[b].numpy(), obs["goal_mask"])


def test_batched_env_without_masks_says_so(env_dataset):
    benv = BatchedEnv(patch_bank(np.asarray(env_dataset.areas), Grid()), Grid())
    benv.reset(torch.tensor([0]), torch.tensor([[0, 0]]), torch.tensor([[1, 1]]))
    with pytest.raises(ValueError, match="without building masks"):
        benv.mask_patches()
    with pytest.raises(ValueError, match="unknown reward"):
        BatchedEnv(benv.bank, Grid(), reward="bogus")
