"""The work's figures, drawn with matplotlib's object API (no pyplot state: safe in the web app).

- `difficulty_figure`: success % per difficulty for every agent, with Wilson 95% intervals;
- `paths_figure`: several agents' paths over the same areas, a grid of games;
- `first_step_figure`: first-move probabilities from a fixed start versus the goal's position
  (one 5x5 map per move, laid out like a compass) and versus the goal's distance.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from model.env.grid import ACTION_NAMES, ACTIONS, Grid
from model.env.gym_env import render_game
from model.io import atomic_write_bytes

# Path colours: none of them the start's green or the goal's red.
PALETTE = ("#1f77b4", "#ff7f0e", "#9467bd", "#17becf", "#e377c2", "#bcbd22", "#8c564b", "#7f7f7f",
           "#000000", "#aec7e8")
MARKERS = ("o", "s", "^", "D")   # a second round of colours gets another marker
ARROWS = ("↑", "↗", "→", "↘", "↓", "↙", "←", "↖")


def save(fig: Figure, path: Path, dpi: int = 110) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    atomic_write_bytes(path, buf.getvalue())
    return Path(path)


def _label(r: dict, both_modes: bool) -> str:
    if r["play"] == "stochastic":
        return f"{r['agent']} (sampled, {r['seeds']} seeds)"
    return f"{r['agent']} (argmax)" if both_modes else r["agent"]


# -- success per difficulty -------------------------------------------------------------------

def difficulty_figure(report: dict, T: int, out: Path, agents: list[str] | None = None, play: str = "any") -> Path:
    rows = [r for r in report["results"] if r["T"] == T and (agents is None or r["agent"] in agents)
            and (play == "any" or r["play"] == play)]
    if not rows:
        raise ValueError(f"no results at T={T}" + (f" for {', '.join(agents)}" if agents else "") + " in the report")
    both = len({r["play"] for r in rows}) > 1
    ds = sorted({int(d) for r in rows for d in r["summary"]["by_difficulty"]})
    fig = Figure(figsize=(7.5, 4.8))
    ax = fig.subplots()
    width = 0.8 / len(rows)
    for i, r in enumerate(rows):
        by = r["summary"]["by_difficulty"]
        x = np.array([d for d in ds if str(d) in by], float)
        y = np.array([by[str(int(d))]["success_pct"] for d in x])
        lo = np.array([by[str(int(d))]["success_ci95"][0] for d in x])
        hi = np.array([by[str(int(d))]["success_ci95"][1] for d in x])
        xs = x + (i - (len(rows) - 1) / 2) * width * 0.35   # a small dodge so the intervals do not overlap
        ax.errorbar(xs, y, yerr=[y - lo, hi - y], marker=MARKERS[(i // len(PALETTE)) % len(MARKERS)], ms=5,
                    capsize=3, lw=1.8,
                    color=PALETTE[i % len(PALETTE)], ls="--" if r["play"] == "stochastic" else "-",
                    label=_label(r, both))
    ax.set_xticks(ds, [f"{d}" for d in ds])
    ax.set_xlabel("difficulty: Chebyshev distance from start to goal")
    ax.set_ylabel("success %")
    ax.set_ylim(0, 103)
    ax.grid(alpha=0.3)
    cfg = report.get("config", {})
    # the counts of the first row (the humans in a study report), as they are: equal or not
    by0 = rows[0]["summary"]["by_difficulty"]
    counts = [by0[str(d)]["games"] // max(rows[0]["seeds"], 1) if str(d) in by0 else 0 for d in ds]
    games = (f"{counts[0]} games per difficulty" if len(set(counts)) == 1
             else "games per difficulty: " + ", ".join(f"d{d} {n}" for d, n in zip(ds, counts)))
    ax.set_title(f"Success per difficulty: {cfg.get('dataset', '?')} {cfg.get('split', '')} split, T = {T}\n"
                 f"({games}; bars: Wilson 95% intervals)", fontsize=10)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    return save(fig, out)


# -- paths over the area ----------------------------------------------------------------------

def _centre(grid: Grid, cell, scale: int) -> tuple[float, float]:
    """Pixel centre of a cell in `render_game`'s picture (which has a one-cell margin)."""
    top, left, h, w = grid.box(tuple(cell))
    m = grid.stride
    return (left + m + w / 2) * scale, (top + m + h / 2) * scale


def paths_figure(dataset, keys: list[str], by_agent: dict[str, dict], out: Path, cols: int = 4,
                 scale: int = 2) -> Path:
    """One panel per game: the area, start (green) and goal (red) boxes, and each agent's path
    (a coloured line through the visited cells; the end is a dot on success, a cross on failure)."""
    if not keys:
        raise ValueError("no games to draw")
    grid = dataset.grid
    labels = list(by_agent)
    cols = max(1, min(cols, len(keys)))
    rows = (len(keys) + cols - 1) // cols
    fig = Figure(figsize=(3.4 * cols, 3.8 * rows + 0.9), layout="constrained")
    axes = np.atleast_1d(fig.subplots(rows, cols, squeeze=False)).ravel()
    jitter = np.linspace(-1, 1, len(labels)) * (3.0 * scale if len(labels) > 1 else 0)
    for ax, key in zip(axes, keys):
        g = by_agent[labels[0]][key].game
        area = dataset.areas[dataset.index_of(g.area_id)]
        img = render_game(area, grid, [g.start], g.goal, scale=scale)
        ax.imshow(img, extent=(0, img.shape[1], img.shape[0], 0))
        pts_all = []
        solved = 0
        for i, label in enumerate(labels):
            t = by_agent[label][key]
            cells = [t.game.start] + [s.to_cell for s in t.steps]
            pts = np.array([_centre(grid, c, scale) for c in cells]) + jitter[i]
            pts_all.append(pts)
            colour = PALETTE[i % len(PALETTE)]
            ax.plot(pts[:, 0], pts[:, 1], "-", color=colour, lw=2, alpha=0.9, solid_capstyle="round")
            ax.plot(pts[1:-1, 0], pts[1:-1, 1], "o", color=colour, ms=3)
            ax.plot(pts[-1, 0], pts[-1, 1], "o" if t.success else "X", color=colour, ms=9 if t.success else 10,
                    mec="white", mew=1.2, clip_on=True)
            solved += t.success
        # the area with two cells of margin at most: a path that wanders further leaves the view
        pts = np.concatenate(pts_all)
        far = grid.stride * scale
        ax.set_xlim(max(-far, min(0, pts[:, 0].min() - far / 2)), min(img.shape[1] + far, max(img.shape[1], pts[:, 0].max() + far / 2)))
        ax.set_ylim(min(img.shape[0] + far, max(img.shape[0], pts[:, 1].max() + far / 2)), max(-far, min(0, pts[:, 1].min() - far / 2)))
        ax.set_facecolor((40 / 255,) * 3)
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(f"{g.area_id}\nd = {g.difficulty}: start {g.start} → goal {g.goal}; "
                     f"solved by {solved}/{len(labels)}", fontsize=7.5)
    for ax in axes[len(keys):]:
        ax.axis("off")
    handles = [Line2D([], [], color=PALETTE[i % len(PALETTE)], lw=2.5, label=lab) for i, lab in enumerate(labels)]
    handles += [Line2D([], [], ls="", marker="s", mfc="none", mec="#28c850", mew=2, ms=11, label="start"),
                Line2D([], [], ls="", marker="s", mfc="none", mec="#e62828", mew=2, ms=11, label="goal"),
                Line2D([], [], ls="", marker="o", color="gray", ms=8, label="end: reached the goal"),
                Line2D([], [], ls="", marker="X", color="gray", ms=9, label="end: out of moves")]
    fig.legend(handles=handles, loc="outside lower center", ncol=min(len(handles), 5), fontsize=8, frameon=False)
    fig.suptitle(f"Agents' paths on {dataset.name}, T = {by_agent[labels[0]][keys[0]].game.max_moves} "
                 f"({len(keys)} games; grey margin: off the area, shown up to two cells out)", fontsize=11)
    return save(fig, out)


# -- first-move probabilities -----------------------------------------------------------------

def first_step_figure(fsp, grid: Grid, start, out: Path, title: str = "") -> Path:
    """Left: a compass of 5x5 maps, one per move, each cell coloured by the mean probability of
    that first move when the goal is there; centre of the compass: the most likely move per goal.
    Right: the mean first-move distribution per goal distance."""
    mean = fsp.mean
    fig = Figure(figsize=(14, 7))
    gs = fig.add_gridspec(3, 6, width_ratios=[1, 1, 1, 0.07, 0.45, 2.0], wspace=0.3, hspace=0.55)
    # compass position of each action (row, col in the 3x3 layout): up at the top, clockwise
    where = {a: (1 + dr, 1 + dc) for a, (dr, dc) in enumerate(ACTIONS)}
    vmax = max(0.5, float(mean.max()))
    im = None
    for a, (r, c) in where.items():
        ax = fig.add_subplot(gs[r, c])
        m = np.full((grid.rows, grid.cols), np.nan)
        for j, goal in enumerate(fsp.goals):
            m[goal] = mean[j, a]
        im = ax.imshow(m, cmap="viridis", vmin=0, vmax=vmax)
        ax.add_patch(_cell_box(start, "#28c850"))
        ax.set_title(f"{a} {ACTION_NAMES[a]} {ARROWS[a]}", fontsize=9)
        ax.set_xticks(range(grid.cols))
        ax.set_yticks(range(grid.rows))
        ax.tick_params(labelsize=6)
    ax = fig.add_subplot(gs[1, 1])
    ax.set_facecolor("white")
    ax.imshow(np.ones((grid.rows, grid.cols, 3)), extent=(-0.5, grid.cols - 0.5, grid.rows - 0.5, -0.5))
    for j, goal in enumerate(fsp.goals):
        a = int(np.argmax(mean[j]))
        ax.text(goal[1], goal[0], ARROWS[a], ha="center", va="center", fontsize=12,
                color="#1f77b4" if _towards(start, goal, a) else "#d62728")
    ax.add_patch(_cell_box(start, "#28c850"))
    ax.text(start[1], start[0], "S", ha="center", va="center", fontsize=10, color="#28c850", weight="bold")
    ax.set_title("most likely move\nper goal cell", fontsize=9)
    ax.set_xlabel("goal column", fontsize=7, labelpad=1)
    ax.set_ylabel("goal row", fontsize=7, labelpad=1)
    ax.set_xticks(range(grid.cols))
    ax.set_yticks(range(grid.rows))
    ax.tick_params(labelsize=6)
    ax.set_xlim(-0.5, grid.cols - 0.5)
    ax.set_ylim(grid.rows - 0.5, -0.5)
    cax = fig.add_subplot(gs[:, 3])
    fig.colorbar(im, cax=cax, label="mean probability of the move (over areas)")

    ax = fig.add_subplot(gs[:, 5])
    by_d = fsp.by_distance()
    w = 0.8 / len(by_d)
    for i, (d, p) in enumerate(by_d.items()):
        ax.bar(np.arange(8) + (i - (len(by_d) - 1) / 2) * w, p, w, label=f"goal at distance {d}",
               color=("#9ecae1", "#4292c6", "#2171b5", "#08306b", "#041a3b")[i % 5])
    ax.set_xticks(range(8), [f"{ARROWS[a]} {a} {ACTION_NAMES[a]}" for a in range(8)], fontsize=8, rotation=35,
                  ha="right", rotation_mode="anchor")
    ax.set_ylabel("mean probability of the first move")
    ax.set_xlabel("first move")
    ax.set_ylim(0, 1)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"by goal distance (start {tuple(start)})", fontsize=10)
    fig.suptitle((title or f"{fsp.agent}: first move") + "\ncompass: one map per move, a cell = the goal's "
                 "position; green box: the start. Arrows: blue = a move towards the goal, red = not",
                 fontsize=10)
    return save(fig, out)


def _cell_box(cell, colour):
    from matplotlib.patches import Rectangle

    return Rectangle((cell[1] - 0.5, cell[0] - 0.5), 1, 1, fill=False, ec=colour, lw=2.5)


def _towards(start, goal, a: int) -> bool:
    """Does move `a` bring the start closer to the goal (Chebyshev)?"""
    from model.env.grid import chebyshev, move

    return chebyshev(move(tuple(start), a), tuple(goal)) < chebyshev(tuple(start), tuple(goal))
