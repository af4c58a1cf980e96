"""AiRLoc: aerial view image-goal localization (data, environments, networks, training, evaluation).

`model` never imports `app`; the web study builds on this package, not the other way round.
Importing it registers the Gymnasium environment: `gymnasium.make("AiRLoc-v0", dataset=...)`.
"""

__version__ = "0.1.0"

from model.env import register as _register_env  # noqa: E402

_register_env()
