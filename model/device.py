"""Which torch device a command runs on: `--device auto|cpu|cuda` (and AIRLOC_AGENT_DEVICE for the
web app's agents).

    cpu   the default everywhere: the tested path, and the one the committed numbers replay on
    cuda  the GPU; refused with a message that says why when torch sees none
    auto  cuda when torch.cuda.is_available(), else cpu

What follows the device: the networks, the batched environment's tensors, the embedding cache, and
the tensors of a training step. What does not: the random draws (games, pairs, sampled moves) come
from a CPU torch.Generator on every device, so a run's stream of games and its resumable state do
not depend on the device, and every checkpoint and state.pt is written with CPU tensors and loaded
with map_location="cpu" (model/checkpoint.py, model/train/runs.py). A CUDA run is not bit-identical
to a CPU run (other kernels round differently); a CPU run is bit-identical to itself.
"""

from __future__ import annotations

import torch

DEVICES = ("auto", "cpu", "cuda")


class DeviceError(ValueError):
    """A device that cannot be used here (a ValueError: the CLI prints it as one line)."""


def cuda_problem() -> str | None:
    """Why CUDA cannot be used in this process, or None when it can."""
    if torch.cuda.is_available():
        return None
    if torch.version.cuda is None:
        return f"this torch build has no CUDA support (torch {torch.__version__})"
    return (f"torch {torch.__version__} is built for CUDA {torch.version.cuda} but sees no GPU "
            f"(check the driver, nvidia-smi and CUDA_VISIBLE_DEVICES)")


def resolve(name: str | torch.device | None = "cpu", what: str = "--device") -> torch.device:
    """The torch.device for `name` ("auto", "cpu", "cuda", "cuda:N"; None means "cpu").
    DeviceError names the problem when it cannot be used (`what`: the option or setting that asked)."""
    if isinstance(name, torch.device):
        name = str(name)
    text = (name or "cpu").strip().lower()
    if text == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if text == "cpu":
        return torch.device("cpu")
    if text == "cuda" or text.startswith("cuda:"):
        problem = cuda_problem()
        if problem:
            raise DeviceError(f"{what} {text}: CUDA is not available: {problem}. Use {what} cpu, "
                              f"or {what} auto to use a GPU only where there is one")
        dev = torch.device(text)
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise DeviceError(f"{what} {text}: there are only {torch.cuda.device_count()} CUDA device(s)")
        return dev
    raise DeviceError(f"{what} {name!r}: unknown device; choose one of {', '.join(DEVICES)}")


def to_cpu(obj):
    """`obj` (tensors in dicts, lists, tuples) with every tensor on the CPU: what is written to disk."""
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu() if obj.device.type != "cpu" else obj
    if isinstance(obj, dict):
        return {k: to_cpu(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(to_cpu(v) for v in obj)
    return obj
