"""One place that turns agent specs into Agent objects, and lists the checkpoints on offer.

A spec is `KIND[:CHECKPOINT][=NAME]`:

    privileged-random                      uniform over privileged moves (no checkpoint)
    local:EMBEDDER_CKPT                    the embedder's argmax at every step
    privileged-local:EMBEDDER_CKPT
    symmetric-local:EMBEDDER_CKPT          Local on the logits averaged over the pair's 8 views
    privileged-symmetric-local:EMBEDDER_CKPT
    airloc:AGENT_CKPT                      AiRLoc or any of its ablations (an "agent" checkpoint)
    privileged-airloc:AGENT_CKPT
    global:GLOBAL_CKPT                     one jump to the predicted goal cell
    CHECKPOINT                             the kind follows from the checkpoint's own kind
    privileged:CHECKPOINT                  its privileged variant
    all:DIR                                every agent the checkpoints under DIR offer (build_all)

`=NAME` sets the name the agent's games are recorded under (default: from the checkpoint).
Any agent checkpoint works, including one converted from the original release: it is an
ordinary "agent" checkpoint. New kinds join through `register_kind`.

Devices: `build(spec, device=...)` places an agent that can move (AirLoc: `AirLocAgent.to`) on
"cpu", "cuda" or "auto" (model/device.py). Without one, the default device is used: the one
given to `set_default_device` (`airloc eval --device`), else the AIRLOC_AGENT_DEVICE environment
variable (the web app's agent_device setting), else "cpu". The Local and Global baselines play
on the CPU wherever asked (one embedder pass per game or move).
"""

from __future__ import annotations

import hashlib
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from model import checkpoint
from model.agents.base import Agent
from model.paths import CHECKPOINTS_DIR, PROJECT_ROOT

PRIVILEGED = "privileged-"
ALL = "all:"
NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._+-]*$")


@dataclass(frozen=True)
class AgentKind:
    name: str
    description: str
    build: Callable[[Path | None, str], Agent]
    checkpoint_kind: str | None = None      # the checkpoint kind it loads; None: needs none
    canonical_stems: tuple[str, ...] = ()   # checkpoint file stems that mean "the" agent of this kind
    walks: bool = True                      # moves step by step, so a privileged variant exists


KINDS: dict[str, AgentKind] = {}


def register_kind(kind: AgentKind) -> None:
    if kind.walks and kind.name.startswith(PRIVILEGED):
        raise ValueError(f"{kind.name!r}: privileged variants are derived, register the plain kind")
    KINDS[kind.name] = kind


def _privileged_random(path, name):
    from model.agents.baselines import PrivilegedRandom

    agent = PrivilegedRandom()
    agent.name = name
    return agent


def _local(path, name):
    from model.agents.local import LocalAgent

    return LocalAgent.from_checkpoint(path, name)


def _symmetric_local(path, name):
    from model.agents.local import LocalAgent

    return LocalAgent.from_checkpoint(path, name, symmetric=True)


def _airloc(path, name):
    from model.agents.airloc import AirLocAgent

    return AirLocAgent.from_checkpoint(path, name)


def _global(path, name):
    try:
        from model.agents.global_agent import GlobalAgent
    except ModuleNotFoundError as e:
        raise ValueError(f"the Global baseline is not available in this installation ({e})") from None
    return GlobalAgent.from_checkpoint(path, name)


register_kind(AgentKind("privileged-random", "uniform over moves that stay inside and avoid revisits",
                        _privileged_random, walks=False))
register_kind(AgentKind("local", "the pair embedder's argmax at every step", _local, "embedder", ("embedder",)))
register_kind(AgentKind("symmetric-local", "Local on the embedder's logits averaged over the pair's 8 "
                        "symmetric views", _symmetric_local, "embedder", ("embedder",)))
register_kind(AgentKind("airloc", "the AiRLoc policy (or an ablation)", _airloc, "agent", ("airloc", "agent")))
register_kind(AgentKind("global", "one jump to the cell an 80-way offset classifier predicts", _global, "global",
                        ("global",), walks=False))
CHECKPOINT_KIND_TO_AGENT = {"agent": "airloc", "embedder": "local", "global": "global"}


@dataclass(frozen=True)
class AgentSpec:
    kind: str                       # a registered kind, possibly with the "privileged-" prefix
    checkpoint: Path | None = None
    name: str | None = None         # as given with =NAME
    text: str = ""

    @property
    def privileged(self) -> bool:
        return self.kind.startswith(PRIVILEGED) and self.kind not in KINDS

    @property
    def base_kind(self) -> AgentKind:
        return KINDS[self.kind.removeprefix(PRIVILEGED) if self.privileged else self.kind]


def resolve_checkpoint(text: str) -> Path:
    """A checkpoint path as given, else relative to the project (so `checkpoints/...` works anywhere)."""
    p = Path(text).expanduser()
    if p.is_file():
        return p
    q = PROJECT_ROOT / p
    if not p.is_absolute() and q.is_file():
        return q
    where = sorted({str(Path.cwd()), str(PROJECT_ROOT)}) if not p.is_absolute() else []
    raise FileNotFoundError(f"checkpoint {text!r} not found" + (f" (looked in {' and '.join(where)})" if where else ""))


def _kind_names() -> str:
    names = []
    for k in KINDS.values():
        names.append(k.name)
        if k.walks:
            names.append(PRIVILEGED + k.name)
    return ", ".join(names)


def parse_spec(text: str) -> AgentSpec:
    raw = text.strip()
    if not raw:
        raise ValueError("empty agent spec")
    body, name = raw, None
    if "=" in raw:
        body, name = raw.rsplit("=", 1)
        if not NAME_RE.match(name):
            raise ValueError(f"agent spec {text!r}: name {name!r} may use letters, digits and . _ + - only")
    kind, _, ck = body.partition(":")
    if kind in ("", "privileged") and ck:        # bare checkpoint (or privileged:CHECKPOINT)
        path = resolve_checkpoint(ck)
        inferred = _checkpoint_agent_kind(path)
        return parse_spec(f"{PRIVILEGED if kind else ''}{inferred}:{path}" + (f"={name}" if name else ""))
    if kind not in KINDS and not (kind.startswith(PRIVILEGED) and kind.removeprefix(PRIVILEGED) in KINDS):
        if Path(body).suffix == ".pt" or Path(body).exists():
            return parse_spec(f":{body}" + (f"={name}" if name else ""))
        raise ValueError(f"agent spec {text!r}: unknown kind {kind!r}; kinds are {_kind_names()}, "
                         f"or give a checkpoint path")
    spec = AgentSpec(kind, None, name, raw)
    base = spec.base_kind
    if spec.privileged and not base.walks:
        raise ValueError(f"agent spec {text!r}: {base.name} does not walk, it has no privileged variant")
    if base.checkpoint_kind and not ck:
        raise ValueError(f"agent spec {text!r}: {kind} needs a checkpoint ({kind}:PATH to a "
                         f"{base.checkpoint_kind} checkpoint)")
    if not base.checkpoint_kind and ck:
        raise ValueError(f"agent spec {text!r}: {kind} takes no checkpoint")
    return AgentSpec(kind, resolve_checkpoint(ck), name, raw) if ck else spec


def _checkpoint_agent_kind(path: Path) -> str:
    kind = checkpoint.load(path)["kind"]
    if kind not in CHECKPOINT_KIND_TO_AGENT:
        raise ValueError(f"{path}: a {kind} checkpoint is not an agent (agents load "
                         f"{', '.join(CHECKPOINT_KIND_TO_AGENT)} checkpoints)")
    return CHECKPOINT_KIND_TO_AGENT[kind]


def default_name(spec: AgentSpec) -> str:
    """A name that says what the agent is: the checkpoint's own name, else one from its file name."""
    base = spec.base_kind
    name = base.name
    if spec.checkpoint is not None:
        ck = checkpoint.load(spec.checkpoint)
        meta = ck["meta"]
        # an agent checkpoint's name is the agent's (AirLocAgent uses it too); an embedder's is not
        name = meta.get("agent_name") or (meta.get("name") if ck["kind"] == "agent" else "") or ""
        if not name:
            stem = spec.checkpoint.stem
            prefix = next((s for s in base.canonical_stems if stem == s or stem.startswith(s + "-")), None)
            name = base.name + stem[len(prefix):] if prefix else f"{base.name}-{stem}"
    return PRIVILEGED + name if spec.privileged else name


DEVICE_ENV = "AIRLOC_AGENT_DEVICE"
_default_device: str | None = None


def set_default_device(device: str | None) -> None:
    """The device `build` places agents on when it is given none (None: back to the environment)."""
    if device is not None:
        from model.device import resolve

        resolve(device)          # refuse a device that cannot be used now, not at the first game
    global _default_device
    _default_device = device


def default_device() -> tuple[str, str]:
    """(device, where it was set): set_default_device, else $AIRLOC_AGENT_DEVICE, else cpu."""
    if _default_device is not None:
        return _default_device, "--device"
    env = os.environ.get(DEVICE_ENV, "").strip()
    return (env, DEVICE_ENV) if env else ("cpu", "--device")


def place(agent: Agent, device) -> Agent:
    """`agent` moved to `device` when it can move (it has `to`, or wraps one that has)."""
    from model.device import resolve

    dev = resolve(device)
    inner = getattr(agent, "inner", None)
    target = agent if hasattr(agent, "to") else inner if hasattr(inner, "to") else None
    if target is not None:
        target.to(dev)
    return agent


def build(spec: AgentSpec | str, device: str | None = None) -> Agent:
    """The agent of `spec`, on `device` ("cpu", "cuda", "auto"; None: `default_device()`)."""
    spec = parse_spec(spec) if isinstance(spec, str) else spec
    if device is None:
        device, where = default_device()
    else:
        where = "--device"
    from model.device import resolve

    dev = resolve(device, what=where)        # a clear error before any checkpoint is read
    name = spec.name or default_name(spec)
    if spec.privileged:
        from model.agents.baselines import Privileged

        inner = spec.base_kind.build(spec.checkpoint, name.removeprefix(PRIVILEGED))
        agent = Privileged(inner, name)
    else:
        agent = spec.base_kind.build(spec.checkpoint, name)
    agent.name = name
    return place(agent, dev) if dev.type != "cpu" else agent


def expand(specs: list[str | AgentSpec]) -> list[str | AgentSpec]:
    """`all:DIR` stands for every agent the checkpoints under DIR offer (privileged variants too)."""
    out = []
    for s in specs:
        if isinstance(s, str) and s.startswith(ALL):
            d = Path(s[len(ALL):])
            d = d if d.is_dir() or d.is_absolute() else PROJECT_ROOT / d
            if not d.is_dir():
                raise FileNotFoundError(f"agent spec {s!r}: no folder {s[len(ALL):]!r}")
            found = [x for e in committed_checkpoints(d) for x in e.specs]
            if not found:
                raise ValueError(f"agent spec {s!r}: no agent checkpoints under {d}")
            out += found
        else:
            out.append(s)
    return out


def build_all(specs: list[str | AgentSpec]) -> list[tuple[AgentSpec, Agent]]:
    """Build every agent (after `expand`); names must be unique since games are recorded under them."""
    out, seen = [], {}
    for s in expand(specs):
        spec = parse_spec(s) if isinstance(s, str) else s
        agent = build(spec)
        if agent.name in seen:
            raise ValueError(f"agents {seen[agent.name]!r} and {spec.text!r} are both named {agent.name!r}; "
                             f"name one with =NAME")
        seen[agent.name] = spec.text
        out.append((spec, agent))
    return out


def file_sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def identity(spec: AgentSpec) -> dict:
    """What makes an agent the same agent across runs: its kind and its checkpoint's bytes."""
    return {"kind": spec.kind, "checkpoint": str(spec.checkpoint) if spec.checkpoint else None,
            "checkpoint_sha256": file_sha256(spec.checkpoint) if spec.checkpoint else None}


# -- what is on offer -------------------------------------------------------------------------

@dataclass
class CheckpointEntry:
    path: Path
    kind: str                      # checkpoint kind: agent, embedder, global, unet
    meta: dict
    specs: list[str] = field(default_factory=list)   # agent specs that use it (none for a U-Net)

    @property
    def dataset(self) -> str | None:
        return self.meta.get("dataset_name") or self.meta.get("dataset")


def _display_path(p: Path) -> str:
    try:
        return str(p.resolve().relative_to(PROJECT_ROOT))
    except ValueError:
        return str(p)


def committed_checkpoints(root: Path | None = None) -> list[CheckpointEntry]:
    """Every readable checkpoint under `root` (default: the project's checkpoints/, recursively),
    with the agent specs it offers."""
    root = Path(root) if root is not None else CHECKPOINTS_DIR
    entries = []
    for p in sorted(Path(root).rglob("*.pt")) if Path(root).is_dir() else []:
        try:
            ck = checkpoint.load(p)
        except checkpoint.CheckpointError:
            continue
        e = CheckpointEntry(p, ck["kind"], ck["meta"])
        agent_kind = CHECKPOINT_KIND_TO_AGENT.get(ck["kind"])
        cfg = ck["config"]
        net = getattr(cfg, "net", None) or getattr(cfg, "embedder", cfg)
        if agent_kind == "local" and not getattr(net, "directions", True):
            agent_kind = None     # an embedder whose head is not the 8 directions (+ "not a neighbour")
        if agent_kind:
            shown = _display_path(p)
            e.specs.append(f"{agent_kind}:{shown}")
            if KINDS[agent_kind].walks:
                e.specs.append(f"{PRIVILEGED}{agent_kind}:{shown}")
        entries.append(e)
    return entries


def offered_specs(root: Path | None = None) -> list[str]:
    """Agent specs for every agent that can run now: the checkpoint-free ones and the committed ones."""
    free = [k.name for k in KINDS.values() if not k.checkpoint_kind]
    return free + [s for e in committed_checkpoints(root) for s in e.specs]
