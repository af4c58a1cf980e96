"""Humans against agents on the same games: the thesis's table, per-difficulty success, and
the paired tests. Every number comes from game records (`model.records.Trajectory`) through
`model.eval.metrics` (the evaluation's own definitions), so study and evaluation agree.

What counts: the scored games finished by the participants of the selection
(`app.services.population.Selection`: completed participants only by default; pilot runs and
withdrawn participants left out), practice games left out, and abandoned games (the player
left mid-game) left out of every rate unless asked for (then they count as failures); how many
were left out, and why, is reported beside the numbers (practice games: those of the selected
participants). The games are `app.services.records.human_plays` (the query the exports read
too) as game records; "time used" (s / game) is `Trajectory.time_used_s`, averaged by
`summarize` like every other number. Each human game is paired with the agent's game of the same key
(an agent plays a game once; a game played by two participants pairs twice with it).

- Success % with Wilson 95% intervals (`model.eval.metrics.wilson`, scipy's binomtest).
- McNemar's exact test per agent on the paired games: of the discordant pairs (b: only the
  human succeeded, c: only the agent), is b ~ Binomial(b + c, 1/2)? Two-sided p from
  `scipy.stats.binomtest(b, b + c, 0.5)`; p = 1 when there are no discordant pairs.
- Bootstrap 95% intervals that resample participants (with all their games):
  `scipy.stats.bootstrap`, percentile method, `n_resamples` resamples from a seeded
  `numpy.random.default_rng(seed)`, for each row's success % and for agent minus humans.
  Computed always, shown in the tables only from `MIN_BOOTSTRAP_PARTICIPANTS` participants
  on: with fewer, resampling a handful of people gives intervals narrower than Wilson's that
  mean little, and a small-sample note says so.
"""

from __future__ import annotations

import warnings
from collections import defaultdict
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
from scipy.stats import binomtest, bootstrap
from sqlalchemy.orm import Session

from app import models as m
from app.services import agent_games as ar
from app.services import population as pop
from app.services import records as rec
from app.services.records import trajectory
from app.services.studies import LoadedStudy
from model.eval.metrics import summarize
from model.records import Trajectory
from model.rules import ABANDONED

HUMANS = "humans"
MIN_BOOTSTRAP_PARTICIPANTS = 10     # fewer: the participant bootstrap is not shown, a small-sample note is


@dataclass
class HumanGame:
    participant: str          # external id
    play_id: int
    traj: Trajectory

    @property
    def time_used_s(self) -> float | None:
        return self.traj.time_used_s


@dataclass
class StudyData:
    study: LoadedStudy
    humans: list[HumanGame]
    agents: list[str]
    agent_games: dict[str, dict[str, Trajectory]]          # agent -> game key -> its game
    eval_keys: list[str]
    excluded: dict = field(default_factory=dict)
    selection: dict = field(default_factory=dict)       # who counts (population.Selection.to_dict())
    statuses: dict = field(default_factory=dict)        # every participant of the study by status
    abandoned_games: int = 0                            # abandoned scored games of the selected participants


def counted(t: Trajectory, include_abandoned: bool = False) -> bool:
    """Does a finished scored game count in the rates? An abandoned one only when asked for (as a
    failure); every other counts."""
    return t.result is not None or include_abandoned


def load(db: Session, study: LoadedStudy, selection: pop.Selection | None = None, now: datetime | None = None,
         include_abandoned: bool = False) -> StudyData:
    sel = selection or pop.Selection()
    kept, left = pop.selected(db, study, sel, now or datetime.now(timezone.utc))
    plays = db.scalars(rec.human_plays(study.id, kept).order_by(m.Play.id)).all()
    games = [HumanGame(p.actor, p.id, trajectory(p)) for p in plays]
    abandoned = [h for h in games if h.traj.outcome == ABANDONED]
    humans = [h for h in games if counted(h.traj, include_abandoned)]
    withdrawn = sum(x.base_status == pop.WITHDRAWN and not x.participant.pilot for x in left)
    practice = rec.count(db, rec.human_plays(study.id, kept, practice=rec.ONLY))
    unfinished = [x for x in left if not x.participant.pilot and x.base_status != pop.WITHDRAWN]
    unfinished_games = rec.count(db, rec.human_plays(study.id, unfinished)) if unfinished else 0
    eval_keys = [g.key for g in study.eval_list()]
    keys = set(eval_keys) | {h.traj.game.key for h in humans}
    names = ar.agent_names(db, study)
    agent_games = {n: {k: trajectory(p) for k, p in ar.stored_plays(db, n, keys).items()} for n in names}
    excluded = {"withdrawn_participants": withdrawn, "practice_games": practice,
                "pilot_participants": sum(x.participant.pilot for x in left),
                "not_completed_participants": len(unfinished), "not_completed_games": unfinished_games,
                "abandoned_games": 0 if include_abandoned else len(abandoned)}
    everyone = kept + left
    return StudyData(study, humans, names, agent_games, eval_keys, excluded,
                     {**sel.to_dict(), "include_abandoned": include_abandoned},
                     {st: sum(x.status == st for x in everyone) for st in pop.STATUSES}, len(abandoned))


# -- statistics ----------------------------------------------------------------------------------

def mcnemar(human: list[bool], agent: list[bool]) -> dict:
    """McNemar's exact test on paired outcomes (two-sided binomial test on the discordant pairs);
    p = 1 without discordant pairs, None without pairs."""
    h, a = np.asarray(human, bool), np.asarray(agent, bool)
    b, c = int(np.sum(h & ~a)), int(np.sum(~h & a))
    p = float(binomtest(b, b + c, 0.5).pvalue) if b + c else (1.0 if h.size else None)
    return {"pairs": int(h.size), "both": int(np.sum(h & a)), "human_only": b, "agent_only": c,
            "neither": int(np.sum(~h & ~a)), "p_value": p}


def cluster_bootstrap(groups: list[str], values: list[float], n_resamples: int, seed: int,
                      baseline: list[float] | None = None) -> tuple[float, float] | None:
    """95% percentile interval of 100 * mean(values) (minus that of `baseline`), resampling the
    groups (participants) with replacement: a resample takes each drawn participant's games whole."""
    if n_resamples < 1:
        return None
    order = sorted(set(groups))
    if len(order) < 2:
        return None
    idx = {g: i for i, g in enumerate(order)}
    n = np.zeros(len(order))
    s = np.zeros(len(order))
    base = np.zeros(len(order))
    for g, v, *b in zip(groups, values, *([baseline] if baseline is not None else [])):
        n[idx[g]] += 1
        s[idx[g]] += v
        if b:
            base[idx[g]] += b[0]

    def stat(i, axis=-1):
        i = np.asarray(i, dtype=int)
        return 100.0 * (s[i].sum(axis) - base[i].sum(axis)) / n[i].sum(axis)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")     # a degenerate resample distribution is a fine answer here
        res = bootstrap((np.arange(len(order)),), stat, vectorized=True, n_resamples=n_resamples,
                        method="percentile", confidence_level=0.95, rng=np.random.default_rng(seed))
    lo, hi = float(res.confidence_interval.low), float(res.confidence_interval.high)
    return (lo, hi) if np.isfinite(lo) and np.isfinite(hi) else None


def report(data: StudyData, n_resamples: int = 2000, seed: int = 0, now: datetime | None = None) -> dict:
    """The comparison as a JSON-able dict (what the page, the Markdown and the figures show)."""
    st = data.study
    humans = data.humans
    groups = [h.participant for h in humans]
    h_ok = [float(h.traj.success) for h in humans]
    h_sum = summarize([h.traj for h in humans])
    rows = [{"actor": HUMANS, "kind": "human", "participants": len(set(groups)),
             "summary": h_sum.to_dict(), "s_per_game": h_sum.time_used_s,
             "bootstrap_ci95": cluster_bootstrap(groups, h_ok, n_resamples, seed), "coverage": [len(humans), len(humans)]}]
    for name in data.agents:
        games = data.agent_games.get(name, {})
        pairs = [(h, games[h.traj.game.key]) for h in humans if h.traj.game.key in games]
        a_trajs = [a for _, a in pairs]
        pg = [h.participant for h, _ in pairs]
        a_ok = [float(a.success) for _, a in pairs]
        ph_ok = [float(h.traj.success) for h, _ in pairs]
        test = mcnemar([bool(x) for x in ph_ok], [bool(x) for x in a_ok])
        a_sum = summarize(a_trajs)
        rows.append({
            "actor": name, "kind": "agent", "coverage": [len(pairs), len(humans)],
            "summary": a_sum.to_dict(), "s_per_game": a_sum.time_used_s,
            "bootstrap_ci95": cluster_bootstrap(pg, a_ok, n_resamples, seed),
            "vs_humans": {**test,
                          "humans_success_pct": 100 * float(np.mean(ph_ok)) if ph_ok else None,
                          "agent_success_pct": 100 * float(np.mean(a_ok)) if a_ok else None,
                          "difference_pct": 100 * (float(np.mean(a_ok)) - float(np.mean(ph_ok))) if pairs else None,
                          "difference_bootstrap_ci95": cluster_bootstrap(pg, a_ok, n_resamples, seed, baseline=ph_ok)}})
    eval_rows = []
    for name in data.agents:
        games = data.agent_games.get(name, {})
        trajs = [games[k] for k in data.eval_keys if k in games]
        e_sum = summarize(trajs)
        eval_rows.append({"actor": name, "kind": "agent", "coverage": [len(trajs), len(data.eval_keys)],
                          "summary": e_sum.to_dict(), "s_per_game": e_sum.time_used_s})
    d = st.definition
    return {
        "study": {"id": st.id, "title": d.title, "dataset": st.dataset.name, "dataset_hash": st.dataset.hash,
                  "split": d.split, "T": d.games.max_moves, "time_limit_s": d.games.time_limit_s,
                  "agents": data.agents},
        "generated_at": (now.isoformat() if now else None),
        "selection": data.selection,
        "humans": {"participants": len(set(groups)), "games": len(humans), "excluded": data.excluded,
                   "abandoned_games": data.abandoned_games, "statuses": data.statuses},
        "small_sample": len(set(groups)) < MIN_BOOTSTRAP_PARTICIPANTS,
        "bootstrap": {"resamples": n_resamples, "seed": seed, "method": "percentile, resampling participants",
                      "confidence": 0.95, "shown": len(set(groups)) >= MIN_BOOTSTRAP_PARTICIPANTS,
                      "min_participants": MIN_BOOTSTRAP_PARTICIPANTS},
        "same_games": rows,
        "eval_list": {"games": len(data.eval_keys), "rows": eval_rows},
    }


# -- tables and figures ------------------------------------------------------------------------

DASH = "–"


def _f(v, digits: int = 1) -> str:
    return DASH if v is None else f"{v:.{digits}f}"


def _ci(ci) -> str:
    if not ci:
        return DASH
    return f"{ci[0]:.1f} to {ci[1]:.1f}" if ci[0] < 0 else f"{ci[0]:.1f}–{ci[1]:.1f}"


def _n(k: int, what: str) -> str:
    return f"{k} {what}{'s' * (k != 1)}"


def _p(p) -> str:
    return DASH if p is None else (f"{p:.3f}" if p >= 0.001 else f"{p:.1e}")


def _table(header: list[str], rows: list[list[str]], left: int = 1) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join([":---"] * left + ["---:"] * (len(header) - left)) + "|"]
    return out + ["| " + " | ".join(r) + " |" for r in rows]


def main_rows(rep: dict) -> list[list[str]]:
    out = []
    for r in rep["same_games"]:
        s = r["summary"]
        games = str(s["games"]) if r["kind"] == "human" or r["coverage"][0] == r["coverage"][1] \
            else f"{s['games']} of {r['coverage'][1]}"
        left = rep["humans"].get("excluded", {}).get("abandoned_games", 0)
        if r["kind"] == "human" and left:
            games += f" (+{left} abandoned, left out)"
        out.append([r["actor"], games, _f(s["success_pct"]), _ci(s["success_ci95"]), _ci(r["bootstrap_ci95"]),
                    _f(s["step_ratio"], 2), _f(s["steps"], 2), _f(s["residual_distance"], 2),
                    _f(s["ms_per_action"], 0 if r["kind"] == "human" else 2), _f(r["s_per_game"], 2)])
    return out


MAIN_HEADER = ["Actor", "Games", "Success %", "95% CI (Wilson)", "95% CI (bootstrap, participants)", "Step ratio",
               "Steps", "Residual dist.", "ms / action", "s / game"]
PAIRED_HEADER = ["Agent", "Pairs", "Both", "Humans only", "Agent only", "Neither", "Humans %", "Agent %",
                 "Agent − humans (pp)", "95% CI (bootstrap)", "McNemar p"]


def paired_rows(rep: dict) -> list[list[str]]:
    out = []
    for r in rep["same_games"][1:]:
        v = r["vs_humans"]
        out.append([r["actor"], str(v["pairs"]), str(v["both"]), str(v["human_only"]), str(v["agent_only"]),
                    str(v["neither"]), _f(v["humans_success_pct"]), _f(v["agent_success_pct"]),
                    _f(v["difference_pct"]), _ci(v["difference_bootstrap_ci95"]), _p(v["p_value"])])
    return out


def _without(header: list[str], rows: list[list[str]], drop: str) -> tuple[list[str], list[list[str]]]:
    i = header.index(drop)
    return header[:i] + header[i + 1:], [r[:i] + r[i + 1:] for r in rows]


def main_table(rep: dict) -> tuple[list[str], list[list[str]]]:
    """The main table as shown: the participant bootstrap only when it is meaningful."""
    if rep.get("bootstrap", {}).get("shown", True):
        return MAIN_HEADER, main_rows(rep)
    return _without(MAIN_HEADER, main_rows(rep), "95% CI (bootstrap, participants)")


def paired_table(rep: dict) -> tuple[list[str], list[list[str]]]:
    if rep.get("bootstrap", {}).get("shown", True):
        return PAIRED_HEADER, paired_rows(rep)
    return _without(PAIRED_HEADER, paired_rows(rep), "95% CI (bootstrap)")


def selection_text(rep: dict) -> str:
    """Who the numbers are over, and what was left out (every page and file states it)."""
    sel, hu = rep.get("selection") or {}, rep["humans"]
    ex = hu["excluded"]
    out = sel.get("text", "Participants: completed participants only; withdrawn participants and pilot runs "
                          "left out.")
    parts = [_n(ex.get("withdrawn_participants", 0), "withdrawn participant"),
             _n(ex.get("pilot_participants", 0), "pilot run"),
             _n(ex.get("not_completed_participants", 0), "participant") + " who did not complete ("
             + _n(ex.get("not_completed_games", 0), "scored game") + ")",
             _n(ex.get("practice_games", 0), "practice game")]
    parts = [x for x in parts if not x.startswith("0 ")] or ["nothing else"]
    if sel.get("include_abandoned"):
        ab = f"Abandoned games (the player left mid-game) count as failures: {hu.get('abandoned_games', 0)}."
    else:
        ab = (f"Abandoned games (the player left mid-game) are left out of every rate: "
              f"{hu.get('abandoned_games', 0)}.")
    return f"{out} Left out: {', '.join(parts)}. {ab}"


def small_sample_text(rep: dict) -> str | None:
    n = rep["humans"]["participants"]
    if not rep.get("small_sample"):
        return None
    k = rep.get("bootstrap", {}).get("min_participants", MIN_BOOTSTRAP_PARTICIPANTS)
    return (f"Small sample: {_n(n, 'participant')} (fewer than {k}). Intervals are wide and rest on few people; "
            f"the bootstrap over participants is not shown (it needs at least {k} to mean much).")


def difficulty_rows(rep: dict) -> tuple[list[str], list[list[str]]]:
    ds = sorted({int(d) for r in rep["same_games"] for d in r["summary"]["by_difficulty"]})
    rows = []
    for r in rep["same_games"]:
        by = r["summary"]["by_difficulty"]
        rows.append([r["actor"]] + [f"{_f(by[str(d)]['success_pct'])} ({by[str(d)]['games']})" if str(d) in by
                                    else DASH for d in ds])
    return ["Actor"] + [f"d = {d}" for d in ds], rows


EVAL_HEADER = ["Agent", "Games", "Success %", "95% CI (Wilson)", "Step ratio", "Steps", "Residual dist.", "ms / action"]


def eval_rows(rep: dict) -> list[list[str]]:
    out = []
    for r in rep["eval_list"]["rows"]:
        s = r["summary"]
        games = str(s["games"]) if r["coverage"][0] == r["coverage"][1] else f"{s['games']} of {r['coverage'][1]}"
        out.append([r["actor"], games, _f(s["success_pct"]), _ci(s["success_ci95"]), _f(s["step_ratio"], 2),
                    _f(s["steps"], 2), _f(s["residual_distance"], 2), _f(s["ms_per_action"], 2)])
    return out


def markdown(rep: dict) -> str:
    st, hu, bs = rep["study"], rep["humans"], rep["bootstrap"]
    note = small_sample_text(rep)
    lines = [f"# Study report: {st['title']} ({st['id']})", "",
             f"Dataset {st['dataset']} (hash `{st['dataset_hash'][:16]}`), {st['split']} split, T = {st['T']}, "
             f"{st['time_limit_s']:g} s per game. {hu['participants']} participant{'s' * (hu['participants'] != 1)}, "
             f"{hu['games']} scored game{'s' * (hu['games'] != 1)}.", "",
             selection_text(rep), "",
             *([f"**{note}**", ""] if note else []),
             "Success % with its Wilson 95% interval" + (" and a bootstrap 95% interval that resamples participants "
             f"({bs['resamples']} resamples, seed {bs['seed']}, percentile method)" if bs.get("shown", True) else "")
             + "; step ratio over successful games "
             "only (Chebyshev distance / moves, in (0, 1], 1 = a shortest path); steps (moves) over all games; residual distance (final cell to goal) over "
             "failed games only; ms / action is the human's reaction time or the agent's time to choose; s / game the "
             "time a game took. Agents are scored on the games the humans played, each human game paired with the "
             "agent's game of the same key.", "",
             "## Humans and agents on the same games", ""]
    lines += _table(*main_table(rep))
    if len(rep["same_games"]) > 1:
        lines += ["", "## Paired comparison with the humans (McNemar's exact test)", "",
                  "Both / Humans only / Agent only / Neither: pairs by who reached the goal. p: two-sided exact "
                  "binomial test of the discordant pairs (McNemar). The interval is a bootstrap over participants "
                  "of agent minus humans, in percentage points.", ""]
        lines += _table(*paired_table(rep))
    header, rows = difficulty_rows(rep)
    lines += ["", "## Success % per difficulty (games)", ""] + _table(header, rows)
    if rep["eval_list"]["rows"]:
        lines += ["", f"## Agents on the whole evaluation list ({rep['eval_list']['games']} games of the "
                      f"{st['split']} split)", ""] + _table(EVAL_HEADER, eval_rows(rep))
    return "\n".join(lines) + "\n"


def _as_eval_report(rep: dict, rows: list[dict], what: str) -> dict:
    """The shape `model.eval.plots.difficulty_figure` draws (an evaluation report's results)."""
    T = rep["study"]["T"]
    results = [{"agent": r["actor"], "T": T, "play": "deterministic", "seeds": 0, "summary": r["summary"]}
               for r in rows if r["summary"]["games"]]
    return {"config": {"dataset": f"{rep['study']['dataset']} ({what})", "split": rep["study"]["split"]},
            "results": results}


def figures(rep: dict, out_dir: Path) -> dict[str, Path]:
    """success-by-difficulty.png: humans and every agent on the humans' games, with Wilson 95%
    intervals (the thesis's Figure 14), drawn by the evaluation's own `difficulty_figure`."""
    from model.eval.plots import difficulty_figure

    same = _as_eval_report(rep, rep["same_games"], "humans' games")
    if not same["results"]:
        return {}
    name = "success-by-difficulty.png"
    return {name: difficulty_figure(same, rep["study"]["T"], Path(out_dir) / name)}


def coverage(db: Session, study: LoadedStudy) -> dict[str, dict[str, list[int]]]:
    """Per agent: how many of the humans' games and of the evaluation list it has played."""
    played = [g.key for g in ar.human_games(db, study)]
    ev = [g.key for g in study.eval_list()]
    out = {}
    for name in ar.agent_names(db, study):
        have = set(ar.stored_plays(db, name, set(played) | set(ev)))
        out[name] = {"played": [sum(k in have for k in played), len(played)],
                     "eval": [sum(k in have for k in ev), len(ev)]}
    return out


def by_participant(data: StudyData) -> dict[str, list[HumanGame]]:
    out: dict[str, list[HumanGame]] = defaultdict(list)
    for h in data.humans:
        out[h.participant].append(h)
    return out
