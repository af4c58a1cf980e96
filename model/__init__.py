"""AiRLoc: aerial view image-goal localization (data, environments, networks, training, evaluation).

`model` never imports `app`; the web study builds on this package, not the other way round.
"""

__version__ = "0.1.0"
