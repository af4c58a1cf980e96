"""Play one game with an agent under the shared rules, producing the shared trajectory record."""

from __future__ import annotations

import time

import numpy as np

from model.agents.base import Agent, GameContext, Observation
from model.env.patches import patch_at
from model.records import UNFINISHED, GameSpec, Step, Trajectory
from model.rules import JUMP, GameState


def context_for(dataset, game: GameSpec, grid=None) -> GameContext:
    i = dataset.index_of(game.area_id)
    mask = dataset.building_mask(i) if dataset.building_class is not None and dataset.masks is not None else None
    return GameContext(area=dataset.areas[i], grid=grid or dataset.grid, start=game.start, goal=game.goal,
                       max_moves=game.max_moves, building_mask=mask)


def observe(ctx: GameContext, state: GameState, fill, with_mask: bool) -> Observation:
    o = Observation(patch=patch_at(ctx.area, ctx.grid, state.position, fill),
                    goal=patch_at(ctx.area, ctx.grid, state.goal, fill),
                    position=state.position, visited=state.visited, t=state.moves_made)
    if with_mask:
        if ctx.building_mask is None:
            raise ValueError("this agent needs building masks, and the dataset has none")
        m = ctx.building_mask[None]
        o.patch_mask = patch_at(m, ctx.grid, state.position, (0.0,))
        o.goal_mask = patch_at(m, ctx.grid, state.goal, (0.0,))
    return o


def choose(probs: np.ndarray, deterministic: bool, rng: np.random.Generator) -> int:
    if deterministic:
        return int(np.argmax(probs))
    p = np.asarray(probs, np.float64)
    return int(rng.choice(len(p), p=p / p.sum()))


def play(agent: Agent, ctx: GameContext, game: GameSpec, deterministic: bool = True,
         rng: np.random.Generator | None = None, forced_actions: list[int] | None = None) -> Trajectory:
    """Run `agent` on `game`. With `forced_actions`, those moves are taken (and the agent's
    probabilities still recorded): how a policy is probed along a human's path."""
    rng = rng if rng is not None else np.random.default_rng(0)
    deterministic = deterministic and not getattr(agent, "always_stochastic", False)
    state = GameState(ctx.grid, game.start, game.goal, game.max_moves)
    fill = ctx.off_area_fill if ctx.off_area_fill is not None else agent.off_area_fill
    agent.reset(ctx, rng)
    traj = Trajectory(actor=agent.name, actor_kind="agent", game=game)
    if agent.kind == "jump":
        t0 = time.perf_counter()
        cell = agent.jump(observe(ctx, state, fill, agent.needs_masks))
        think = (time.perf_counter() - t0) * 1000
        state.jump(cell)
        traj.steps.append(Step(0, game.start, JUMP, state.position, think_ms=think))
    else:
        while not state.done:
            obs = observe(ctx, state, fill, agent.needs_masks)
            t0 = time.perf_counter()
            p = agent.probs(obs)
            if forced_actions is not None:
                if state.moves_made >= len(forced_actions):
                    break
                a = int(forced_actions[state.moves_made])
            else:
                a = choose(p, deterministic, rng)
            agent.commit(a)
            think = (time.perf_counter() - t0) * 1000
            before = state.position
            state.step(a)
            traj.steps.append(Step(len(traj.steps), before, a, state.position,
                                   probs=[float(x) for x in p], think_ms=think))
    traj.outcome = state.outcome if state.done else UNFINISHED
    return traj
