"""AiRLoc (and its ablations) behind the agent interface, loaded from a checkpoint.

One move costs one pass of the policy at batch 1 (benchmarks/inference.py). Two things are
computed once per game instead of at every move, with the same operations on the same values
(so the probabilities are the same bit for bit, tested):
- the goal branch's first stage (`AirLocPolicy.embed_goal`): the pair embedder fuses its two
  branches only after their first stage, so that stage of the goal patch is a constant of the game
  (computed at the first move after `reset`, like the LSTM memory it is per game);
- the position code of each cell (`encode`), kept per cell.
The rest of a move is `AirLocPolicy.step_with_goal` (the embedder's layers as plain functions, the
2x2 max-pool as a branch-free maximum), under torch.inference_mode. On the CPU that step runs as a
frozen TorchScript trace of itself (`FrozenStep`): the same aten operations without Python between
them, about 30 % less time per move at batch 1. It is checked equal to the eager step, bit for
bit, when it is built, and the eager step is used wherever it cannot be built or is not equal (or
with AIRLOC_AGENT_JIT=0).

`gate` (a diagnostic, `airloc inspect gate`; None in play): where the embedder's own softmax over
the 8 directions reaches it, the move is the embedder's best direction instead of the head's.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np
import torch

from model import checkpoint
from model.agents.base import Agent, GameContext, Observation
from model.device import resolve as resolve_device
from model.nets.policy import AgentConfig, AirLocPolicy
from model.nets.position import encode


_UNBUILT = object()   # AirLocAgent._frozen before its first move


class AirLocAgent(Agent):
    def __init__(self, policy: AirLocPolicy, name: str = "airloc", meta: dict | None = None,
                 device: str | torch.device = "cpu"):
        self.policy = policy.eval()
        self.cfg: AgentConfig = policy.cfg
        self.name = name
        self.meta = meta or {}
        self.off_area_fill = tuple(self.cfg.off_area_fill)
        self.needs_masks = self.cfg.seg == "gt"
        self._codes: dict[tuple[int, int], tuple[torch.Tensor, torch.Tensor | None]] = {}
        self._frozen: FrozenStep | None | object = _UNBUILT
        self.gate: float | None = None
        self.gated = 0                # moves the gate took (counted for the diagnostic)
        self.to(device)

    @classmethod
    def from_checkpoint(cls, path, name: str | None = None, device: str | torch.device = "cpu") -> "AirLocAgent":
        ck = checkpoint.load(path)
        if ck["kind"] != "agent":
            raise checkpoint.CheckpointError(f"{path}: a {ck['kind']} checkpoint, not an agent")
        policy = AirLocPolicy(ck["config"])
        policy.load_state_dict(ck["state_dict"])
        return cls(policy, name or ck["meta"].get("name") or Path(path).stem, ck["meta"], device)

    def to(self, device: str | torch.device) -> "AirLocAgent":
        """Play on `device` ("auto", "cpu", "cuda"; model/device.py)."""
        self.device = resolve_device(device)
        self.policy.to(self.device)
        self._frozen = _UNBUILT          # traced again, for this device, at the next move
        self._codes.clear()
        self.state = self._pending = self._goal_s1 = None   # a game goes on where it started
        return self

    @property
    def frozen(self) -> "FrozenStep | None":
        """The traced step on the CPU (None: the eager step), built at first use (a game's reset,
        before any move is timed): tracing and its bit-for-bit check cost ~0.17 s an agent, which an
        evaluation's parent process, building every agent to name and claim it but playing none
        under --jobs, need not pay."""
        if self._frozen is _UNBUILT:
            self._frozen = FrozenStep.build(self.policy) if self.device.type == "cpu" else None
        return self._frozen

    def reset(self, ctx: GameContext, rng: np.random.Generator) -> None:
        super().reset(ctx, rng)
        _ = self.frozen       # traced here, untimed, rather than inside the first timed move
        self.state = None
        self._pending = None
        self._goal_s1 = None   # the goal's features, computed at the game's first move

    def _tensor(self, a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(a))[None].to(self.device)

    def _goal_features(self, obs: Observation) -> torch.Tensor:
        """The goal branch's first stage: once per game (the goal does not change within one)."""
        if self._goal_s1 is None:
            mask = self._tensor(obs.goal_mask) if self.needs_masks else None
            self._goal_s1 = self.policy.embed_goal(self._tensor(obs.goal), mask)
        return self._goal_s1

    def _position(self, position) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The cell as a [1, 2] tensor and its position code, kept per cell."""
        key = (int(position[0]), int(position[1]))
        got = self._codes.get(key)
        if got is None:
            if len(self._codes) > 4096:
                self._codes.clear()
            cell = torch.tensor([key])
            code = encode(cell, self.cfg.position).to(self.device) if self.cfg.use_position else None
            got = self._codes[key] = (cell.to(self.device), code)
        return got

    @torch.inference_mode()
    def probs(self, obs: Observation) -> np.ndarray:
        goal_s1 = self._goal_features(obs)
        cur_mask = self._tensor(obs.patch_mask) if self.needs_masks else None
        cell, code = self._position(obs.position)
        if self.gate is not None:     # the eager step: it also gives the embedder's logits
            logits, state, out = self.policy.step_with_goal(self._tensor(obs.patch), goal_s1, cell, self.state,
                                                            cur_mask, code)
            own = torch.softmax(out["embedder_logits"][0, :8].double(), -1)
            if float(own.max()) >= self.gate:
                self.gated += 1
                logits = torch.full_like(logits, -torch.inf)
                logits[0, int(own.argmax())] = 0.0
        else:
            step = self.frozen or self._eager
            logits, state = step(self._tensor(obs.patch), goal_s1, cell, self.state, cur_mask, code)
        self._pending = state
        return torch.softmax(logits[0].double(), -1).cpu().numpy()

    def _eager(self, cur, goal_s1, cell, state, cur_mask, code):
        logits, state, _ = self.policy.step_with_goal(cur, goal_s1, cell, state, cur_mask, code)
        return logits, state

    def commit(self, action: int) -> None:
        self.state = self._pending   # the LSTM memory moves on whatever move was taken

    def describe(self) -> dict:
        return {"name": self.name, "kind": self.kind, "checkpoint": self.meta}


class _Step(torch.nn.Module):
    """`step_with_goal` with tensors only (what a trace takes): the inputs a config uses, in order
    cur, goal_s1, cell[, position code][, current mask][, h, c]."""

    def __init__(self, policy: AirLocPolicy):
        super().__init__()
        self.policy = policy
        cfg = policy.cfg
        self.has_code, self.has_mask, self.has_state = cfg.use_position, cfg.seg == "gt", cfg.use_lstm

    def forward(self, cur, goal_s1, cell, *extra):
        rest = list(extra)
        code = rest.pop(0) if self.has_code else None
        mask = rest.pop(0) if self.has_mask else None
        state = (rest[0], rest[1]) if self.has_state else None
        logits, state, _ = self.policy.step_with_goal(cur, goal_s1, cell, state, mask, code)
        return (logits, state[0], state[1]) if self.has_state else (logits,)


class FrozenStep:
    """One policy's `step_with_goal` at batch 1 on the CPU as a frozen TorchScript trace.

    Tracing records the aten operations the eager step runs for this config (its branches are
    fixed by the config; the shapes by batch 1); `torch.jit.freeze(optimize_numerics=False)` makes
    the weights constants without the passes that may change numerics, and the graph runs with
    torch.jit.optimized_execution(False): the operations recorded, nothing fused. The first move's
    LSTM memory is zeros instead of None, which the eager step computes the same way. `build`
    returns None (the caller keeps the eager step) where tracing fails or the trace is not equal
    to the eager step bit for bit on random inputs; TorchScript is deprecated in recent torch, so
    this is an optimisation that may go away, never a requirement."""

    CHECKS = 3

    def __init__(self, module: _Step, fn, zeros):
        self.module, self.fn, self.zeros = module, fn, zeros

    @classmethod
    def build(cls, policy: AirLocPolicy) -> "FrozenStep | None":
        if os.environ.get("AIRLOC_AGENT_JIT", "1").strip() == "0":
            return None
        try:
            return cls._build(policy)
        except Exception:   # noqa: BLE001 - no trace (a torch without TorchScript, an odd config): eager
            return None

    @classmethod
    def _build(cls, policy: AirLocPolicy) -> "FrozenStep | None":
        cfg = policy.cfg
        module = _Step(policy).eval()
        g = torch.Generator().manual_seed(0)
        P, H = cfg.embedder.patch, cfg.hidden
        zeros = (torch.zeros(1, 1, H), torch.zeros(1, 1, H))

        def example():
            cur = torch.rand(1, 3, P, P, generator=g)
            goal = torch.rand(1, 3, P, P, generator=g)
            masks = [(torch.rand(1, 1, P, P, generator=g) > 0.5).float() for _ in range(2)]
            cell = torch.randint(-1, 6, (1, 2), generator=g)
            state = (torch.randn(1, 1, H, generator=g), torch.randn(1, 1, H, generator=g))
            return cur, goal, masks, cell, state

        def inputs(cur, goal_s1, cell, state, mask, code):
            args = [cur, goal_s1, cell]
            args += [code] if module.has_code else []
            args += [mask] if module.has_mask else []
            args += list(state) if module.has_state else []
            return tuple(args)

        with torch.inference_mode(False), torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")      # TorchScript's deprecation and tracer warnings
            cur, goal, masks, cell, state = example()
            goal_s1 = policy.embed_goal(goal, masks[1] if module.has_mask else None)
            code = encode(cell, cfg.position) if cfg.use_position else None
            fn = torch.jit.freeze(torch.jit.trace(module, inputs(cur, goal_s1, cell, state, masks[0], code),
                                                  check_trace=False), optimize_numerics=False)
        frozen = cls(module, fn, zeros)
        with torch.inference_mode():
            for k in range(cls.CHECKS):        # the trace must be the eager step, bit for bit
                cur, goal, masks, cell, state = example()
                if k == 0 or not module.has_state:
                    state = None               # a game's first move (and any move without an LSTM)
                mask, gmask = (masks if module.has_mask else (None, None))
                goal_s1 = policy.embed_goal(goal, gmask)
                code = encode(cell, cfg.position) if cfg.use_position else None
                want, want_state, _ = policy.step_with_goal(cur, goal_s1, cell, state, mask, code)
                got, got_state = frozen(cur, goal_s1, cell, state, mask, code)
                if not torch.equal(want, got) or (want_state is None) != (got_state is None) or (
                        want_state is not None and not all(torch.equal(a, b) for a, b in zip(want_state, got_state))):
                    return None
        return frozen

    def __call__(self, cur, goal_s1, cell, state, cur_mask, code):
        m = self.module
        args = [cur, goal_s1, cell]
        args += [code] if m.has_code else []
        args += [cur_mask] if m.has_mask else []
        args += list(state if state is not None else self.zeros) if m.has_state else []
        with torch.jit.optimized_execution(False):
            out = self.fn(*args)
        return out[0], ((out[1], out[2]) if m.has_state else None)
