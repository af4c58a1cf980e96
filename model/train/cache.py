"""Embeddings for REINFORCE: cached once when the embedder is frozen, computed live when not.

A frozen embedder sees only a finite set of inputs in training: a (current, goal) pair of patches
of one area under one flip, where the current cell is any grid cell or off the area (the fill
patch) and the goal is any grid cell. So its (hidden, logits) are computed once for every such
pair of every area and flip, and a rollout step becomes a table lookup by BatchedEnv's bank
indices (`current_index`, `goal_index`). Early fusion keeps this cheap: the first stage runs once
per patch (`AirLocPolicy.embed_goal`, and `embed_current` with `pairs`), only the fusion per pair.
The cache uses the policy and the environment through those public methods only.

For 153 areas x 4 flips x 26 x 25 pairs that is ~400k pairs (~420 MB in float32), built in
about a minute on two cores; REINFORCE then runs only the LSTM and the head.

With `symmetric_logits` (model/nets/views.py) each pair's logits are the mean over its 8 views.
The 8 views of a flipped pair are the 8 views of the pair itself, so the mean is computed once
per area, in the area's frame, from the embedder's plain logits under all 8 symmetry codes, and
read into each flip's frame: 8 passes per area instead of 4 x 8 (the values equal the live
average to float rounding, not bit for bit: the sum runs in another order).

The cache is computed on the policy's device, kept in the file on the CPU, and moved to the
device it is used on. Runs started together (airloc train agent --seeds) that share an embedder
build it once: the first takes a lock on the file's name, the others wait and read it.
"""

from __future__ import annotations

import hashlib
import io
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import torch
from tqdm import tqdm

from model.io import atomic_write_bytes

from model.env import symmetry
from model.env.batched import BatchedEnv
from model.nets.policy import AirLocPolicy
from model.nets.views import view_index


def flip_patches(p: torch.Tensor, flip: int) -> torch.Tensor:
    """Flip code `flip` applied to [..., P, P] patches, as BatchedEnv and patch_at do."""
    return symmetry.transform(p, flip)


@dataclass
class EmbeddingCache:
    hidden: torch.Tensor    # [N areas, F flips, n_cells + 1 (current, last = off-area), n_cells (goal), latent]
    logits: torch.Tensor    # [N, F, n_cells + 1, n_cells, n_out]

    def lookup(self, area: torch.Tensor, flip: torch.Tensor, cur: torch.Tensor, goal: torch.Tensor):
        return self.hidden[area, flip, cur, goal], self.logits[area, flip, cur, goal]

    def nbytes(self) -> int:
        return self.hidden.numel() * self.hidden.element_size() + self.logits.numel() * self.logits.element_size()

    def to(self, device) -> "EmbeddingCache":
        return EmbeddingCache(self.hidden.to(device), self.logits.to(device))


@torch.no_grad()
def build_cache(policy: AirLocPolicy, bank: torch.Tensor, mask_bank: torch.Tensor | None = None,
                flips: int = 4, progress: bool = True) -> EmbeddingCache:
    """(hidden, logits) of policy's embedder for every (current bank index, goal cell) pair of
    every area in `bank` ([N, n_cells + 1, 3, P, P], see model/env/batched.py) and flip code < flips.
    Computed on the policy's device (the banks are moved there, area by area); the cache itself is
    on the CPU."""
    was_training = policy.training
    policy.eval()
    dev = next(policy.parameters()).device
    N, n1 = bank.shape[:2]
    n = n1 - 1
    cur_i = torch.arange(n1, device=dev).repeat_interleave(n)   # pair k = (cur_i[k], goal_i[k]), row-major in (cur, goal)
    goal_i = torch.arange(n, device=dev).repeat(n1)
    n_out = policy.cfg.embedder.n_out
    hidden = torch.empty(N, flips, n1, n, policy.cfg.embedder.latent)
    logits = torch.empty(N, flips, n1, n, n_out)
    symmetric = policy.cfg.symmetric_logits
    codes = range(symmetry.N_SYMMETRIES) if symmetric else range(flips)
    to_view = view_index(n_out).to(dev)           # [8, n_out]: class k of a pair among view u's logits
    for a in tqdm(range(N), desc="cache embeddings", disable=not progress, unit="area"):
        mean = 0.0
        for u in codes:
            raw = flip_patches(bank[a].to(dev), u)
            m = flip_patches(mask_bank[a].to(dev), u) if mask_bank is not None else None
            goal = policy.embed_goal(raw[:n], m[:n] if m is not None else None, views=False)   # the goal is a grid cell
            h, lg = policy.embed_current(raw, goal, m, pairs=(cur_i, goal_i), views=False)
            if u < flips:
                hidden[a, u].copy_(h.view(n1, n, -1))
                logits[a, u].copy_(lg.view(n1, n, -1))
            if symmetric:     # view u's logits in the area's frame
                mean = mean + lg[:, to_view[u]]
        if symmetric:
            mean = (mean / len(codes)).view(n1, n, n_out)
            for f in range(flips):      # view f's class k is the area's class action_to_area(k, f)
                logits[a, f].copy_(mean[..., to_view[symmetry.inverse(f)]])
    policy.train(was_training)
    return EmbeddingCache(hidden, logits)


def cache_key(policy: AirLocPolicy, bank: torch.Tensor, mask_bank: torch.Tensor | None, flips: int) -> str:
    """What the cached values depend on: the patches, the embedder (and U-Net) weights, how
    patches are prepared, and the flips."""
    h = hashlib.sha256()
    c = policy.cfg
    h.update(repr((c.norm_mean, c.norm_std, c.seg, c.use_rgb, c.embedder, c.unet, flips)).encode())
    if c.symmetric_logits:      # (only then, so that the caches built before the option keep their names)
        h.update(b"symmetric_logits")
    dev = next(policy.parameters()).device
    if dev.type != "cpu":   # other kernels round otherwise: a GPU-built cache is not a CPU run's
        h.update(dev.type.encode())
    tensors = [bank] + ([mask_bank] if mask_bank is not None else [])
    tensors += list(policy.embedding_state().values())
    for t in tensors:
        h.update(str(tuple(t.shape)).encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:24]


@contextmanager
def _exclusive(path: Path):
    """Hold an exclusive lock named after `path` (a `.lock` file beside it; where the platform
    has no flock, nothing is locked and concurrent runs each build their own copy)."""
    try:
        import fcntl
    except ImportError:     # not POSIX
        yield
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_name(path.name + ".lock"), "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def cached_embeddings(policy: AirLocPolicy, bank: torch.Tensor, mask_bank: torch.Tensor | None, flips: int,
                      folder: Path | None, progress: bool = True) -> EmbeddingCache:
    """build_cache, kept in `folder` (e.g. runs/cache) so that runs sharing an embedder share it;
    on the policy's device."""
    dev = next(policy.parameters()).device
    if folder is None:
        return build_cache(policy, bank, mask_bank, flips, progress).to(dev)
    path = Path(folder) / f"embeddings-{cache_key(policy, bank, mask_bank, flips)}.pt"
    with _exclusive(path):
        if path.exists():
            d = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
            return EmbeddingCache(d["hidden"], d["logits"]).to(dev)
        cache = build_cache(policy, bank, mask_bank, flips, progress)
        buf = io.BytesIO()
        torch.save({"hidden": cache.hidden, "logits": cache.logits}, buf)
        atomic_write_bytes(path, buf.getvalue())
    return cache.to(dev)


class CachedEmbedder:
    """Embeddings of a BatchedEnv's current state by lookup (frozen embedder)."""

    def __init__(self, cache: EmbeddingCache):
        self.cache = cache

    def reset(self, env: BatchedEnv) -> None:
        self.goal_index = env.goal_index()

    def __call__(self, env: BatchedEnv):
        return self.cache.lookup(env.area, env.flip, env.current_index(), self.goal_index)


class LiveEmbedder:
    """Embeddings computed on the fly (fine-tuning): the goal's stage 1 once per game, the
    current patch's stage 1 and the fusion at every move, for the games still on only.

    A finished game's row is never read again (its move is masked out of the loss and the env
    ignores it), so its embedding is left at zero instead of computed: most of a batch has
    finished by the later moves, and the embedder's forward and backward are what a fine-tuning
    step costs. Patches go in as channels_last (the convolutions of both stages faster on a CPU, as
    in the embedding cache) and the live rows through `embed_current`'s `pairs` path."""

    def __init__(self, policy: AirLocPolicy, with_masks: bool):
        self.policy, self.with_masks = policy, with_masks

    def _masks(self, env: BatchedEnv):
        return env.mask_patches() if self.with_masks else (None, None)

    def reset(self, env: BatchedEnv) -> None:
        _, gm = self._masks(env)
        self.goal = self.policy.embed_goal(env.goal_patches().contiguous(memory_format=torch.channels_last), gm)

    def __call__(self, env: BatchedEnv):
        cm, _ = self._masks(env)
        live = (~env.done).nonzero()[:, 0]
        cur = env.patches()[live].contiguous(memory_format=torch.channels_last)
        e, l = self.policy.embed_current(cur, self.goal, None if cm is None else cm[live],
                                         pairs=(torch.arange(len(live), device=live.device), live))
        B = len(env.done)
        if len(live) == B:
            return e, l
        return (e.new_zeros(B, e.shape[1]).index_copy(0, live, e),
                l.new_zeros(B, l.shape[1]).index_copy(0, live, l))
