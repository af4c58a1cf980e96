"""Game environments over a prepared dataset: the Gymnasium one (gym_env), the batched training
one (batched), what an actor sees (patches), the symmetries (symmetry) and a game's picture
(render). The rules themselves are model/rules.py (also importable as model.env.grid).

`import model` registers the Gymnasium environment as AiRLoc-v0 (`register`, idempotent), so
`gymnasium.make("AiRLoc-v0", dataset=...)` works without importing this package by hand.
"""

ENV_ID = "AiRLoc-v0"
ENTRY_POINT = "model.env.gym_env:AirLocEnv"


def register() -> None:
    """Register AiRLoc-v0 with Gymnasium once (later calls, and re-imports, do nothing)."""
    import gymnasium

    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point=ENTRY_POINT)
