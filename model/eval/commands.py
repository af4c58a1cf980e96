"""`airloc eval` (agents on the fixed game lists, or the dense protocol), `airloc results` (the results
pages' tables from those outputs) and `airloc inspect` (what the work's figures show)."""

from __future__ import annotations

import argparse
import json
import sys
from contextlib import contextmanager
from pathlib import Path

from model.paths import resolve_dataset, runs_dir


def _threads(n: int) -> None:
    import torch

    torch.set_num_threads(n)   # timings per action are for this many cores (1 by default)


@contextmanager
def _device(name: str):
    """Agents built inside play on `name` (--device; model/device.py): refused at once, with the
    reason, when it cannot be used."""
    from model.agents import registry

    before = registry._default_device
    registry.set_default_device(name)
    try:
        yield
    finally:
        registry.set_default_device(before)


def cmd_eval(a: argparse.Namespace) -> int:
    if a.list:
        return _eval(a)
    with _device(a.device):
        return _eval(a)


def _eval(a: argparse.Namespace) -> int:
    if a.list:
        from model.agents.registry import committed_checkpoints, offered_specs

        for e in committed_checkpoints():
            print(f"{e.path}: {e.kind} checkpoint" + (f" (dataset {e.dataset})" if e.dataset else ""))
        print("agent specs on offer:")
        for s in offered_specs():
            print(f"  {s}")
        return 0
    if not a.dataset or not a.agents:
        raise ValueError("give a DATASET and --agents SPEC [SPEC ...] (or --list to see the agents on offer)")
    from model.data.dataset import PreparedDataset
    from model.eval.evaluate import EvalOptions, evaluate
    from model.eval.tables import markdown_report

    _threads(a.threads)
    ds = PreparedDataset.open(resolve_dataset(a.dataset))
    if a.protocol == "dense":
        return _eval_dense(a, ds)
    if a.pairs_per_difficulty is not None:
        raise ValueError("--pairs-per-difficulty belongs to --protocol dense")
    out = Path(a.out) if a.out else runs_dir() / "eval" / f"{ds.name}-{a.split}"
    opts = EvalOptions(split=a.split, max_moves=tuple(a.T), stochastic=a.stochastic,
                       seeds=5 if a.seeds is None else a.seeds, overwrite=a.overwrite, progress=not a.quiet,
                       jobs=a.jobs)
    report = evaluate(ds, a.agents, out, opts)
    if a.json:
        print(json.dumps(report, indent=1))
    else:
        print(markdown_report(report))
        print(f"written to {out} (eval.json, results.md, trajectories/)", file=sys.stderr)
    return 0


def _groups(values: list[str] | None) -> tuple:
    out = []
    for v in values or []:
        name, sep, members = v.partition("=")
        names = tuple(m for m in members.split(",") if m)
        if not sep or not name or len(names) < 2:
            raise ValueError(f"--group {v!r}: give NAME=AGENT,AGENT[,...] (agent names, at least two)")
        out.append((name, names))
    return tuple(out)


def _eval_dense(a: argparse.Namespace, ds) -> int:
    import time

    from model.eval.dense import DenseOptions, evaluate_dense
    from model.eval.tables import dense_markdown

    k = a.pairs_per_difficulty
    out = Path(a.out) if a.out else runs_dir() / "eval" / (f"{ds.name}-{a.split}-dense" + (f"-k{k}" if k else ""))
    opts = DenseOptions(split=a.split, max_moves=tuple(a.T), per_difficulty=k, pair_seed=a.pair_seed,
                        stochastic=a.stochastic, seeds=1 if a.seeds is None else a.seeds, resamples=a.resamples,
                        bootstrap_seed=a.bootstrap_seed, reference=a.reference, groups=_groups(a.group),
                        overwrite=a.overwrite, progress=not a.quiet, jobs=a.jobs)
    t0 = time.perf_counter()
    report = evaluate_dense(ds, a.agents, out, opts)
    if a.json:
        print(json.dumps(report, indent=1))
    else:
        print(dense_markdown(report))
    print(f"written to {out} (dense.json, dense.md, dense/, fixed/) in {time.perf_counter() - t0:.0f} s",
          file=sys.stderr)
    return 0


def cmd_paths(a: argparse.Namespace) -> int:
    from model.eval.inspect import load_eval_games, pick_games
    from model.eval.plots import paths_figure

    ds, by_agent = load_eval_games(Path(a.eval_dir), a.T, a.agents, a.dataset)
    keys = pick_games(by_agent, a.games, a.difficulty, a.key, a.seed)
    out = Path(a.out) if a.out else Path(a.eval_dir) / f"paths-T{a.T}.png"
    paths_figure(ds, keys, by_agent, out, cols=a.cols)
    print(f"{len(keys)} games, {len(by_agent)} agents -> {out}")
    return 0


def cmd_recovery(a: argparse.Namespace) -> int:
    from model.eval.inspect import load_eval_games, recovery

    _, by_agent = load_eval_games(Path(a.eval_dir), a.T, a.agents, a.dataset)
    rows = recovery(by_agent, a.difficulty)
    pct = lambda x: "–" if x is None else f"{x:.1f}"  # noqa: E731
    print("| Agent | d | Games | Good first move % | Success % | Success after a good first move % "
          "| Success after another first move % |")
    print("|:---|---:|---:|---:|---:|---:|---:|")
    for r in sorted(rows, key=lambda r: r.difficulty):
        print(f"| {r.agent} | {r.difficulty} | {r.games} | {r.good_first_pct:.1f} | {r.success_pct:.1f} "
              f"| {pct(r.after_good_pct)} | {pct(r.after_other_pct)} |")
    return 0


def cmd_gate(a: argparse.Namespace) -> int:
    from model.agents.registry import build
    from model.data.dataset import PreparedDataset
    from model.eval.inspect import gate_sweep

    _threads(a.threads)
    ds = PreparedDataset.open(resolve_dataset(a.dataset))
    print("| Agent | Gate | Games | Moves gated % | Success % | " + " | ".join(f"d = {d} %" for d in
                                                                          range(1, ds.grid.max_distance + 1)) + " |")
    print("|:---|---:|---:|---:|---:|" + "---:|" * ds.grid.max_distance)
    for spec in a.agents:
        agent = build(spec, device="cpu")
        for r in gate_sweep(agent, ds, a.split, a.thresholds, a.T, a.pairs_per_difficulty, progress=not a.quiet):
            by_d = " | ".join(f"{100 * w / n:.1f}" for w, n in r.wins_by_difficulty.values())
            print(f"| {agent.name} | {'off' if r.threshold is None else r.threshold} | {r.games} | {r.gated_pct:.1f} "
                  f"| {r.success_pct:.1f} | {by_d} |", flush=True)
    return 0


def cmd_embedder(a: argparse.Namespace) -> int:
    from model.data.dataset import PreparedDataset
    from model.eval.inspect import embedder_accuracy

    _threads(a.threads)
    ds = PreparedDataset.open(resolve_dataset(a.dataset))
    print("| Embedder | Split | Pairs | " + " | ".join(f"{v} view{'s' if v > 1 else ''}" for v in a.views) + " |")
    print("|:---|:---|---:|" + "---:|" * len(a.views))
    for path in a.embedders:
        rows = embedder_accuracy(path, ds, a.splits, a.views)
        for split in a.splits:
            mine = [r for r in rows if r.split == split]
            print(f"| {path} | {split} | {mine[0].pairs} | " + " | ".join(f"{r.accuracy:.3f}" for r in mine) + " |",
                  flush=True)
    return 0


def cmd_first_step(a: argparse.Namespace) -> int:
    from model.agents.registry import build
    from model.data.dataset import PreparedDataset
    from model.eval.inspect import first_step_probs
    from model.eval.plots import first_step_figure

    _threads(a.threads)
    ds = PreparedDataset.open(resolve_dataset(a.dataset))
    agent = build(a.agent, device=a.device)
    start = tuple(a.start)
    probs = first_step_probs(agent, ds, a.split, start, progress=not a.quiet)
    out = Path(a.out) if a.out else runs_dir() / "inspect" / f"first-step-{agent.name}-{ds.name}-{a.split}.png"
    first_step_figure(probs, ds.grid, start, out, title=f"{agent.name}: first move from {start}, "
                                                         f"{ds.name} {a.split} ({probs.n_areas} areas)")
    if a.json:
        out.with_suffix(".json").write_text(json.dumps(probs.to_dict(), indent=1) + "\n")
    print(f"-> {out}")
    return 0


def cmd_difficulty(a: argparse.Namespace) -> int:
    from model.eval.plots import difficulty_figure

    report = json.loads((Path(a.eval_dir) / "eval.json").read_text()) if (Path(a.eval_dir) / "eval.json").exists() \
        else None
    if report is None:
        raise FileNotFoundError(f"{a.eval_dir}/eval.json not found: run `airloc eval ... --out {a.eval_dir}` first")
    out = Path(a.out) if a.out else Path(a.eval_dir) / f"success-by-difficulty-T{a.T}.png"
    difficulty_figure(report, a.T, out, agents=a.agents, play=a.play)
    print(f"-> {out}")
    return 0


def cmd_results(a: argparse.Namespace) -> int:
    from model.eval.results import update_pages

    pages = [Path(x) for x in a.pages]
    changed = update_pages(pages, check=a.check)
    for p in pages:
        state = ("differs from its evaluation outputs" if a.check else "regenerated") if p in changed else "up to date"
        print(f"{p}: {state}")
    return 1 if a.check and changed else 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="run agents on a dataset's fixed game lists; tables, JSON, trajectories",
                       description="Run agents on the fixed evaluation games of a prepared dataset split. "
                                   "Agent specs: privileged-random, local:EMBEDDER, privileged-local:EMBEDDER, "
                                   "airloc:AGENT, privileged-airloc:AGENT, global:GLOBAL, a checkpoint path, or all:DIR; "
                                   "add =NAME to name one. Runs already in --out are skipped.")
    p.add_argument("dataset", nargs="?", help="prepared dataset (name under datasets/ or path)")
    p.add_argument("--split", default="test", help="which split's fixed games (default test)")
    p.add_argument("--agents", nargs="+", metavar="SPEC", help="agents to evaluate")
    p.add_argument("--T", type=int, nargs="+", default=[10], help="move budgets T (default 10)")
    p.add_argument("--stochastic", action="store_true",
                   help="sample moves from each policy (seeded) instead of taking the argmax")
    p.add_argument("--seeds", type=int, default=None,
                   help="seeds per sampled agent (Privileged Random is always sampled; default 5, "
                        "with --protocol dense 1: every dense game has its own random stream)")
    p.add_argument("--protocol", choices=["fixed", "dense"], default="fixed",
                   help="fixed: the dataset's fixed game lists (default). dense: every start/goal pair (or "
                        "--pairs-per-difficulty K per difficulty per area) under the 8 symmetries of each area, "
                        "paired across agents, with cluster-bootstrap intervals over source images, plus the "
                        "fixed lists with McNemar's test for every agent pair (docs/evaluation.md)")
    p.add_argument("--pairs-per-difficulty", type=int, metavar="K",
                   help="dense: K start/goal pairs per difficulty per area, drawn with --pair-seed (default: all)")
    p.add_argument("--pair-seed", type=int, default=0, help="dense: the seed that draws the K pairs (default 0)")
    p.add_argument("--resamples", type=int, default=2000, help="dense: bootstrap resamples (default 2000)")
    p.add_argument("--bootstrap-seed", type=int, default=0, help="dense: bootstrap seed (default 0)")
    p.add_argument("--group", action="append", metavar="NAME=A,B,...",
                   help="dense: also report the mean of these agents as one row, e.g. one agent's training seeds "
                        "(success per game averaged over them; with the sd over them), paired with every other agent")
    p.add_argument("--reference", metavar="NAME",
                   help="dense: the agent every other is compared with in the first paired table (default: first)")
    p.add_argument("--out", help="output folder (default runs/eval/<dataset>-<split>)")
    p.add_argument("--overwrite", action="store_true", help="redo runs already in --out")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1: timings are per core)")
    p.add_argument("--jobs", type=int, default=1, metavar="N",
                   help="runs (agent x T x mode) played at once, each in a process of its own with --threads "
                        "threads (default 1). The games and results are the same; the timings per action are "
                        "those of N runs sharing the machine")
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], default="cpu",
                   help="where the AiRLoc agents play: cpu (default; the published numbers), cuda, or auto (cuda "
                        "when there is one). The Local and Global baselines play on the CPU")
    p.add_argument("--list", action="store_true", help="list committed checkpoints and agent specs, then exit")
    p.add_argument("--json", action="store_true", help="print eval.json instead of the Markdown table")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("results", help="regenerate the tables of results pages from their eval folders",
                       description="Rewrite every `<!-- airloc results: KIND DIR [agents=..] [T=..] "
                                   "[reference=..] -->` block of the given Markdown pages from DIR's eval.json / dense.json "
                                   "(model/eval/results.py). Run from the repository root.")
    p.add_argument("pages", nargs="+", metavar="PAGE", help="Markdown pages, e.g. docs/results/ablations-val.md")
    p.add_argument("--check", action="store_true", help="change nothing; exit 1 if a page differs from its outputs")
    p.set_defaults(func=cmd_results)

    p = sub.add_parser("inspect", help="draw trajectories, first-step probabilities, success per difficulty")
    isub = p.add_subparsers(dest="inspect_cmd", required=True)

    q = isub.add_parser("paths", help="agents' paths over the area, a grid of games, from an eval folder")
    q.add_argument("eval_dir", help="output folder of `airloc eval`")
    q.add_argument("--T", type=int, default=10)
    q.add_argument("--agents", nargs="+", metavar="NAME", help="agent names to draw (default: all)")
    q.add_argument("--games", type=int, default=8, help="how many games (default 8, one difficulty after another)")
    q.add_argument("--difficulty", type=int, nargs="+", help="only games at these Chebyshev distances")
    q.add_argument("--key", nargs="+", help="exact game keys to draw (as in the trajectories)")
    q.add_argument("--seed", type=int, default=0, help="which games are picked (default 0)")
    q.add_argument("--cols", type=int, default=4, help="games per row")
    q.add_argument("--dataset", help="the dataset, if it moved since the evaluation")
    q.add_argument("--out", help="PNG path (default <eval_dir>/paths-T<T>.png)")
    q.set_defaults(func=cmd_paths)

    q = isub.add_parser("recovery", help="per difficulty: how often the first move is good, and the success "
                                         "after a good and after another first move (a Markdown table)")
    q.add_argument("eval_dir", help="output folder of `airloc eval` (for --protocol dense, its dense/ folder)")
    q.add_argument("--T", type=int, default=10)
    q.add_argument("--agents", nargs="+", metavar="NAME", help="agent names (default: all); games all of them played")
    q.add_argument("--difficulty", type=int, nargs="+", help="only games at these Chebyshev distances")
    q.add_argument("--dataset", help="the dataset, if it moved since the evaluation")
    q.set_defaults(func=cmd_recovery)

    q = isub.add_parser("gate", help="AiRLoc agents replayed on the dense games, taking the embedder's best "
                                     "direction wherever its probability reaches a threshold (a Markdown table)")
    q.add_argument("dataset", help="prepared dataset (name or path)")
    q.add_argument("--agents", nargs="+", required=True, metavar="SPEC", help="AiRLoc agent specs (airloc:CKPT)")
    q.add_argument("--thresholds", type=float, nargs="+", default=[0.5, 0.7, 0.9],
                   help="embedder probabilities at which the gate takes over (default 0.5 0.7 0.9); 'off' is always played")
    q.add_argument("--split", default="val", help="whose dense games (default val: a lever is chosen there)")
    q.add_argument("--T", type=int, default=10)
    q.add_argument("--pairs-per-difficulty", type=int, default=1, metavar="K",
                   help="K start/goal pairs per difficulty per area, as `airloc eval --protocol dense` (default 1)")
    q.add_argument("--threads", type=int, default=1)
    q.add_argument("--quiet", action="store_true")
    q.set_defaults(func=cmd_gate)

    q = isub.add_parser("embedder", help="an embedder's 8-way accuracy on every neighbour pair of a split, "
                                         "one view or its logits averaged over 4 or 8 symmetric views (a Markdown table)")
    q.add_argument("dataset", help="prepared dataset (name or path)")
    q.add_argument("--embedders", nargs="+", required=True, metavar="CKPT", help="embedder checkpoints")
    q.add_argument("--splits", nargs="+", default=["val"], help="splits (default val)")
    q.add_argument("--views", type=int, nargs="+", choices=[1, 4, 8], default=[1, 4, 8],
                   help="views averaged (default 1 4 8: the pair, the flips, every symmetry)")
    q.add_argument("--threads", type=int, default=1)
    q.set_defaults(func=cmd_embedder)

    q = isub.add_parser("first-step", help="first-move probabilities from a fixed start versus the goal's position")
    q.add_argument("dataset", help="prepared dataset (name or path)")
    q.add_argument("--agent", required=True, metavar="SPEC", help="a walking agent spec (see `airloc eval --list`)")
    q.add_argument("--split", default="test")
    q.add_argument("--start", type=int, nargs=2, default=[0, 0], metavar=("ROW", "COL"),
                   help="start cell (default the top-left corner 0 0)")
    q.add_argument("--out", help="PNG path")
    q.add_argument("--json", action="store_true", help="also write the probabilities beside the PNG")
    q.add_argument("--threads", type=int, default=1)
    q.add_argument("--device", choices=["auto", "cpu", "cuda"], default="cpu", help="where an AiRLoc agent plays")
    q.add_argument("--quiet", action="store_true")
    q.set_defaults(func=cmd_first_step)

    q = isub.add_parser("difficulty", help="success per difficulty for every agent of an eval folder")
    q.add_argument("eval_dir", help="output folder of `airloc eval`")
    q.add_argument("--T", type=int, default=10)
    q.add_argument("--agents", nargs="+", metavar="NAME", help="agent names to plot (default: all)")
    q.add_argument("--play", choices=["deterministic", "stochastic", "any"], default="any",
                   help="which play mode's rows (default any: both, labelled)")
    q.add_argument("--out", help="PNG path (default <eval_dir>/success-by-difficulty-T<T>.png)")
    q.set_defaults(func=cmd_difficulty)
