"""Train the AiRLoc agent with REINFORCE (`airloc train agent`), CleanRL style: read top to bottom.

One iteration: draw a batch of games on the training split (area, start and goal uniform at a
uniform difficulty, random flip), play them all at once with the current stochastic policy in
the batched environment, compute the discounted returns, normalise them within the batch per
distance group, and take one Adam step on -sum(log pi(a_t | s_t) * normalised return) / #moves.

Return normalisation (the thesis's variance reduction; our exact definition):
  G[b, t] = sum_{k >= t} gamma^(k - t) r[b, k] over the moves game b actually made (t < n_b).
  Group key of (b, t): with norm_group="initial" (default) the game's initial Chebyshev distance
  d_b = chebyshev(start_b, goal_b); with "current", the distance left: from the cell where move t
  was chosen to the goal (what the text describes and the original research code does; with
  norm_cap=6 distances of 6 and more share one group, as in that code).
  Within each group g of the batch: G'[b, t] = (G[b, t] - mean_g) / std_g, mean and population
  std over the group's moves; std_g = 0 (e.g. a group of one move) is replaced by 1.

With a frozen embedder (the default) every embedding is looked up in a cache built once
(model/train/cache.py); with --fine-tune the embedder runs live and is trained too (at
--embedder-lr when given).

--preset thesis | authors-code sets the text's or the released code's choices (model/train/presets.py,
docs/deviations.md); every flag given explicitly wins over the preset.

--device cuda (or auto) runs the policy, the batched environment and the embedding cache on the
GPU; the games and the sampled moves are still drawn from the CPU generator (model/device.py).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

import torch
import torch.nn.functional as F

from model import checkpoint
from model.data.dataset import PreparedDataset
from model.device import resolve as resolve_device
from model.env.batched import BatchedEnv, patch_bank
from model.env.rewards import check_reward
from model.nets.embedder import load_pair_network
from model.nets.policy import AgentConfig, AirLocPolicy
from model.nets.position import PositionConfig
from model.paths import resolve_dataset, runs_dir
from model.rules import Grid
from model.train.cache import CachedEmbedder, LiveEmbedder, cached_embeddings
from model.train import presets
from model.train.data import load_split
from model.train.runs import Bookkeeper, Run, command_line, run_folder, step_lr


@dataclass
class ReinforceArgs:
    dataset: str
    """prepared dataset (folder, or name under datasets/); trains on its train split"""
    embedder: str
    """pretrained embedder checkpoint, kind "embedder" (airloc train embedder)"""
    unet: str = ""
    """U-Net checkpoint, for --seg unet (airloc train unet)"""
    preset: Literal["default", "thesis", "authors-code"] = "default"
    """the defaults to start from: the product's, the text's, or the authors' released code's
    (model/train/presets.py, docs/deviations.md); flags given explicitly win over it"""
    # The defaults are the 12,000-step schedule that every ablation is measured against
    # (docs/results/ablations-val.md): per_step and lr 1e-3 measured better on validation than
    # the text's simple reward and lr 1e-4 (docs/deviations.md); --preset thesis gives those.
    reward: Literal["simple", "complex", "per_step", "per_step_goal"] = "per_step"
    """reward scheme (model/env/rewards.py)"""
    iters: int = 12000
    """REINFORCE iterations (one Adam step each)"""
    batch: int = 64
    """episodes per iteration"""
    lr: float = 1e-3
    """Adam learning rate"""
    lr_drop: float = 0.75
    """after this fraction of --iters the learning rate drops 10x (1: never)"""
    gamma: float = 0.9
    """discount"""
    max_moves: int = 10
    """T, moves per training game"""
    entropy: float = 0.0
    """entropy bonus coefficient (0: none, as the thesis)"""
    baseline: Literal["none", "value"] = "none"
    """value: subtract a learned state value from the returns before normalising them (a linear
    critic on the LSTM's state, detached, and the move's index; trained by squared error on the
    returns, beside the policy); none: the normalisation alone, as the thesis"""
    norm_group: Literal["initial", "current", "none"] = "initial"
    """return normalisation groups: the game's initial distance, the distance left at each move
    (the text and the original code), or no normalisation (see the module docstring)"""
    norm_cap: int = 0
    """with --norm-group current: distances of at least this many cells share one group (0: no
    cap; the original code: 6)"""
    difficulty: Literal["uniform", "pairs"] = "uniform"
    """training games: uniform difficulty then a pair, or uniform over (start, goal) pairs"""
    freeze_embedder: bool = field(default=True, metadata={"flag": "--fine-tune"})
    """--fine-tune: train the embedder too (live embeddings, slower: no cache)"""
    embedder_lr: float = 0.0
    """with --fine-tune: the embedder's own Adam learning rate (0: --lr); the drop applies to it too"""
    residual: bool = True
    """--no-residual: do not add the embedder's logits to the head's"""
    residual_weight: Literal["fixed", "learnt"] = "fixed"
    """the residual as it is (head + l), or times one weight learnt from 1 with the head (head + w l)"""
    use_lstm: bool = field(default=True, metadata={"flag": "--no-lstm"})
    """--no-lstm: feed-forward core, no memory"""
    use_position: bool = field(default=True, metadata={"flag": "--no-position"})
    """--no-position: no position encoding"""
    position_freq: Literal["exp", "power"] = "exp"
    """position-encoding frequencies: exp(-0.01 j) for even column j (the authors' code), or
    1/100^(2i/d) with d = 128 values per axis (the text) (model/nets/position.py)"""
    position_index: Literal["cell", "pixel_over_patch"] = "cell"
    """position-encoding index: the cell's row/column, or trunc(52 * cell / 48) (the authors' code)"""
    position_table: int = 0
    """0: compute each position's code; N: look codes up in an N-row table, negative indices
    counted from its end (the authors' code: 29)"""
    use_rgb: bool = field(default=True, metadata={"flag": "--no-rgb"})
    """--no-rgb: RGB input replaced by zeros (with --seg)"""
    logits_in_input: bool = field(default=True, metadata={"flag": "--no-logits-input"})
    """--no-logits-input: do not feed the embedder's logits to the core"""
    symmetric_logits: bool = False
    """average the embedder's logits over the 8 symmetric views of each pair (test-time
    augmentation, in training and play; model/nets/views.py)"""
    seg: Literal["none", "gt", "unet"] = "none"
    """segmentation channel: none, ground truth, or predicted by --unet"""
    off_area_fill: Literal["black", "mean"] = "black"
    """what an off-area cell shows: black, or the training split's mean colour"""
    init: str = ""
    """start from this agent checkpoint's weights (e.g. to fine-tune it)"""
    val_every: int = 250
    """validate every N iterations"""
    val_flips: Literal[1, 2, 3, 4] = 4
    """choose the best checkpoint by val success over the val games under this many flip codes
    (4: 4x the games, less noise; 1: the fixed list only)"""
    save_every: int = 500
    """save resumable state every N iterations"""
    seed: int = 0
    """seed of every random draw (games, actions, initial weights)"""
    threads: int = 1
    """torch threads (1 is faster on a busy machine: small ops)"""
    device: Literal["auto", "cpu", "cuda"] = "cpu"
    """where the policy, the batched games and the embedding cache live: cpu, cuda, or auto (cuda
    when there is one); random draws stay on the CPU generator, checkpoints are saved on the CPU"""
    cache_dir: str = ""
    """keep the frozen embedder's cached embeddings here (default runs/cache; 'off': nowhere)"""
    name: str = "airloc"
    """the agent's name in evaluation tables"""
    run: str = ""
    """run folder (default runs/agent-<dataset>-<name>)"""
    out: str = ""
    """also copy the best checkpoint to this path"""


# -- returns and their normalisation ------------------------------------------------------------
def discounted_returns(rewards: torch.Tensor, gamma: float) -> torch.Tensor:
    """[B, T] rewards (0 after a game ended) -> [B, T] rewards-to-go."""
    G = torch.zeros_like(rewards)
    acc = torch.zeros(rewards.shape[0], dtype=rewards.dtype, device=rewards.device)
    for t in range(rewards.shape[1] - 1, -1, -1):
        acc = rewards[:, t] + gamma * acc
        G[:, t] = acc
    return G


def normalise_returns(G: torch.Tensor, valid: torch.Tensor, group: torch.Tensor) -> torch.Tensor:
    """Standardise G within each group over the valid moves; `group` is [B] or [B, T]."""
    if group.dim() == 1:
        group = group[:, None].expand_as(G)
    out = torch.zeros_like(G)
    for g in torch.unique(group[valid]):
        sel = valid & (group == g)
        x = G[sel]
        std = x.std(unbiased=False) if len(x) > 1 else torch.tensor(0.0)
        out[sel] = (x - x.mean()) / (std if std > 0 else 1.0)
    return out


# -- games --------------------------------------------------------------------------------------
class GameSampler:
    """Random training games: area, start, goal (uniform pair at a uniform difficulty, or uniform
    over all pairs) and flip, drawn from one torch.Generator (saved for resume)."""

    def __init__(self, grid: Grid, n_areas: int, mode: str = "uniform"):
        if mode not in ("uniform", "pairs"):
            raise ValueError(f"unknown difficulty sampling {mode!r}: choose uniform or pairs")
        self.n_areas, self.mode = n_areas, mode
        by_d = [torch.tensor([s + g for s, g in grid.pairs_at_distance(d)]) for d in range(1, grid.max_distance + 1)]
        self.counts = torch.tensor([len(p) for p in by_d])
        self.pairs = torch.zeros(len(by_d), int(self.counts.max()), 4, dtype=torch.long)
        for i, p in enumerate(by_d):
            self.pairs[i, :len(p)] = p
        self.all_pairs = torch.cat(by_d)

    def sample(self, n: int, gen: torch.Generator):
        area = torch.randint(self.n_areas, (n,), generator=gen)
        if self.mode == "uniform":
            d = torch.randint(len(self.counts), (n,), generator=gen)
            k = (torch.rand(n, generator=gen, dtype=torch.float64) * self.counts[d]).long()
            sg = self.pairs[d, k]
        else:
            sg = self.all_pairs[torch.randint(len(self.all_pairs), (n,), generator=gen)]
        flip = torch.randint(4, (n,), generator=gen)
        return area, sg[:, :2], sg[:, 2:], flip


# -- playing a batch ----------------------------------------------------------------------------
def rollout(policy: AirLocPolicy, env: BatchedEnv, embed, gen: torch.Generator | None, greedy: bool = False,
            hidden: bool = False):
    """Play the games env was reset with to the end. Returns per-move tensors [B, T]:
    logp (of the move taken), entropy, reward, valid (the game was still on), dist (to the goal
    where the move was chosen); and success [B]; with `hidden`, also the LSTM's output after
    each move's input, [B, T, hidden] (what the value baseline reads)."""
    B, T = len(env.area), env.max_moves
    logps, ents, rews, valids, dists, hs = [], [], [], [], [], []
    embed.reset(env)
    state = None
    for _ in range(T):
        if env.done.all():
            break
        e, l = embed(env)
        logits, _, state = policy.core(e, l, env.pos, state)
        if hidden:
            hs.append(state[0][0])
        logp_all = F.log_softmax(logits, -1)
        if greedy:
            a = logits.argmax(-1)
        else:   # drawn by the (CPU) generator wherever the policy runs: one stream on every device
            p = logp_all.detach().exp()
            a = torch.multinomial(p if p.device == gen.device else p.cpu(), 1, generator=gen)[:, 0].to(p.device)
        dists.append((env.pos - env.goal).abs().max(1).values)
        r, _, _, active = env.step(a)
        logps.append(logp_all.gather(1, a[:, None])[:, 0])
        ents.append(-(logp_all.exp() * logp_all).sum(-1))
        rews.append(r)
        valids.append(active)
    st = lambda xs: torch.stack(xs, 1)  # noqa: E731
    out = {"logp": st(logps), "entropy": st(ents), "reward": st(rews), "valid": st(valids),
           "dist": st(dists), "success": env.success.clone()}
    if hidden:
        out["hidden"] = st(hs)
    return out


class ValueBaseline(torch.nn.Module):
    """--baseline value: V(h_t, t / T), an estimate of the return G[b, t] from the LSTM's output
    at move t (detached: the critic does not shape the policy's memory) and the move's index (the
    moves left bound the return). Linear: a baseline only has to remove what the state predicts."""

    def __init__(self, hidden: int, max_moves: int):
        super().__init__()
        self.max_moves = max_moves
        self.fc = torch.nn.Linear(hidden + 1, 1)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        t = torch.arange(h.shape[1], device=h.device, dtype=h.dtype) / self.max_moves
        return self.fc(torch.cat([h.detach(), t.expand(h.shape[0], -1)[..., None]], -1))[..., 0]


@torch.no_grad()
def evaluate(policy: AirLocPolicy, env: BatchedEnv, embed, games, flips: int = 1) -> dict:
    """Deterministic (argmax) success on a fixed game list: {'val_success', 'val_success_d1', ...}
    (the list as it is, flip 0: what `airloc eval` reports); with flips > 1 also
    'val_success_flips', the mean over the list under flip codes 0..flips-1 (4x the games: a
    less noisy number to choose checkpoints by)."""
    area, start, goal = games
    n = len(area)
    f = torch.arange(flips).repeat_interleave(n)
    env.reset(area.repeat(flips), start.repeat(flips, 1), goal.repeat(flips, 1), f)
    out = rollout(policy, env, embed, None, greedy=True)
    win, d = out["success"][:n], env.difficulty[:n]
    res = {"val_success": float(win.float().mean()), "val_moves": float(out["valid"][:n].sum(1).float().mean())}
    for k in torch.unique(d).tolist():
        res[f"val_success_d{k}"] = float(win[d == k].float().mean())
    if flips > 1:
        res["val_success_flips"] = float(out["success"].float().mean())
    return res


def val_games(ds: PreparedDataset, split_indices: list[int], max_moves: int):
    local = {i: k for k, i in enumerate(split_indices)}
    games = ds.games("val", max_moves)
    area = torch.tensor([local[ds.index_of(g.area_id)] for g in games])
    return area, torch.tensor([g.start for g in games]), torch.tensor([g.goal for g in games])


# -- the agent's config from the pretrained parts -----------------------------------------------
def agent_config(args: ReinforceArgs, grid: Grid):
    net, ecfg, emeta = load_pair_network(args.embedder, "embedder")
    want = "gt" if args.seg in ("gt", "unet") else "none"
    if ecfg.seg != want:
        raise ValueError(f"seg={args.seg!r} needs an embedder trained with seg={want!r}; "
                         f"{args.embedder} has seg={ecfg.seg!r}")
    unet_cfg, unet_sd = None, None
    if args.seg == "unet":
        if not args.unet:
            raise ValueError("seg='unet' needs --unet CHECKPOINT (train one with `airloc train unet`)")
        ck = checkpoint.load(args.unet)
        if ck["kind"] != "unet":
            raise checkpoint.CheckpointError(f"{args.unet}: a {ck['kind']} checkpoint, not a unet")
        if any(abs(a - b) > 1e-6 for a, b in zip(ck["config"].norm_mean + ck["config"].norm_std,
                                                  ecfg.norm_mean + ecfg.norm_std)):
            raise ValueError(f"{args.unet} normalises its input differently from {args.embedder}; "
                             f"train both on the same dataset")
        unet_cfg, unet_sd = ck["config"].net, ck["state_dict"]
    if args.off_area_fill not in ("black", "mean"):
        raise ValueError(f"unknown off-area fill {args.off_area_fill!r}: choose black or mean")
    fill = (0.0, 0.0, 0.0) if args.off_area_fill == "black" else tuple(ecfg.norm_mean)
    cfg = AgentConfig(embedder=ecfg.net,
                      position=PositionConfig(dim=ecfg.net.latent, stride=grid.stride, patch=grid.patch,
                                              freq=args.position_freq, index=args.position_index,
                                              table_rows=args.position_table or None),
                      use_lstm=args.use_lstm, use_position=args.use_position, use_rgb=args.use_rgb,
                      residual=args.residual, residual_weight=args.residual_weight, logits_in_input=args.logits_in_input,
                      symmetric_logits=args.symmetric_logits,
                      freeze_embedder=args.freeze_embedder, lstm_step="cell", seg=args.seg, unet=unet_cfg,
                      norm_mean=ecfg.norm_mean, norm_std=ecfg.norm_std, off_area_fill=fill,
                      grid_rows=grid.rows, grid_cols=grid.cols, grid_gap=grid.gap)
    return cfg, net.state_dict(), unet_sd, emeta


# -- training -----------------------------------------------------------------------------------
def train(args: ReinforceArgs, resume: bool = False, overwrite: bool = False, progress: bool = True) -> Path:
    check_reward(args.reward)
    if args.norm_group not in ("initial", "current", "none"):
        raise ValueError(f"unknown return normalisation group {args.norm_group!r}: choose initial, current or none")
    if args.norm_cap < 0 or args.position_table < 0 or args.embedder_lr < 0:
        raise ValueError("--norm-cap, --position-table and --embedder-lr cannot be negative")
    torch.set_num_threads(args.threads)
    dev = resolve_device(args.device)
    ds = PreparedDataset.open(resolve_dataset(args.dataset))
    grid = ds.grid
    cfg, emb_sd, unet_sd, emeta = agent_config(args, grid)
    masks = cfg.seg == "gt"
    run, state = Run.start(run_folder("agent", args, ds.name), args, resume=resume, overwrite=overwrite)

    # The policy: pretrained embedder (and U-Net), fresh recurrent core and head.
    torch.manual_seed(args.seed)
    policy = AirLocPolicy(cfg)
    policy.patch_emb.load_state_dict(emb_sd)
    if unet_sd is not None:
        policy.seg_net.load_state_dict(unet_sd)
    if args.init:
        ck = checkpoint.load(args.init)
        if ck["kind"] != "agent":
            raise checkpoint.CheckpointError(f"{args.init}: a {ck['kind']} checkpoint, not an agent")
        policy.load_state_dict(ck["state_dict"])
    policy.to(dev)   # initialised on the CPU: the same initial weights on every device
    frozen = ("seg_net.",) + (("patch_emb.",) if cfg.freeze_embedder else ())
    params = [p for n, p in policy.named_parameters() if not n.startswith(frozen)]
    if cfg.freeze_embedder or not args.embedder_lr:
        opt = torch.optim.Adam(params, lr=args.lr)
    else:   # a fine-tuned embedder at its own learning rate (step_lr scales each group's base_lr)
        emb = [p for n, p in policy.named_parameters() if n.startswith("patch_emb.")]
        rest = [p for n, p in policy.named_parameters() if not n.startswith(("seg_net.", "patch_emb."))]
        opt = torch.optim.Adam([{"params": rest, "base_lr": args.lr},
                                {"params": emb, "lr": args.embedder_lr, "base_lr": args.embedder_lr}], lr=args.lr)
    critic = copt = None
    if args.baseline == "value":
        if not cfg.use_lstm:
            raise ValueError("--baseline value reads the LSTM's state: not with --no-lstm")
        critic = ValueBaseline(cfg.hidden, args.max_moves).to(dev)
        copt = torch.optim.Adam(critic.parameters(), lr=args.lr)
    gen = torch.Generator().manual_seed(args.seed)

    # Environments over the training and validation areas, and their embeddings.
    def env_for(split):
        data = load_split(ds, split, with_masks=masks)
        bank = patch_bank(data.areas, grid, cfg.off_area_fill).to(dev)
        mbank = patch_bank(data.masks, grid, (0.0,)).to(dev) if masks else None
        return data, BatchedEnv(bank, grid, args.max_moves, args.reward, mbank)

    train_data, train_env = env_for("train")
    val_data, val_env = env_for("val")
    if cfg.freeze_embedder:
        folder = None if args.cache_dir == "off" else Path(args.cache_dir or runs_dir() / "cache")
        train_embed = CachedEmbedder(cached_embeddings(policy, train_env.bank, train_env.mask_bank, 4, folder, progress))
        val_embed = CachedEmbedder(cached_embeddings(policy, val_env.bank, val_env.mask_bank, args.val_flips,
                                                     folder, progress))
    else:
        train_embed = val_embed = LiveEmbedder(policy, masks)
    games = GameSampler(grid, len(train_data.indices), args.difficulty)
    vgames = val_games(ds, val_data.indices, args.max_moves)

    meta = {"name": args.name, "dataset": ds.name, "dataset_hash": ds.hash, "split": "train",
            "command": command_line(), "train_args": asdict(args), "run": str(run.path),
            "preset": presets.record(args),
            "embedder": {k: emeta.get(k) for k in ("path", "dataset_hash", "command", "iter", "val_acc")}}
    if emeta.get("dataset_hash") != ds.hash:
        print(f"note: the embedder was trained on another dataset ({emeta.get('dataset')})")
    # the training numbers averaged since the last validation point (saved too: a run stopped
    # between two validation points logs the same averages when resumed)
    stats = {"loss": 0.0, "success": 0.0, "return": 0.0, "entropy": 0.0, "n": 0}
    if critic is not None:
        stats["value_loss"] = 0.0

    def extra_state():
        more = {} if critic is None else {"critic": critic.state_dict(), "critic_opt": copt.state_dict()}
        return {"stats": dict(stats), **more}

    book = Bookkeeper(run, "agent", cfg, policy, opt, gen, meta, model_key="policy", extra_state=extra_state)
    saved = book.resume(state)
    stats = {**stats, **saved.get("stats", {})}   # a state saved before they were: from the point it stopped
    if critic is not None and "critic" in saved:
        critic.load_state_dict(saved["critic"])
        copt.load_state_dict(saved["critic_opt"])

    def train_mode():
        policy.train()
        if policy.seg_net is not None:
            policy.seg_net.eval()   # the U-Net is never trained here: keep its BatchNorm statistics

    if book.it == 0:   # the untrained start, for the curve
        policy.eval()
        run.log({"iter": 0, **evaluate(policy, val_env, val_embed, vgames, args.val_flips), "wall_s": 0.0})
    with book.loop(args.iters, "train agent", progress):
        train_mode()
        while book.it < args.iters:
            book.stop_if_requested()
            step_lr(opt, args.lr, args.lr_drop, args.iters, book.it)
            area, start, goal, flip = games.sample(args.batch, gen)
            train_env.reset(area, start, goal, flip)
            ro = rollout(policy, train_env, train_embed, gen, hidden=critic is not None)
            valid = ro["valid"]
            n_moves = valid.sum()
            G = discounted_returns(ro["reward"], args.gamma)
            R, value_loss = G, None     # what is normalised: the returns, or G - V with the baseline
            if critic is not None:
                step_lr(copt, args.lr, args.lr_drop, args.iters, book.it)
                V = critic(ro["hidden"])
                value_loss = ((V - G) ** 2 * valid).sum() / n_moves
                R = G - V.detach()
            if args.norm_group == "none":
                A = R
            else:
                # each move's group: its game's initial distance, or the distance left where it was chosen
                group = train_env.difficulty if args.norm_group == "initial" else ro["dist"]
                if args.norm_cap:
                    group = group.clamp(max=args.norm_cap)   # distances >= cap: one group (original code: 6)
                A = normalise_returns(R, valid, group)
            loss = -(ro["logp"] * A * valid).sum() / n_moves
            if args.entropy:
                loss = loss - args.entropy * (ro["entropy"] * valid).sum() / n_moves
            opt.zero_grad()
            if value_loss is not None:
                copt.zero_grad()
                (loss + value_loss).backward()     # (disjoint parameters: the critic's input is detached)
                copt.step()
                stats["value_loss"] += value_loss.item()
            else:
                loss.backward()
            opt.step()
            book.step()
            stats["loss"] += loss.item()
            stats["success"] += float(ro["success"].float().mean())
            stats["return"] += float(G[:, 0].mean())
            stats["entropy"] += float((ro["entropy"].detach() * valid).sum() / n_moves)
            stats["n"] += 1
            if book.due(args.val_every):
                policy.eval()
                v = evaluate(policy, val_env, val_embed, vgames, args.val_flips)
                train_mode()
                n = max(stats.pop("n"), 1)
                averages = {f"train_{k}": round(s / n, 4) for k, s in stats.items()}
                stats = {k: 0.0 for k in stats} | {"n": 0}
                if hasattr(policy, "residual_w"):    # --residual-weight learnt: how far it trusts l
                    averages["residual_w"] = round(policy.residual_w.item(), 4)
                # best.pt by success over the val games under val_flips flip codes (less noisy)
                book.validated(averages, v, score=v.get("val_success_flips", v["val_success"]))
                book.bar.set_postfix(train=f"{averages['train_success']:.2f}", val=f"{v['val_success']:.3f}")
            if book.due(args.save_every):
                book.save_state()
    return book.finish(args.out)
