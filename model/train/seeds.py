"""Several seeds of one training as parallel processes: `airloc train KIND ... --seeds 0-4 --jobs 2`.

Seed k is an ordinary `airloc train KIND` run of the same command line with `--seed k`, in a
process of its own (at most --jobs at a time), and everything that names the run gets the seed:

    run folder   <run>-seed<k>     (<run>: --run, or the trainer's default, e.g. runs/agent-dubai-airloc)
    --out FILE   FILE-seed<k>.pt   (my.pt -> my-seed0.pt, my-seed1.pt, ...)
    --name NAME  NAME-seed<k>      (the agent's name in evaluation tables)

Beside them, <run>-seeds/ holds each seed's console output (seed<k>.log) and summary.json. While
the seeds run, one line per seed and validation point says where it is; at the end a table gives
each seed's best validation score and the mean +- sd (sample sd, n - 1) and median over seeds (the
median seed: the middle one by score; for an even count the lower of the two middle ones).

`--resume` goes on with every seed that did not finish: a seed with a state.pt resumes from it
(the run that was not interrupted, bit for bit: tests/model/test_train_seeds.py), a seed that never
saved a state starts again from scratch, and a seed whose final.pt has reached --iters (and whose
--out exists) is skipped. Settings that differ from a seed's run are refused before anything
starts, as for one run. Ctrl-C stops every running seed at its next iteration (each saves its
state); a second Ctrl-C stops them at once.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from model.train.cli import from_values, to_argv
from model.train.runs import run_folder, settings_diff

POLL_S = 0.5


def parse_seeds(text: str) -> list[int]:
    """"0-4" -> [0, 1, 2, 3, 4]; "0,2,5-6" -> [0, 2, 5, 6]; duplicates dropped, order kept."""
    out: list[int] = []
    for part in str(text).replace(" ", "").split(","):
        if not part:
            continue
        lo, sep, hi = part.partition("-")
        try:
            a, b = int(lo), int(hi) if sep else int(lo)
        except ValueError:
            raise ValueError(f"--seeds {text!r}: give seeds as 0-4 or 0,2,5 (non-negative integers)") from None
        if a < 0 or b < a:
            raise ValueError(f"--seeds {text!r}: {part!r} is not a range of non-negative seeds")
        out += [k for k in range(a, b + 1) if k not in out]
    if not out:
        raise ValueError(f"--seeds {text!r}: no seeds")
    return out


def score_key(kind: str, record: dict) -> str | None:
    """The validation number a trainer keeps its best checkpoint by, as found in `record`."""
    keys = {"agent": ("val_success_flips", "val_success"), "embedder": ("val_acc",), "global": ("val_acc",),
            "unet": ("val_iou",)}.get(kind, ())
    return next((k for k in keys if k in record), None)


def base_run(kind: str, args) -> Path:
    """The run folder one run of `args` would use (its --run, or the trainer's default)."""
    if args.run:
        return Path(args.run)
    from model.data.dataset import PreparedDataset
    from model.paths import resolve_dataset

    return run_folder(kind, args, PreparedDataset.open(resolve_dataset(args.dataset)).name)


def seed_path(path: str | Path, seed: int) -> Path:
    """my.pt -> my-seed3.pt; runs/x -> runs/x-seed3."""
    p = Path(path)
    return p.with_name(f"{p.stem}-seed{seed}{p.suffix}") if p.suffix else p.with_name(f"{p.name}-seed{seed}")


@dataclass
class SeedRun:
    seed: int
    args: object                 # the seed's Args
    argv: list[str]              # `airloc train KIND` + these = the seed's run
    run: Path
    out: Path | None
    log: Path
    mode: str = "start"          # start | resume | restart (nothing resumable: from scratch) | finished
    proc: subprocess.Popen | None = None
    rc: int | None = None
    started: float = 0.0
    lines: int = 0               # log.jsonl records already reported
    best: float | None = None
    extra: dict = field(default_factory=dict)


def _finished(sr: SeedRun) -> bool:
    final = sr.run / "final.pt"
    if not final.exists() or (sr.out is not None and not sr.out.exists()):
        return False
    from model import checkpoint

    try:
        return checkpoint.load(final)["meta"].get("iter", -1) >= sr.args.iters
    except checkpoint.CheckpointError:
        return False


def plan(kind: str, cls, explicit: dict, seeds: list[int], resume: bool, overwrite: bool) -> tuple[Path, list[SeedRun]]:
    """Each seed's Args, command line, folder and what to do with it; refuses (before anything
    runs) runs that exist without --resume/--overwrite and resumes with other settings."""
    if "seed" in explicit:
        raise ValueError("give --seed or --seeds, not both")
    if resume and overwrite:
        raise ValueError("give --resume or --overwrite, not both")
    names = {f.name for f in dataclasses.fields(cls)}
    base = base_run(kind, from_values(cls, {**explicit, "seed": seeds[0]}))
    folder = base.with_name(base.name + "-seeds")
    runs, taken = [], []
    for k in seeds:
        values = {**explicit, "seed": k, "run": str(seed_path(base, k))}
        if explicit.get("out"):
            values["out"] = str(seed_path(explicit["out"], k))
        if "name" in names:
            values["name"] = f"{from_values(cls, explicit).name}-seed{k}"
        args = from_values(cls, values)
        sr = SeedRun(k, args, to_argv(cls, values), Path(args.run), Path(args.out) if args.out else None,
                     folder / f"seed{k}.log")
        exists = sr.run.exists() and any(sr.run.iterdir())
        if overwrite:
            sr.mode = "restart"
        elif resume and exists:
            if (sr.run / "args.json").exists():
                diff = settings_diff(sr.run, args)
                if diff:
                    raise ValueError(f"{sr.run} was started with other settings ({', '.join(diff)}); resume it "
                                     f"with the same ones, or start new runs with --run")
            sr.mode = "finished" if _finished(sr) else "resume" if (sr.run / "state.pt").exists() else "restart"
        elif exists:
            taken.append(str(sr.run))
        runs.append(sr)
    if taken:
        raise FileExistsError(f"{', '.join(taken)} already hold runs: continue them with --resume (unfinished seeds go "
                              f"on, finished ones are skipped), replace them with --overwrite, or name others with --run")
    return folder, runs


def _command(kind: str, sr: SeedRun) -> list[str]:
    flag = {"resume": ["--resume"], "restart": ["--overwrite"]}.get(sr.mode, [])
    return [sys.executable, "-m", "app.cli", "train", kind, *sr.argv, "--quiet", *flag]


def _say(msg: str) -> None:
    print(msg, flush=True)


def _elapsed(sr: SeedRun) -> str:
    s = time.perf_counter() - sr.started
    return f"{s / 60:.1f} min" if s >= 60 else f"{s:.0f} s"


def _report_progress(kind: str, sr: SeedRun) -> None:
    """One line per new validation point in the seed's log.jsonl."""
    p = sr.run / "log.jsonl"
    try:
        lines = [ln for ln in p.read_text().splitlines() if ln.strip()] if p.exists() else []
    except OSError:
        return
    if len(lines) < sr.lines:     # a resumed run cut its log back to its state: what is left was reported
        sr.lines = len(lines)
    for ln in lines[sr.lines:]:
        try:
            rec = json.loads(ln)
        except json.JSONDecodeError:
            return                # being written: read it at the next poll
        sr.lines += 1
        key = score_key(kind, rec)
        val = rec.get(key) if key else None
        if val is not None:
            sr.best = val if sr.best is None else max(sr.best, val)
        shown = f"  {key} {val:.4f} (best {sr.best:.4f})" if val is not None else ""
        _say(f"seed {sr.seed}: iter {rec.get('iter', '?')}/{sr.args.iters}{shown}  {_elapsed(sr)}")


def _start(kind: str, sr: SeedRun, env: dict) -> None:
    sr.log.parent.mkdir(parents=True, exist_ok=True)
    cmd = _command(kind, sr)
    with open(sr.log, "a") as fh:
        fh.write(f"\n$ {' '.join(cmd)}\n")
        fh.flush()
        # a session of its own: Ctrl-C reaches the parent only, which passes one SIGINT on (so each
        # seed saves its state); a terminal's SIGINT to the whole group would count as two
        sr.proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, env=env, start_new_session=True)
    sr.started = time.perf_counter()
    how = {"resume": " (resuming)", "restart": " (from scratch)"}.get(sr.mode, "")
    _say(f"seed {sr.seed}: started{how}, pid {sr.proc.pid}, run {sr.run}, output {sr.log}")


def _interrupt(running: list[SeedRun]) -> None:
    for sr in running:
        if sr.proc is not None and sr.proc.poll() is None:
            try:
                sr.proc.send_signal(signal.SIGINT)
            except ProcessLookupError:
                pass


def _tail(path: Path, n: int = 12) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-n:])
    except OSError:
        return ""


def summarize(kind: str, runs: list[SeedRun]) -> dict:
    """Each seed's best validation score (from its best.pt), the mean +- sd and the median seed."""
    from model import checkpoint

    rows = []
    for sr in runs:
        row = {"seed": sr.seed, "status": ("finished before" if sr.mode == "finished" else "done" if sr.rc == 0
                                           else "interrupted" if sr.rc == 130 else f"failed (exit {sr.rc})"
                                           if sr.rc is not None else "not run"),
               "run": str(sr.run), "out": str(sr.out) if sr.out else None, "log": str(sr.log)}
        best = sr.run / "best.pt"
        if row["status"] in ("done", "finished before") and best.exists():
            meta = checkpoint.load(best)["meta"]
            key = score_key(kind, meta)
            row.update({"score_key": key, "score": meta.get(key), "best_iter": meta.get("iter")})
            row.update({k: meta[k] for k in ("val_success", "val_success_flips", "val_acc", "val_iou") if k in meta})
            final = sr.run / "final.pt"
            if final.exists():
                row["wall_s"] = checkpoint.load(final)["meta"].get("wall_s")
        rows.append(row)
    scored = [r for r in rows if r.get("score") is not None]
    out = {"kind": kind, "seeds": rows, "n": len(scored)}
    if scored:
        values = [r["score"] for r in scored]
        by_score = sorted(scored, key=lambda r: (r["score"], r["seed"]))
        median = by_score[(len(by_score) - 1) // 2]
        out.update({"score_key": scored[0]["score_key"], "mean": statistics.fmean(values),
                    "sd": statistics.stdev(values) if len(values) > 1 else 0.0,
                    "median": statistics.median(values), "median_seed": median["seed"],
                    "median_seed_score": median["score"]})
    return out


def format_summary(s: dict) -> str:
    key = s.get("score_key") or "score"
    lines = [f"| seed | status | best iter | {key} |", "|---:|:---|---:|---:|"]
    for r in s["seeds"]:
        sc = f"{r['score']:.4f}" if r.get("score") is not None else "-"
        lines.append(f"| {r['seed']} | {r['status']} | {r.get('best_iter', '-')} | {sc} |")
    if s["n"]:
        lines.append(f"{key} over {s['n']} seed(s): mean {s['mean']:.4f} +- {s['sd']:.4f} (sd), median "
                     f"{s['median']:.4f}; median seed: {s['median_seed']} ({s['median_seed_score']:.4f})")
    return "\n".join(lines)


def run_seeds(kind: str, cls, explicit: dict, seeds: list[int], jobs: int = 1, resume: bool = False,
              overwrite: bool = False) -> int:
    """Train every seed (see the module docstring); 0 when all of them finished, 1 when one failed,
    130 when interrupted."""
    if jobs < 1:
        raise ValueError("--jobs must be at least 1")
    folder, runs = plan(kind, cls, explicit, seeds, resume, overwrite)
    from model.device import resolve

    resolve(runs[0].args.device)   # a device that cannot be used: say so once, here
    todo = [sr for sr in runs if sr.mode != "finished"]
    for sr in runs:
        if sr.mode == "finished":
            _say(f"seed {sr.seed}: finished before ({sr.run}), skipped")
    threads = runs[0].args.threads
    cores = os.cpu_count() or 1
    if min(jobs, len(todo)) * threads > cores:
        _say(f"note: {min(jobs, len(todo))} jobs x {threads} thread(s) on {cores} cores; they will share them")
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    queue, running, interrupted = list(todo), [], 0
    while queue or running:
        try:
            while queue and len(running) < jobs and not interrupted:
                sr = queue.pop(0)
                _start(kind, sr, env)
                running.append(sr)
            if interrupted and not running:
                break
            time.sleep(POLL_S)
            for sr in list(running):
                _report_progress(kind, sr)
                rc = sr.proc.poll()
                if rc is None:
                    continue
                sr.rc = rc
                running.remove(sr)
                _report_progress(kind, sr)
                if rc == 0:
                    _say(f"seed {sr.seed}: done in {_elapsed(sr)}" + (f", best {sr.best:.4f}" if sr.best is not None else ""))
                elif not interrupted:
                    _say(f"seed {sr.seed}: FAILED (exit {rc}); its output, {sr.log}, ends:\n{_tail(sr.log)}")
            if interrupted and not running:
                break
        except KeyboardInterrupt:
            interrupted += 1
            _interrupt(running)
            _say("interrupted: every running seed saves its state and stops (Ctrl-C again: stop at once)"
                 if interrupted == 1 else "stopping at once")
    summary = summarize(kind, runs)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    _say(format_summary(summary))
    _say(f"summary: {folder / 'summary.json'}")
    if interrupted:
        _say("continue with the same command and --resume (finished seeds are skipped)")
        return 130
    return 0 if all(sr.rc == 0 for sr in todo) else 1
