"""Markdown tables of an evaluation report (the thesis's table, and success per difficulty)."""

from __future__ import annotations

DASH = "–"


def _f(v, digits: int) -> str:
    return DASH if v is None else f"{v:.{digits}f}"


def play_label(r: dict) -> str:
    if r["play"] == "deterministic":
        return "argmax"
    if r["play"] == "group":
        return f"mean of {len(r.get('modes') or [])}"
    sd = r.get("success_sd_over_seeds")
    return f"sampled, {r['seeds']} seed{'s' * (r['seeds'] != 1)}" + (f" (sd {sd:.1f})" if sd is not None else "")


def _table(header: list[str], rows: list[list[str]], align: list[str]) -> list[str]:
    out = ["| " + " | ".join(header) + " |",
           "|" + "|".join(":---" if a == "l" else "---:" for a in align) + "|"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return out


def main_table(results: list[dict]) -> list[str]:
    rows = []
    for r in results:
        s = r["summary"]
        ci = s["success_ci95"]
        games = f"{s['games'] // r['seeds']} × {r['seeds']}" if r["seeds"] else str(s["games"])
        rows.append([r["agent"], play_label(r), str(r["T"]), games, _f(s["success_pct"], 1),
                     f"{ci[0]:.1f}–{ci[1]:.1f}" if ci else DASH, _f(s["step_ratio"], 2),
                     _f(s.get("moves_per_distance"), 2), _f(s["steps"], 2),
                     _f(s["residual_distance"], 2), _f(s["ms_per_action"], 2)])
    return _table(["Agent", "Play", "T", "Games", "Success %", "95% CI", "Step ratio", "Moves per distance", "Steps",
                   "Residual dist.", "ms / action"], rows, ["l", "l"] + ["r"] * 9)


def difficulty_table(results: list[dict]) -> list[str]:
    ds = sorted({int(d) for r in results for d in r["summary"]["by_difficulty"]})
    rows = []
    for r in results:
        by = r["summary"]["by_difficulty"]
        rows.append([r["agent"], play_label(r), str(r["T"])]
                    + [_f(by[str(d)]["success_pct"], 1) if str(d) in by else DASH for d in ds])
    return _table(["Agent", "Play", "T"] + [f"d = {d}" for d in ds], rows, ["l", "l"] + ["r"] * (1 + len(ds)))


def markdown_report(report: dict) -> str:
    cfg = report.get("config", {})
    results = report["results"]
    games = {r["T"]: r["summary"]["games"] for r in results if r["play"] == "deterministic"}
    lines = [f"# Evaluation: {cfg.get('dataset', '?')} ({cfg.get('split', '?')} split)", "",
             f"Dataset hash `{str(cfg.get('dataset_hash', ''))[:16]}`. "
             "Success % with its Wilson 95% interval; step ratio over successful games only (Chebyshev "
             "distance / moves, in (0, 1], 1 = a shortest path; none for the Global baseline's jump); moves per "
             "distance is its inverse view over the same games (moves / distance, mean of the per-game ratios); "
             "steps (moves) over all games; residual distance (Chebyshev, final cell to goal) over failed games "
             "only; time per action is the agent's wall time to choose a move. "
             "Sampled rows pool all their seeds (games × seeds); sd is the standard deviation of success % over seeds.", ""]
    if games:
        lines += [f"Games per deterministic run: " + ", ".join(f"{n} at T = {T}" for T, n in sorted(games.items())), ""]
    lines += ["## Results", ""] + main_table(results) + ["", "## Success % per difficulty (Chebyshev distance)", ""]
    lines += difficulty_table(results)
    return "\n".join(lines) + "\n"


# -- the dense protocol's report (model/eval/dense.py) -------------------------------------------------

def _ci_pct(ci, signed: bool = False) -> str:
    if not ci:
        return DASH
    if signed or ci[0] < 0:
        return f"{ci[0]:+.1f} to {ci[1]:+.1f}"
    return f"{ci[0]:.1f}–{ci[1]:.1f}"


def _ci2(ci) -> str:
    return f"{ci[0]:.2f}–{ci[1]:.2f}" if ci else DASH


def _p(p) -> str:
    return DASH if p is None else (f"{p:.3f}" if p >= 0.001 else f"{p:.1e}")


def _dense_play(r: dict) -> str:
    if r["play"] == "deterministic":
        return "argmax"
    if r["play"] == "group":
        g = r.get("group") or {}
        sd = [f"{w} sd {g[k]:.1f}" for w, k in (("dense", "dense_sd"), ("fixed", "fixed_sd")) if g.get(k) is not None]
        return f"mean of {len(r['modes'])}: {', '.join(r['modes'])}" + (f" ({'; '.join(sd)})" if sd else "")
    return "sampled, " + ", ".join(r["modes"])


def dense_main_table(rep: dict) -> list[str]:
    rows = []
    for r in rep["results"]:
        d, f = r["dense"], r["fixed"]
        s = d["summary"]
        fs = f["summary"] if f else None
        rows.append([r["agent"], _dense_play(r), str(r["T"]),
                     str(fs["games"] // max(1, len(r["modes"]) if r["play"] != "deterministic" else 1)) if fs else DASH, _f(fs["success_pct"] if fs else None, 1),
                     _ci_pct(fs["success_ci95"]) if fs and r["play"] != "group" else DASH,
                     str(d["games"]), _f(d["success_pct"], 1), _ci_pct(d["success_ci95_source_images"]),
                     _ci_pct(d["success_ci95_areas"]), _f(d["step_ratio"], 2), _ci2(d["step_ratio_ci95_source_images"]),
                     _f(s["steps"], 2), _f(s["residual_distance"], 2), _f(s["ms_per_action"], 2),
                     _f(r.get("wall_s"), 0)])
    return _table(["Agent", "Play", "T", "Fixed games", "Fixed success %", "95% CI (Wilson)", "Dense games",
                   "Dense success %", "95% CI (source images)", "95% CI (areas)", "Step ratio", "95% CI (source images)",
                   "Steps", "Residual dist.", "ms / action", "Run s"], rows, ["l", "l"] + ["r"] * 14)


def _oriented(p: dict, first: str) -> dict:
    """A pair row as `first` minus the other agent."""
    if p["a"] == first:
        return p
    neg = lambda ci: None if ci is None else (-ci[1], -ci[0])  # noqa: E731
    d = p["dense"]
    q = {"a": p["b"], "b": p["a"], "T": p["T"],
         "dense": {**d, "difference_pct": -d["difference_pct"], "ci95_source_images": neg(d["ci95_source_images"]),
                   "ci95_areas": neg(d["ci95_areas"])}, "fixed": None}
    if p["fixed"]:
        f = p["fixed"]
        q["fixed"] = {**f, "difference_pct": -f["difference_pct"], "a_only": f["b_only"], "b_only": f["a_only"]}
    return q


def _pair_row(p: dict, with_a: bool) -> list[str]:
    d, f = p["dense"], p["fixed"]
    return (([p["a"]] if with_a else []) + [p["b"], str(p["T"]), _f(d["difference_pct"], 1),
            _ci_pct(d["ci95_source_images"], True), _ci_pct(d["ci95_areas"], True)]
            + ([_f(f["difference_pct"], 1)] + ([str(f["a_only"]), str(f["b_only"]), _p(f["p_value"])]
                                                 if f.get("p_value") is not None else [DASH] * 3) if f
               else [DASH] * 4))


def dense_pairs_table(rep: dict, reference: str | None = None) -> list[str]:
    """Every pair (A − B), or, with `reference`, the reference against every other agent."""
    pairs = rep["pairs"]
    if reference is not None:
        rows = [_pair_row(_oriented(p, reference), False) for p in pairs if reference in (p["a"], p["b"])]
        return _table(["Agent", "T", f"Dense: {reference} − agent (pp)", "95% CI (source images)", "95% CI (areas)",
                       f"Fixed: {reference} − agent (pp)", f"only {reference}", "only agent", "McNemar p"],
                      rows, ["l"] + ["r"] * 8)
    rows = [_pair_row(p, True) for p in pairs]
    return _table(["A", "B", "T", "Dense: A − B (pp)", "95% CI (source images)", "95% CI (areas)", "Fixed: A − B (pp)",
                   "only A", "only B", "McNemar p"], rows, ["l", "l"] + ["r"] * 8)


def dense_markdown(rep: dict) -> str:
    cfg = rep["config"]
    bs = cfg.get("bootstrap", {}).get("source_images", {})
    k = cfg["pairs_per_difficulty"]
    which = "every start/goal pair at each difficulty" if k is None else \
        f"{k} start/goal pairs per difficulty per area (drawn with seed {cfg['pair_seed']})"
    games = ", ".join(f"{n} at T = {T}" for T, n in cfg["games_per_run"].items())
    lines = [f"# Dense evaluation: {cfg['dataset']} ({cfg['split']} split)", "",
             f"Dataset hash `{str(cfg['dataset_hash'])[:16]}`: {cfg['areas']} areas from {cfg['source_images']} source "
             f"images. Dense protocol: {which}, each played under the {len(cfg['symmetries'])} symmetries of the area "
             f"(4 quarter turns, with and without a mirror; area, mask and cells transformed together); "
             f"games per run: {games}; every agent plays the same games. Fixed: the dataset's fixed list "
             f"({cfg['fixed_games_per_run']} games), the comparable-with-the-work table.", "",
             f"Intervals on the dense games: cluster bootstrap ({bs.get('resamples', '?')} resamples, seed "
             f"{bs.get('seed', '?')}, percentile) over the {cfg['source_images']} source images (areas cut from one "
             "image share its content), and over areas for comparison; the same resamples for every agent, so "
             "differences are paired. Step ratio: Chebyshev distance / moves over successful walking games, in (0, 1]. "
             "McNemar: exact two-sided test of the discordant fixed-list games (a sampled agent: its first seed).", "",
             "## Success and step ratio", ""] + dense_main_table(rep)
    ref = cfg.get("reference")
    if ref and any(ref in (p["a"], p["b"]) for p in rep["pairs"]):
        lines += ["", f"## Paired differences in success against {ref}", ""] + dense_pairs_table(rep, ref)
    if rep["pairs"]:
        lines += ["", "## Every pair: paired difference in success", ""] + dense_pairs_table(rep)
    per_d = [{"agent": r["agent"], "T": r["T"], "play": r["play"], "modes": r["modes"],
              "summary": r["dense"]["summary"], "seeds": len(r["modes"]) if r["play"] == "stochastic" else 0}
             for r in rep["results"]]
    if per_d:
        lines += ["", "## Dense success % per difficulty (Chebyshev distance)", ""] + difficulty_table(per_d)
    return "\n".join(lines) + "\n"


# -- compact tables for the results pages (`airloc results`, model/eval/results.py) ---------------------

def _pick(rows: list[dict], agents: list[str] | None, T: int | None) -> list[dict]:
    """The rows of `agents` (in that order; all when None) at move budget T (all when None)."""
    rows = [r for r in rows if T is None or r["T"] == T]
    if agents is None:
        return rows
    known = {r["agent"] for r in rows}
    missing = [a for a in agents if a not in known]
    if missing:
        raise ValueError(f"no results for {', '.join(missing)}" + (f" at T = {T}" if T is not None else "")
                         + f" (there are: {', '.join(sorted(known)) or 'none'})")
    rank = {a: i for i, a in enumerate(agents)}
    return sorted((r for r in rows if r["agent"] in rank), key=lambda r: (r["T"], rank[r["agent"]]))


def dense_summary_table(rep: dict, reference: str | None = None, agents: list[str] | None = None,
                        T: int | None = None) -> list[str]:
    """One row per agent: fixed list (success, Wilson CI, step ratio), dense games (success and step
    ratio with cluster-bootstrap CIs over source images) and the paired difference agent − reference
    (dense, with its interval; fixed, with McNemar's p where both play one outcome per game)."""
    ref = reference or rep["config"].get("reference")
    pairs = {(p["a"], p["b"], p["T"]): p for p in rep["pairs"]}
    rows = []
    for r in _pick(rep["results"], agents, T):
        d, f = r["dense"], r["fixed"]
        fs = f["summary"] if f else None
        diff = [DASH] * 4
        if r["agent"] == ref:
            diff = ["reference", DASH, DASH, DASH]
        else:
            p = pairs.get((r["agent"], ref, r["T"])) or pairs.get((ref, r["agent"], r["T"]))
            if p is not None:
                p = _oriented(p, r["agent"])
                pf = p["fixed"]
                diff = [f"{p['dense']['difference_pct'] + 0.0:+.1f}", _ci_pct(p["dense"]["ci95_source_images"], True),
                        f"{pf['difference_pct'] + 0.0:+.1f}" if pf else DASH,
                        _p(pf.get("p_value")) if pf else DASH]
        rows.append([r["agent"], _dense_play(r) if r["play"] != "deterministic" else "argmax", str(r["T"]),
                     _f(fs["success_pct"] if fs else None, 1),
                     _ci_pct(fs["success_ci95"]) if fs and r["play"] != "group" else DASH,
                     _f(fs["step_ratio"] if fs else None, 2),
                     _f(d["success_pct"], 1), _ci_pct(d["success_ci95_source_images"]), _f(d["step_ratio"], 2)] + diff)
    return _table(["Agent", "Play", "T", "Fixed success %", "95% CI (Wilson)", "Fixed step ratio", "Dense success %",
                   "95% CI (source images)", "Dense step ratio", f"Dense: agent − {ref} (pp)", "95% CI (source images)",
                   f"Fixed: agent − {ref} (pp)", "McNemar p"], rows, ["l", "l"] + ["r"] * 11)


def dense_difficulty_table(rep: dict, agents: list[str] | None = None, T: int | None = None) -> list[str]:
    """Success % per difficulty on the fixed list and on the dense games, side by side."""
    rows, ds = [], None
    for r in _pick(rep["results"], agents, T):
        by_d = r["dense"]["summary"]["by_difficulty"]
        by_f = r["fixed"]["summary"]["by_difficulty"] if r["fixed"] else {}
        ds = ds or sorted(int(k) for k in by_d)
        rows.append([r["agent"], str(r["T"])]
                    + [_f(by_f[str(k)]["success_pct"], 1) if str(k) in by_f else DASH for k in ds]
                    + [_f(by_d[str(k)]["success_pct"], 1) if str(k) in by_d else DASH for k in ds])
    ds = ds or [1, 2, 3, 4]
    return _table(["Agent", "T"] + [f"fixed d = {k}" for k in ds] + [f"dense d = {k}" for k in ds], rows,
                  ["l"] + ["r"] * (1 + 2 * len(ds)))


def play_table(report: dict, agents: list[str] | None = None, T: int | None = None) -> list[str]:
    """Argmax beside sampled play for each agent (an `airloc eval` report holding both modes)."""
    by: dict[tuple[str, int], dict[str, dict]] = {}
    order: list[tuple[str, int]] = []
    for r in _pick(report["results"], agents, T):
        key = (r["agent"], r["T"])
        if key not in by:
            by[key] = {}
            order.append(key)
        by[key][r["play"]] = r
    if agents is None:
        order.sort(key=lambda k: k[1])

    def cells(r):
        if r is None:
            return [DASH] * 5
        s = r["summary"]
        ci = s["success_ci95"]
        label = "" if r["play"] == "deterministic" else (
            f" ± {r['success_sd_over_seeds']:.1f}" if r.get("success_sd_over_seeds") is not None else "")
        return [_f(s["success_pct"], 1) + label, f"{ci[0]:.1f}–{ci[1]:.1f}" if ci else DASH, _f(s["step_ratio"], 2),
                _f(s["steps"], 2), str(r["seeds"]) if r["play"] == "stochastic" else DASH]
    rows = []
    for name, t in order:
        a, s = by[name, t].get("deterministic"), by[name, t].get("stochastic")
        rows.append([name, str(t)] + cells(a)[:4] + [cells(s)[4]] + cells(s)[:4])
    return _table(["Agent", "T", "Argmax success %", "95% CI", "Step ratio", "Steps", "Sampled seeds",
                   "Sampled success % ± sd over seeds", "95% CI (pooled games)", "Step ratio", "Steps"],
                  rows, ["l"] + ["r"] * 10)


# -- training seeds and grids (`airloc results` kinds `seeds` and `grids`) ---------------------------------

def _row(rep: dict, agent: str, T: int | None) -> dict:
    rows = _pick(rep["results"], [agent], T)
    if len(rows) != 1:
        raise ValueError(f"{agent} has {len(rows)} rows in the report" + ("" if T is None else f" at T = {T}")
                         + ": give T=")
    return rows[0]


def _pair(rep: dict, a: str, b: str, T: int) -> dict | None:
    """The pair (a, b) at T, as a − b; None when the report does not pair them."""
    for p in rep["pairs"]:
        if p["T"] == T and {p["a"], p["b"]} == {a, b}:
            return _oriented(p, a)
    return None


def _mean_sd(values: list[float], digits: int) -> str:
    import statistics

    if not values:
        return DASH
    sd = statistics.stdev(values) if len(values) > 1 else 0.0
    return f"{statistics.fmean(values):.{digits}f} ± {sd:.{digits}f}"


def _median_member(names: list[str], values: list[float]) -> str:
    """The median of the members' values and which member(s) it is ("between" for an even count)."""
    order = sorted(range(len(values)), key=lambda i: values[i])
    n = len(order)
    if n % 2:
        v = values[order[n // 2]]
        who = [names[i] for i in range(n) if f"{values[i]:.1f}" == f"{v:.1f}"]
        return f"{v:.1f} ({' = '.join(who)})"
    lo, hi = order[n // 2 - 1], order[n // 2]
    return f"{(values[lo] + values[hi]) / 2:.1f} (between {names[lo]} and {names[hi]})"


def _group_parts(rep: dict, group: str, T: int | None) -> tuple[dict, list[dict], list[str], list[float], list[float]]:
    """The group's row, its members' rows, their names and their fixed and dense success %."""
    g = _row(rep, group, T)
    if g["play"] != "group":
        raise ValueError(f"{group} is not a --group row of the report")
    members = [_row(rep, m, g["T"]) for m in g["group"]["members"]]
    return (g, members, [m["agent"] for m in members], [m["fixed"]["summary"]["success_pct"] for m in members],
            [m["dense"]["success_pct"] for m in members])


def _diff_cells(rep: dict, a: str, b: str | None, T: int) -> list[str]:
    p = _pair(rep, a, b, T) if b else None
    if p is None:
        return [DASH, DASH]
    return [f"{p['dense']['difference_pct'] + 0.0:+.1f}", _ci_pct(p["dense"]["ci95_source_images"], True)]


def dense_seeds_table(rep: dict, group: str, reference: str | None = None, T: int | None = None) -> list[str]:
    """A --group's members (an agent's training seeds) one per row, then their mean ± sd (sd over the
    members; the dense interval is the group row's, the per-game mean over the members) and the
    median member, on the fixed list and on the dense games; with `reference`, each one's paired
    dense difference against it."""
    g, members, names, fixed, dense = _group_parts(rep, group, T)
    T = g["T"]
    rows = [[m["agent"], _f(m["fixed"]["summary"]["success_pct"], 1), _f(m["fixed"]["summary"]["step_ratio"], 2),
             _f(m["dense"]["success_pct"], 1), _f(m["dense"]["step_ratio"], 2)]
            + _diff_cells(rep, m["agent"], reference, T)
            for m in members]
    rows.append([f"**mean ± sd over the {len(members)}**", f"**{_mean_sd(fixed, 1)}**",
                 _mean_sd([m["fixed"]["summary"]["step_ratio"] for m in members], 2),
                 f"**{_mean_sd(dense, 1)}** ({_ci_pct(g['dense']['success_ci95_source_images'])})",
                 _mean_sd([m["dense"]["step_ratio"] for m in members], 2)] + _diff_cells(rep, group, reference, T))
    rows.append(["median", _median_member(names, fixed), "", _median_member(names, dense), "", "", ""])
    ref = reference or "reference"
    return _table([f"{group} (T = {T})", "Fixed success %", "Fixed step ratio",
                   "Dense success % (95% CI, source images)", "Dense step ratio", f"Dense − {ref} (pp)",
                   "95% CI (source images)"], rows, ["l"] + ["r"] * 6)


def grids_table(reps: list[dict], group: str, reference: str, agents: list[str] | None = None) -> list[str]:
    """One row per dense report (one grid each, at its own T): the group's mean ± sd and median
    member, the reference agent, the paired dense difference group − reference, and other agents'
    fixed / dense success ("not run" where a report lacks one)."""
    agents = agents or []
    rows = []
    for rep in reps:
        g, _, names, fixed, dense = _group_parts(rep, group, None)
        T, cfg = g["T"], rep["config"]
        n = max(int(k) for k in g["dense"]["summary"]["by_difficulty"]) + 1
        r = _row(rep, reference, T)
        others = []
        for a in agents:
            o = [x for x in rep["results"] if x["agent"] == a and x["T"] == T]
            others.append(f"{_f(o[0]['fixed']['summary']['success_pct'], 1)} / {_f(o[0]['dense']['success_pct'], 1)}"
                          if o else "not run")
        rows.append([f"{n} x {n}", str(T), f"{cfg['areas']} ({cfg['source_images']})",
                     f"{cfg['fixed_games_per_run']} / {cfg['games_per_run'][str(T)]}",
                     _mean_sd(fixed, 1), _median_member(names, fixed),
                     f"{_mean_sd(dense, 1)} ({_ci_pct(g['dense']['success_ci95_source_images'])})",
                     _median_member(names, dense), _f(g["dense"]["step_ratio"], 2),
                     _f(r["fixed"]["summary"]["success_pct"], 1),
                     f"{_f(r['dense']['success_pct'], 1)} ({_ci_pct(r['dense']['success_ci95_source_images'])})",
                     _f(r["dense"]["step_ratio"], 2)] + _diff_cells(rep, group, reference, T) + others)
    return _table(["Grid", "T", "Test areas (source images)", "Fixed / dense games", f"{group}: fixed % (mean ± sd)",
                   "median seed, fixed", "dense % (95% CI)", "median seed, dense", "dense step ratio",
                   f"{reference}: fixed %", "dense % (95% CI)", "dense step ratio",
                   f"Dense: {group} − {reference} (pp)", "95% CI (source images)"]
                  + [f"{a}: fixed / dense %" for a in agents], rows, ["l"] + ["r"] * (13 + len(agents)))
