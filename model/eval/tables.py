"""Markdown tables of an evaluation report (the thesis's table, and success per difficulty)."""

from __future__ import annotations

DASH = "–"


def _f(v, digits: int) -> str:
    return DASH if v is None else f"{v:.{digits}f}"


def play_label(r: dict) -> str:
    if r["play"] == "deterministic":
        return "argmax"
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
                     f"{ci[0]:.1f}–{ci[1]:.1f}" if ci else DASH, _f(s["step_ratio"], 2), _f(s["steps"], 2),
                     _f(s["residual_distance"], 2), _f(s["ms_per_action"], 2)])
    return _table(["Agent", "Play", "T", "Games", "Success %", "95% CI", "Step ratio", "Steps", "Residual dist.",
                   "ms / action"], rows, ["l", "l"] + ["r"] * 8)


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
             "Success % with its Wilson 95% interval; step ratio over successful games only (moves / "
             "Chebyshev distance); steps over all games; residual distance (Chebyshev, final cell to goal) "
             "over failed games only; time per action is the agent's wall time to choose a move. "
             "Sampled rows pool all their seeds (games × seeds); sd is the standard deviation of success % over seeds.", ""]
    if games:
        lines += [f"Games per deterministic run: " + ", ".join(f"{n} at T = {T}" for T, n in sorted(games.items())), ""]
    lines += ["## Results", ""] + main_table(results) + ["", "## Success % per difficulty (Chebyshev distance)", ""]
    lines += difficulty_table(results)
    return "\n".join(lines) + "\n"
