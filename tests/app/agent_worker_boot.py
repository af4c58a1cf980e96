"""Test agents for the agent-worker tests, and `airloc ...` with them registered (the tests run
`python tests/app/agent_worker_boot.py worker --db URL ...` as a worker process).

- `slow-test`: thinks AIRLOC_TEST_THINK_S seconds per move, and not before the file named by
  AIRLOC_TEST_GATE exists (when set): a worker can be caught in the middle of a game.
- `broken-test`: raises on its first move.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from model.agents import registry  # noqa: E402
from model.agents.base import Agent  # noqa: E402


class SlowAgent(Agent):
    name = "slow"

    def probs(self, obs):
        gate = os.environ.get("AIRLOC_TEST_GATE")
        while gate and not Path(gate).exists():
            time.sleep(0.02)
        time.sleep(float(os.environ.get("AIRLOC_TEST_THINK_S", "0")))
        return np.full(8, 1 / 8)


class BrokenAgent(Agent):
    name = "broken"

    def probs(self, obs):
        raise RuntimeError("this agent is broken")


KINDS = {
    "slow-test": registry.AgentKind("slow-test", "a test agent that thinks slowly", lambda path, name: SlowAgent(),
                                    walks=False),
    "broken-test": registry.AgentKind("broken-test", "a test agent that fails", lambda path, name: BrokenAgent(),
                                      walks=False),
}


def register() -> None:
    registry.KINDS.update(KINDS)


if __name__ == "__main__":
    register()
    from app.cli import main

    sys.exit(main(sys.argv[1:]))
