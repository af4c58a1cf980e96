"""The game rules under their older name: everything here is model/rules.py's (the same objects).

The rules live in `model.rules`, below both `model.data` and `model.env`, so that the dataset
code can use the grid without `model.data` and `model.env` importing each other.
"""

from model.rules import (  # noqa: F401
    ABANDONED, ACTION_NAMES, ACTION_TABLE, ACTIONS, FINAL_OUTCOMES, JUMP, N_ACTIONS, OUT_OF_MOVES, PLAYING, SUCCESS,
    TIMEOUT, Action, Cell, GameState, Grid, Outcome, action_between, action_table, chebyshev, move, privileged_mask,
)
