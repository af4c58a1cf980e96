"""Moved: the agents' games (which agents, which games, stored plays, the job queue, progress,
trajectories and probes) are app/services/agent_games.py; the worker that plays queued jobs is
app/worker.py. These names stay importable from here for the modules not yet moved over."""

from app.services.agent_games import (EVAL, PLAYED, ProbeError, agent_names, build_agent, game_rng,  # noqa: F401
                                      human_games, n_stored, play_game, probe, register_agents, run_missing,
                                      spec_from_game_row, stored_plays, study_games)
