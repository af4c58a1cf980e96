"""`airloc results PAGE.md ...`: regenerate the tables of a results page from evaluation outputs.

A results page (docs/results/*.md) holds its prose by hand and its tables as generated blocks:

    <!-- airloc results: KIND DIR [agents=A,B,...] [T=10] [reference=NAME] -->
    | ... the table, rewritten by `airloc results` ... |
    <!-- /airloc results -->

DIR is an `airloc eval` output folder (relative to the directory the command runs in, the
repository root for the pages here): its `dense.json` (a `--protocol dense` folder) or its
`eval.json` (a fixed-list folder). KIND is the table (model/eval/tables.py):

    summary      dense.json: fixed and dense success, CIs, step ratios, paired difference agent − reference
    difficulty   dense.json: success per difficulty, fixed and dense; eval.json: per difficulty and play mode
    play         eval.json: argmax beside sampled play (the agents evaluated both ways)
    main         eval.json: the full fixed-list table
    pairs        dense.json: every agent against `reference` (the dense report's paired table)
    seeds        dense.json: the members of `group=` (an agent's training seeds), their mean ± sd and
                 median, each one's dense difference against `reference`
    grids        dense.json of several folders, DIR = DIR1,DIR2,...: one row per folder (one grid
                 each), `group=`'s mean ± sd and median against `reference`, `agents=` beside them

`agents=` picks and orders the rows (default: all; for `grids`, the extra columns), `T=` one move
budget, `group=` a `--group` row of the report. Everything outside the
blocks is left as it is. `--check` changes nothing and fails when a page is not what its
outputs give (the page's numbers are then not the folder's).
"""

from __future__ import annotations

import json
import re
import shlex
from pathlib import Path

from model.eval import tables

BLOCK = re.compile(r"(?P<open><!-- airloc results: (?P<spec>.*?) -->\n)(?P<body>.*?)"
                   r"(?P<close><!-- /airloc results -->)", re.S)
KINDS = ("summary", "difficulty", "play", "main", "pairs", "seeds", "grids")


def _load(folder: Path, want: str) -> dict:
    p = folder / want
    if not p.exists():
        raise FileNotFoundError(f"{p} not found: run the `airloc eval` command written beside the table first")
    return json.loads(p.read_text())


def parse_spec(spec: str) -> tuple[str, Path, dict[str, str]]:
    words = shlex.split(spec)
    if len(words) < 2 or words[0] not in KINDS:
        raise ValueError(f"results block {spec!r}: write KIND DIR [key=value ...], KIND one of {', '.join(KINDS)}")
    opts = {}
    for w in words[2:]:
        k, sep, v = w.partition("=")
        if not sep or k not in ("agents", "T", "reference", "group"):
            raise ValueError(f"results block {spec!r}: unknown option {w!r} "
                             f"(agents=A,B,... T=N reference=NAME group=NAME)")
        opts[k] = v
    return words[0], Path(words[1]), opts


def render_block(spec: str, root: Path = Path(".")) -> str:
    """The Markdown table one block's spec stands for."""
    kind, folder, o = parse_spec(spec)
    agents = [a for a in o["agents"].split(",") if a] if "agents" in o else None
    T = int(o["T"]) if "T" in o else None
    if kind in ("seeds", "grids") and "group" not in o:
        raise ValueError(f"results block {spec!r}: {kind} needs group=NAME (a --group of the dense report)")
    if kind == "grids":
        if "reference" not in o:
            raise ValueError(f"results block {spec!r}: grids needs reference=NAME")
        folders = [Path(f) if Path(f).is_absolute() else root / f for f in str(folder).split(",") if f]
        reps = [_load(f, "dense.json") for f in folders]
        return "\n".join(tables.grids_table(reps, o["group"], o["reference"], agents)) + "\n"
    folder = folder if folder.is_absolute() else root / folder
    dense = (folder / "dense.json").exists()
    if kind == "seeds":
        lines = tables.dense_seeds_table(_load(folder, "dense.json"), o["group"], o.get("reference"), T)
    elif kind == "summary":
        lines = tables.dense_summary_table(_load(folder, "dense.json"), o.get("reference"), agents, T)
    elif kind == "pairs":
        rep = _load(folder, "dense.json")
        ref = o.get("reference") or rep["config"].get("reference")
        rep = {**rep, "pairs": [p for p in rep["pairs"] if T is None or p["T"] == T]}
        lines = tables.dense_pairs_table(rep, ref)
    elif kind == "difficulty" and dense:
        lines = tables.dense_difficulty_table(_load(folder, "dense.json"), agents, T)
    elif kind == "difficulty":
        rep = _load(folder, "eval.json")
        lines = tables.difficulty_table(tables._pick(rep["results"], agents, T))
    elif kind == "play":
        lines = tables.play_table(_load(folder, "eval.json"), agents, T)
    else:
        rep = _load(folder, "eval.json")
        lines = tables.main_table(tables._pick(rep["results"], agents, T))
    return "\n".join(lines) + "\n"


def render_page(text: str, root: Path = Path(".")) -> tuple[str, int]:
    """The page with every block regenerated, and how many blocks it has."""
    n = 0

    def one(m: re.Match) -> str:
        nonlocal n
        n += 1
        return m["open"] + render_block(m["spec"], root) + m["close"]

    return BLOCK.sub(one, text), n


def update_pages(pages: list[Path], check: bool = False, root: Path = Path(".")) -> list[Path]:
    """Regenerate each page in place (or, with `check`, only compare); the pages that differ(ed)."""
    changed = []
    for page in pages:
        old = Path(page).read_text()
        new, n = render_page(old, root)
        if n == 0:
            raise ValueError(f"{page}: no `<!-- airloc results: ... -->` blocks to regenerate")
        if new != old:
            changed.append(Path(page))
            if not check:
                Path(page).write_text(new)
    return changed
