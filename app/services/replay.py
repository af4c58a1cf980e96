"""What the replay page draws: a human's game and an agent's game of the same key, step by step,
with the patch each saw, the goal, the timings, and the agent's probabilities (researcher only).

Images are named by play and cell under /researcher/img/, which needs a researcher session:
this is the one place the full area is shown."""

from __future__ import annotations

from typing import Any

from app import models as m
from app.services.studies import LoadedStudy
from model.env.grid import ACTION_NAMES
from model.records import Trajectory


def patch_url(study_id: str, play_id: int, cell) -> str:
    return f"/researcher/img/{study_id}/play/{play_id}/patch/{int(cell[0])}/{int(cell[1])}.png"


def area_url(study_id: str, play_id: int) -> str:
    return f"/researcher/img/{study_id}/play/{play_id}/area.png"


def steps_view(study_id: str, play_id: int, t: Trajectory) -> list[dict[str, Any]]:
    return [{"t": s.t, "from": list(s.from_cell), "to": list(s.to_cell), "action": s.action,
             "action_name": ACTION_NAMES[s.action] if 0 <= s.action < len(ACTION_NAMES) else "jump",
             "probs": s.probs, "reaction_ms": s.reaction_ms, "time_left_s": s.time_left_s, "think_ms": s.think_ms,
             "patch": patch_url(study_id, play_id, s.to_cell)} for s in t.steps]


def actor_view(study_id: str, play_id: int, t: Trajectory, **extra) -> dict[str, Any]:
    """One side of the replay, read from its game record."""
    return {"actor": t.actor, "kind": t.actor_kind, "outcome": t.outcome, "success": t.success,
            "n_moves": t.n_steps, "final": list(t.final_cell), "residual_distance": t.residual_distance,
            "start_patch": patch_url(study_id, play_id, t.game.start),
            "steps": steps_view(study_id, play_id, t), **extra}


def replay_view(study: LoadedStudy, play: m.Play, human: Trajectory,
                agent: Trajectory | None, agent_error: str | None, probe: dict | None, agents: list[str],
                agent_name: str | None) -> dict[str, Any]:
    g, grid = human.game, study.grid
    return {
        "study": study.id, "play_id": play.id,
        "grid": {"rows": grid.rows, "cols": grid.cols, "patch": grid.patch, "gap": grid.gap, "area_px": grid.area_px,
                 "offset": list(grid.offset), "stride": grid.stride},
        "game": {"key": g.key, "area_id": g.area_id, "start": list(g.start), "goal": list(g.goal),
                 "difficulty": g.difficulty, "max_moves": g.max_moves, "time_limit_s": g.time_limit_s,
                 "practice": play.practice},
        "area_image": area_url(study.id, play.id), "goal_patch": patch_url(study.id, play.id, g.goal),
        "human": actor_view(study.id, play.id, human, participant=play.actor, time_used_s=human.time_used_s,
                            participant_id=play.participant_id,
                            probe=probe),     # the agent's distribution at each of the human's states
        "agent": actor_view(study.id, play.id, agent) if agent is not None else None,
        "agent_error": agent_error,
        "agents": agents, "agent_name": agent_name,
        "actions": list(ACTION_NAMES),
    }
