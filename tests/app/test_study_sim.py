"""A whole study simulated end to end through the HTTP API: scripted participants consent,
practise, play their scored games (reaching the goal, wandering off, running out of time),
one withdraws; the researcher runs the agents, downloads the exports and the report (web and
command line). Every number is then checked against a calculation done here, from the
scripted moves and from the agents played independently of the server."""

from __future__ import annotations

import csv
import io
import json
import math
import warnings
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from sqlalchemy import func, select

warnings.filterwarnings("ignore", message=".*httpx.*")
from fastapi.testclient import TestClient  # noqa: E402

from app import models as m  # noqa: E402
from app.cli import main as cli  # noqa: E402
from app.main import create_app  # noqa: E402
from app.settings import Settings  # noqa: E402
from helpers import (TEST_PASSWORD, FakeClock, agent_checkpoint, agents_toml, build_test_dataset,  # noqa: E402
                         researcher_client, study_toml, wait_for_agents)
from model.agents.airloc import AirLocAgent  # noqa: E402
from model.agents.baselines import Privileged, PrivilegedRandom  # noqa: E402
from model.agents.play import context_for, play  # noqa: E402
from model.env.grid import GameState, chebyshev, move  # noqa: E402
from pgtest import db_url as new_db_url  # noqa: E402

Z95 = 1.959963984540054


@dataclass
class Scripted:
    """What a scripted participant did in one game, as the test knows it."""

    participant: str
    key: str
    difficulty: int
    goal: tuple
    start: tuple
    actions: list = field(default_factory=list)
    reactions: list = field(default_factory=list)
    outcome: str = ""
    final: tuple = ()
    seconds: float = 0.0


def toward(cell, goal) -> int:
    return min(range(8), key=lambda a: chebyshev(move(cell, a), goal))


def away(cell, goal, grid) -> int:
    options = [a for a in range(8) if move(cell, a) != goal]
    return max(options, key=lambda a: (chebyshev(move(cell, a), goal), grid.inside(move(cell, a)), -a))


def wilson(k: int, n: int) -> tuple[float, float]:
    p = k / n
    centre = (p + Z95 ** 2 / (2 * n)) / (1 + Z95 ** 2 / n)
    half = Z95 * math.sqrt(p * (1 - p) / n + Z95 ** 2 / (4 * n * n)) / (1 + Z95 ** 2 / n)
    return 100 * (centre - half), 100 * (centre + half)


def mcnemar_p(b: int, c: int) -> float:
    n = b + c
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(min(b, c) + 1)) / 2 ** n
    return min(1.0, 2 * tail)


def read_csv(text: str) -> list[dict]:
    return list(csv.DictReader(io.StringIO(text)))


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sim")
    ds = build_test_dataset(tmp / "data", sizes=((1520, 1010), (1020, 510), (1020, 510)))
    ck = agent_checkpoint(tmp / "ck" / "airloc.pt", seed=1)
    specs = ["privileged-random", f"airloc:{ck}", f"privileged-airloc:{ck}"]
    f = tmp / "study.toml"
    f.write_text(study_toml(ds.path, per_difficulty={1: 1, 2: 1, 3: 1, 4: 1}) + agents_toml(specs))
    clock = FakeClock()
    db_url = new_db_url(tmp, "study.sqlite")
    app = create_app(Settings(database_url=db_url, studies=[f], researcher_password=TEST_PASSWORD), clock=clock)
    grid = app.state.studies["t"].grid
    rng = np.random.default_rng(7)
    played: list[Scripted] = []
    practice_moves = 0

    def goal_of(token):
        with app.state.sessions() as db:
            p = db.scalar(select(m.Play).where(m.Play.token == token))
            return p.game_key, (p.game.start_row, p.game.start_col), (p.game.goal_row, p.game.goal_col), p.game.difficulty

    def play_game(c, g, who, style) -> Scripted:
        key, start, goal, d = goal_of(g["game"])
        s = Scripted(who, key, d, goal, start)
        c.post(f"/api/games/{g['game']}/start").raise_for_status()
        pos = start
        for step in range(10):
            if style == "timeout" and step == 2:
                clock.advance(61)
                r = c.post(f"/api/games/{g['game']}/moves", json={"step": step, "action": 0, "reaction_ms": 100})
                assert r.status_code == 409 and r.json()["error"] == "time_up"
                s.seconds += 60 - s.seconds     # the clock ran out: the whole limit was used
                s.outcome = "timeout"
                break
            a = toward(pos, goal) if style == "solve" else away(pos, goal, grid)
            rt = float(np.round(rng.uniform(300, 2500), 1))
            clock.advance(rt / 1000)
            s.seconds += rt / 1000
            r = c.post(f"/api/games/{g['game']}/moves", json={"step": step, "action": a, "reaction_ms": rt})
            r.raise_for_status()
            s.actions.append(a)
            s.reactions.append(rt)
            pos = move(pos, a)
            if r.json()["status"] == "finished":
                s.outcome = r.json()["outcome"]
                break
        s.final = pos
        return s

    # six participants: p0-p4 finish, p5 withdraws after two games; p4 practises first
    styles = {0: "sssf", 1: "sffs", 2: "ssss", 3: "fsft", 4: "sfss", 5: "sf"}
    for i, plan in styles.items():
        who = f"p{i}"
        c = TestClient(app, base_url="http://testserver")
        c.get(f"/s/t?participant={who}")
        c.post("/s/t/consent", data={"decision": "accept", "participant": who})
        if i == 4:
            g = c.post("/api/s/t/practice").json()
            practice_moves = len(play_game(c, g, who, "fail").actions)
        sess = c.post("/api/s/t/scored").json()
        for style in plan:
            g = sess["current"]
            played.append(play_game(c, g, who, {"s": "solve", "f": "fail", "t": "timeout"}[style]))
            sess = c.get("/api/s/t/session").json()
        if i == 5:
            c.post("/s/t/withdraw")
        clock.advance(5)

    rc, csrf = researcher_client(app)
    r = rc.post("/researcher/api/studies/t/agents/run", headers={"x-csrf-token": csrf})
    assert r.status_code == 200 and len(r.json()["jobs"]) == 3
    wait_for_agents(app.state.runner, "t")
    return {"app": app, "rc": rc, "csrf": csrf, "ds": ds, "ck": ck, "played": played, "tmp": tmp, "db": db_url,
            "practice_moves": practice_moves, "clock": clock}


def kept(sim) -> list[Scripted]:
    return [s for s in sim["played"] if s.participant != "p5"]


def independent_agents(sim) -> dict[str, dict[str, list]]:
    """The agents played here, outside the server: name -> game key -> (actions, probs, outcome)."""
    ds, st = sim["ds"], sim["app"].state.studies["t"]
    out = {}
    for name, agent in (("airloc", AirLocAgent.from_checkpoint(sim["ck"])),
                        ("privileged-airloc", Privileged(AirLocAgent.from_checkpoint(sim["ck"]))),
                        ("privileged-random", PrivilegedRandom())):
        games = {}
        for g in st.eval_list():
            t = play(agent, context_for(ds, g), g, True, np.random.default_rng([0, zlib.crc32(g.key.encode())]))
            games[g.key] = ([s.action for s in t.steps], [s.probs for s in t.steps], t.outcome, t.final_cell)
        out[name] = games
    return out


def test_the_script_played_what_it_meant(sim):
    outs = [s.outcome for s in sim["played"]]
    assert outs.count("timeout") == 1 and "success" in outs and "out_of_moves" in outs
    assert all(s.outcome == "success" and len(s.actions) == s.difficulty for s in sim["played"]
               if s.outcome == "success")
    with sim["app"].state.sessions() as db:
        states = dict(db.execute(select(m.Participant.external_id, m.Participant.state)).all())
    assert states == {"p0": "finished", "p1": "finished", "p2": "finished", "p3": "finished", "p4": "finished",
                      "p5": "withdrawn"}


def test_agents_games_are_stored_once_with_probabilities(sim):
    app, st = sim["app"], sim["app"].state.studies["t"]
    ev = {g.key for g in st.eval_list()}
    with app.state.sessions() as db:
        rows = db.execute(select(m.Play.actor, func.count()).where(m.Play.actor_kind == m.AGENT)
                          .group_by(m.Play.actor)).all()
        assert dict(rows) == {"privileged-random": len(ev), "airloc": len(ev), "privileged-airloc": len(ev)}
        before = db.scalar(select(func.count()).select_from(m.Move))
    # running again computes nothing: every (agent, game) is stored
    r = sim["rc"].post("/researcher/api/studies/t/agents/run", headers={"x-csrf-token": sim["csrf"]})
    assert r.json()["jobs"] == []
    jobs = app.state.runner.ensure_study(st)
    assert jobs == []
    with app.state.sessions() as db:
        assert db.scalar(select(func.count()).select_from(m.Move)) == before
        for mv in db.scalars(select(m.Move).join(m.Play).where(m.Play.actor == "airloc")):
            assert len(mv.probs) == 8 and abs(sum(mv.probs) - 1) < 1e-9 and mv.think_ms >= 0


def test_exports_match_the_script_and_the_agents(sim):
    rc = sim["rc"]
    z = zipfile.ZipFile(io.BytesIO(rc.get("/researcher/studies/t/export/all.zip").content))
    files = {Path(n).name: z.read(n).decode() for n in z.namelist()}
    assert set(files) == {"moves.csv", "games.csv", "participants.csv", "events.csv", "questionnaire.csv",
                          "data_dictionary.csv", "selection.txt"}
    assert "completed participants only" in files["selection.txt"]
    moves, games, people = (read_csv(files[n]) for n in ("moves.csv", "games.csv", "participants.csv"))
    # one schema for humans and agents; the dictionary describes every column
    dictionary = read_csv(files["data_dictionary.csv"])
    for name in ("moves.csv", "games.csv", "participants.csv", "events.csv", "questionnaire.csv"):
        header = next(csv.reader(io.StringIO(files[name])))
        assert header == [d["column"] for d in dictionary if d["file"] == name]
        assert all(d["description"] for d in dictionary if d["file"] == name)

    script = kept(sim)
    human_games = [g for g in games if g["actor_kind"] == "human"]
    assert len(human_games) == len(script)             # p5 withdrawn and p4's practice game are left out
    assert {g["practice"] for g in human_games} == {"false"}
    by_key = {(s.participant, s.key): s for s in script}
    for g in human_games:
        s = by_key[g["actor"], g["game_key"]]
        assert g["outcome"] == s.outcome and g["success"] == ("true" if s.outcome == "success" else "false")
        assert int(g["n_moves"]) == len(s.actions) and int(g["difficulty"]) == s.difficulty
        assert int(g["residual_distance"]) == chebyshev(s.final, s.goal)
        assert (int(g["final_row"]), int(g["final_col"])) == s.final
        assert float(g["time_used_s"]) == pytest.approx(s.seconds, abs=1e-6)
        if s.outcome == "success":
            assert float(g["step_ratio"]) == pytest.approx(s.difficulty / len(s.actions))
        else:
            assert g["step_ratio"] == ""
    human_moves = [mv for mv in moves if mv["actor_kind"] == "human"]
    assert len(human_moves) == sum(len(s.actions) for s in script)
    for s in script:
        rows = sorted((mv for mv in human_moves if mv["actor"] == s.participant and mv["game_key"] == s.key),
                      key=lambda mv: int(mv["step"]))
        assert [int(mv["action"]) for mv in rows] == s.actions
        assert [float(mv["reaction_ms"]) for mv in rows] == s.reactions
        assert all(mv["p_up"] == "" and mv["think_ms"] == "" for mv in rows)
    assert [p["participant"] for p in people] == ["p0", "p1", "p2", "p3", "p4"]
    assert {p["participant"]: int(p["scored_successes"]) for p in people} == {
        w: sum(s.outcome == "success" for s in script if s.participant == w) for w in ("p0", "p1", "p2", "p3", "p4")}

    # the agents' rows: the same games, the same moves and probabilities as played here
    mine = independent_agents(sim)
    ev = {g.key for g in sim["app"].state.studies["t"].eval_list()}
    for name, want in mine.items():
        rows = [g for g in games if g["actor"] == name]
        assert {g["game_key"] for g in rows} == ev and all(g["actor_kind"] == "agent" for g in rows)
        human_keys = {s.key for s in script}
        assert {g["game_key"] for g in rows if g["on_human_games"] == "true"} == human_keys
        for g in rows:
            actions, probs, outcome, final = want[g["game_key"]]
            assert g["outcome"] == outcome and (int(g["final_row"]), int(g["final_col"])) == final
            mv = sorted((x for x in moves if x["play_id"] == g["play_id"]), key=lambda x: int(x["step"]))
            assert [int(x["action"]) for x in mv] == actions
            got = [[float(x[f"p_{n}"]) for n in ("up", "up_right", "right", "down_right", "down", "down_left",
                                                 "left", "up_left")] for x in mv]
            assert np.allclose(got, probs, atol=1e-9)
            state = GameState(sim["app"].state.studies["t"].grid, (int(g["start_row"]), int(g["start_col"])),
                              (int(g["goal_row"]), int(g["goal_col"])), 10)
            for a in actions:
                state.step(a)
            assert state.outcome == outcome          # the rows replay under the rules

    # with practice and withdrawn participants asked for, they are there, and flagged
    games_all = read_csv(rc.get("/researcher/studies/t/export/games.csv?practice=1&withdrawn=1").text)
    humans_all = [g for g in games_all if g["actor_kind"] == "human"]
    assert sum(g["practice"] == "true" for g in humans_all) == 1
    assert {g["participant_state"] for g in humans_all if g["actor"] == "p5"} == {"withdrawn"}
    moves_all = read_csv(rc.get("/researcher/studies/t/export/moves.csv?practice=1&withdrawn=1").text)
    n_human = sum(mv["actor_kind"] == "human" for mv in moves_all)
    assert n_human == sum(len(s.actions) for s in sim["played"]) + sim["practice_moves"]


def check_report(rep: dict, sim) -> None:
    script = kept(sim)
    n = len(script)
    k = sum(s.outcome == "success" for s in script)
    humans = rep["same_games"][0]
    assert humans["actor"] == "humans" and rep["humans"]["participants"] == 5 and rep["humans"]["games"] == n
    assert rep["humans"]["excluded"] == {"withdrawn_participants": 1, "practice_games": 1, "pilot_participants": 0,
                                         "not_completed_participants": 0, "not_completed_games": 0,
                                         "abandoned_games": 0}
    assert rep["selection"]["participants"] == "completed" and rep["small_sample"]
    s = humans["summary"]
    assert s["games"] == n and s["successes"] == k and s["success_pct"] == pytest.approx(100 * k / n)
    assert s["success_ci95"] == pytest.approx(wilson(k, n), abs=1e-9)
    ok = [x for x in script if x.outcome == "success"]
    bad = [x for x in script if x.outcome != "success"]
    assert s["step_ratio"] == pytest.approx(np.mean([x.difficulty / len(x.actions) for x in ok]))
    assert s["steps"] == pytest.approx(np.mean([len(x.actions) for x in script]))
    assert s["residual_distance"] == pytest.approx(np.mean([chebyshev(x.final, x.goal) for x in bad]))
    assert s["ms_per_action"] == pytest.approx(np.mean([r for x in script for r in x.reactions]))
    assert humans["s_per_game"] == pytest.approx(np.mean([x.seconds for x in script]))
    for d in range(1, 5):
        at = [x for x in script if x.difficulty == d]
        assert s["by_difficulty"][str(d)]["success_pct"] == pytest.approx(
            100 * sum(x.outcome == "success" for x in at) / len(at))
    # bootstrap over participants: a weighted mean of participants' rates, so within their range
    rates = [np.mean([x.outcome == "success" for x in script if x.participant == w]) * 100
             for w in ("p0", "p1", "p2", "p3", "p4")]
    lo, hi = humans["bootstrap_ci95"]
    assert min(rates) - 1e-9 <= lo <= 100 * k / n <= hi <= max(rates) + 1e-9

    mine = independent_agents(sim)
    for row in rep["same_games"][1:]:
        want = mine[row["actor"]]
        h = [x.outcome == "success" for x in script]
        a = [want[x.key][2] == "success" for x in script]
        b = sum(x and not y for x, y in zip(h, a))
        c = sum(y and not x for x, y in zip(h, a))
        v = row["vs_humans"]
        assert row["coverage"] == [n, n]
        assert (v["pairs"], v["human_only"], v["agent_only"]) == (n, b, c)
        assert v["both"] == sum(x and y for x, y in zip(h, a)) and v["neither"] == sum(not x and not y for x, y in zip(h, a))
        assert v["p_value"] == pytest.approx(mcnemar_p(b, c), rel=1e-9)
        assert row["summary"]["success_pct"] == pytest.approx(100 * sum(a) / n)
        assert v["difference_pct"] == pytest.approx(100 * (sum(a) - sum(h)) / n)
        lo, hi = v["difference_bootstrap_ci95"]
        assert lo <= v["difference_pct"] + 1e-9 and v["difference_pct"] - 1e-9 <= hi
    for row in rep["eval_list"]["rows"]:
        want = mine[row["actor"]]
        assert row["coverage"] == [len(want), len(want)]
        assert row["summary"]["successes"] == sum(o == "success" for _, _, o, _ in want.values())


def test_report_from_the_command_line(sim, capsys):
    out = sim["tmp"] / "report"
    assert cli(["study", "report", "t", "--db", sim["db"], "--out", str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "agents played 0 missing games" not in printed      # --quiet
    rep = json.loads((out / "report.json").read_text())
    check_report(rep, sim)
    md = (out / "report.md").read_text()
    assert md in printed and "| humans |" in md and "McNemar" in md
    img = Image.open(out / "success-by-difficulty.png")
    assert img.size[0] > 600 and img.size[1] > 300


def test_report_on_the_web_is_the_same(sim):
    rc = sim["rc"]
    rep = rc.get("/researcher/studies/t/report.json").json()
    check_report(rep, sim)
    page = rc.get("/researcher/studies/t/stats")
    assert page.status_code == 200 and "Paired comparison" in page.text and 'id="pending"' not in page.text
    humans = rep["same_games"][0]["summary"]
    assert f"<td class=\"num\">{humans['success_pct']:.1f}</td>" in page.text
    png = rc.get("/researcher/studies/t/figures/success-by-difficulty.png")
    assert png.headers["content-type"] == "image/png" and Image.open(io.BytesIO(png.content)).size[0] > 600
    dl = rc.get("/researcher/studies/t/figures/success-by-difficulty.png?download=1")
    assert dl.headers["content-disposition"] == 'attachment; filename="t-success-by-difficulty.png"'
    md = rc.get("/researcher/studies/t/report.md")
    assert md.headers["content-type"].startswith("text/markdown") and "| privileged-airloc |" in md.text


def test_export_from_the_command_line(sim, capsys):
    out = sim["tmp"] / "export"
    assert cli(["study", "export", "t", "--db", sim["db"], "--out", str(out)]) == 0
    web = sim["rc"].get("/researcher/studies/t/export/all.zip")
    z = zipfile.ZipFile(io.BytesIO(web.content))
    for n in z.namelist():
        assert (out / Path(n).name).read_bytes() == z.read(n)          # CLI and web give the same files
    assert cli(["study", "export", "t", "--db", sim["db"], "--out", str(out)]) == 2   # no silent overwrite
    assert "already exists" in capsys.readouterr().err
