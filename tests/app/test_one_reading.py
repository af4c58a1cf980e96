"""One reading of a game (issue 14): the statistics, the report and the CSV exports build from
the same game records and the same query of the humans' games, so the numbers a researcher
computes from games.csv are the numbers on the statistics page and in report.json.

The study holds a practice game (never counted), a timed-out game (a failure that used the
whole clock), an abandoned game (left out of the rates unless asked for, then a failure), and a
participant who has not finished (counted only with participants=all)."""

from __future__ import annotations

import csv
import io
import warnings
from datetime import datetime, timezone

import numpy as np
import pytest
from sqlalchemy import select

warnings.filterwarnings("ignore", message=".*httpx.*")
from fastapi.testclient import TestClient  # noqa: E402

from app import models as m  # noqa: E402
from app.main import create_app  # noqa: E402
from app.services import exports as ex  # noqa: E402
from app.services.records import store_trajectory  # noqa: E402
from app.settings import Settings  # noqa: E402
from helpers import (TEST_PASSWORD, FakeClock, agents_toml, build_test_dataset,  # noqa: E402
                         researcher_client, start_and_goal, study_toml, wait_for_agents)
from model.env.grid import chebyshev, move  # noqa: E402
from model.records import GameSpec, Step, Trajectory  # noqa: E402


def joined(app, who: str) -> TestClient:
    c = TestClient(app, base_url="http://testserver")
    c.get(f"/s/t?participant={who}")
    c.post("/s/t/consent", data={"decision": "accept", "participant": who})
    return c


def play(app, clock, c: TestClient, token: str, style: str) -> None:
    """solve, fail (walk away until out of moves), timeout (the clock runs out with the page
    there) or abandon (the page is hidden, and not back, when the clock runs out)."""
    pos, goal = start_and_goal(app, token)
    c.post(f"/api/games/{token}/start").raise_for_status()
    g = c.get(f"/api/games/{token}").json()
    step = 0
    while g["status"] == "playing":
        if style in ("timeout", "abandon") and step == 1:
            if style == "abandon":
                c.post("/api/s/t/events", json={"kind": "hidden", "game": token})
            clock.advance(61)
            g = c.post(f"/api/games/{token}/timeout").json()
            assert g["outcome"] == ("timeout" if style == "timeout" else "abandoned"), g
            return
        pick = min if style == "solve" else max
        a = pick(range(8), key=lambda a: (chebyshev(move(pos, a), goal), a))
        clock.advance(0.7 + 0.3 * step)
        g = c.post(f"/api/games/{token}/moves", json={"step": step, "action": a, "reaction_ms": 500 + step}).json()
        pos, step = move(pos, a), step + 1
    if style == "abandon":
        c.post("/api/s/t/events", json={"kind": "visible", "game": token})


def play_scored(app, clock, c: TestClient, styles: str) -> None:
    s = c.post("/api/s/t/scored").json()
    for style in styles:
        play(app, clock, c, s["current"]["game"], {"s": "solve", "f": "fail", "t": "timeout", "a": "abandon"}[style])
        c.post("/api/s/t/events", json={"kind": "visible"})
        s = c.get("/api/s/t/session").json()


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("one")
    ds = build_test_dataset(tmp / "data")
    f = tmp / "study.toml"
    f.write_text(study_toml(ds.path) + agents_toml(["privileged-random"]))
    clock = FakeClock()
    app = create_app(Settings(database_url=f"sqlite:///{tmp}/db.sqlite", studies=[f],
                              researcher_password=TEST_PASSWORD), clock=clock)
    a = joined(app, "a")
    tok = a.post("/api/s/t/practice").json()["game"]
    play(app, clock, a, tok, "solve")                    # a practice game: never counted
    play_scored(app, clock, a, "sfts")                   # a timed-out game among them
    play_scored(app, clock, joined(app, "b"), "safs")     # an abandoned game among them
    play_scored(app, clock, joined(app, "c"), "ff")       # not finished: in progress
    rc, csrf = researcher_client(app)
    rc.post("/researcher/api/studies/t/agents/run", headers={"x-csrf-token": csrf}).raise_for_status()
    wait_for_agents(app.state.runner, "t")
    with app.state.sessions() as db:
        outcomes = {(p.actor, p.practice, p.outcome) for p in db.scalars(select(m.Play).where(
            m.Play.actor_kind == m.HUMAN, m.Play.status == m.DONE))}
    assert {("a", True, "success"), ("a", False, "timeout"), ("b", False, "abandoned"),
            ("c", False, "out_of_moves")} <= outcomes
    return app, rc


def rows(rc, path: str) -> list[dict]:
    r = rc.get(path)
    assert r.status_code == 200, r.text
    return list(csv.DictReader(io.StringIO(r.text)))


def num(v: str) -> float | None:
    return None if v == "" else float(v)


def mean(xs) -> float | None:
    xs = [x for x in xs if x is not None]
    return float(np.mean(xs)) if xs else None


def from_csv(games: list[dict], include_abandoned: bool) -> dict[str, dict]:
    """The comparison's main numbers, computed from games.csv by its documented columns only."""
    humans = [g for g in games if g["actor_kind"] == "human" and g["practice"] == "false"
              and g["status"] == "finished" and (include_abandoned or g["outcome"] != "abandoned")]
    out = {"humans": humans}
    agent_rows: dict[tuple[str, str], dict] = {(g["actor"], g["game_key"]): g for g in games
                                                if g["actor_kind"] == "agent"}
    for name in sorted({g["actor"] for g in games if g["actor_kind"] == "agent"}):
        out[name] = [agent_rows[name, h["game_key"]] for h in humans if (name, h["game_key"]) in agent_rows]

    def numbers(gs: list[dict]) -> dict:
        ok = [g["success"] == "true" for g in gs]      # an abandoned game (empty success) is a failure here
        return {"games": len(gs), "successes": sum(ok), "success_pct": 100 * sum(ok) / len(gs),
                "s_per_game": mean(num(g["time_used_s"]) for g in gs),
                "step_ratio": mean(num(g["step_ratio"]) for g in gs),
                "steps": mean(int(g["n_moves"]) for g in gs),
                "residual_distance": mean(int(g["residual_distance"]) for g, k in zip(gs, ok) if not k),
                "by_difficulty": {d: 100 * np.mean([k for g, k in zip(gs, ok) if g["difficulty"] == d])
                                  for d in sorted({g["difficulty"] for g in gs})}}
    return {k: numbers(v) for k, v in out.items()}


@pytest.mark.parametrize("query, include_abandoned", [
    ("", False), ("participants=all", False), ("participants=all&abandoned=1", True), ("abandoned=1", True)])
def test_statistics_and_the_csv_export_agree(study, query, include_abandoned):
    app, rc = study
    export_q = "participants=all" if "participants=all" in query else ""
    games = rows(rc, f"/researcher/studies/t/export/games.csv?{export_q}")
    want = from_csv(games, include_abandoned)
    rep = rc.get(f"/researcher/studies/t/report.json?{query}").json()
    by_actor = {r["actor"]: r for r in rep["same_games"]}
    assert set(by_actor) == set(want)
    for actor, w in want.items():
        r, s = by_actor[actor], by_actor[actor]["summary"]
        assert (s["games"], s["successes"]) == (w["games"], w["successes"]), actor
        assert s["success_pct"] == pytest.approx(w["success_pct"]), actor
        assert r["s_per_game"] == pytest.approx(w["s_per_game"], abs=1e-6), actor
        assert s["time_used_s"] == pytest.approx(w["s_per_game"], abs=1e-6), actor
        for k in ("step_ratio", "steps", "residual_distance"):
            assert s[k] == (None if w[k] is None else pytest.approx(w[k])), (actor, k)
        assert {d: v["success_pct"] for d, v in s["by_difficulty"].items()} == pytest.approx(w["by_difficulty"])
    # the timed-out game used the whole clock, in both readings
    timed_out = [g for g in games if g["outcome"] == "timeout"]
    assert timed_out and all(float(g["time_used_s"]) == 60.0 for g in timed_out)
    # the practice game is not in either; it is what the report says was left out
    assert all(g["practice"] == "false" for g in games)
    with_practice = rows(rc, f"/researcher/studies/t/export/games.csv?practice=1&{export_q}")
    practice = [g for g in with_practice if g["practice"] == "true"]
    assert len(practice) == 1 and rep["humans"]["excluded"]["practice_games"] == 1
    # abandoned games: left out and counted beside the rates, or counted as failures
    abandoned = [g for g in games if g["outcome"] == "abandoned"]
    assert len(abandoned) == 1 and abandoned[0]["success"] == ""
    assert rep["humans"]["abandoned_games"] == 1
    assert rep["humans"]["excluded"]["abandoned_games"] == (0 if include_abandoned else 1)
    # the statistics page shows the report's numbers
    page = rc.get(f"/researcher/studies/t/stats?{query}").text
    h = by_actor["humans"]
    assert f"<td class=\"num\">{h['summary']['success_pct']:.1f}</td>" in page
    assert f"<td class=\"num\">{h['s_per_game']:.2f}</td>" in page


def test_who_counts_is_the_same_in_the_report_and_the_export(study):
    app, rc = study
    people = {p["participant"] for p in rows(rc, "/researcher/studies/t/export/participants.csv")}
    humans = {g["actor"] for g in rows(rc, "/researcher/studies/t/export/games.csv") if g["actor_kind"] == "human"}
    rep = rc.get("/researcher/studies/t/report.json").json()
    assert people == humans == {"a", "b"} and rep["humans"]["participants"] == 2
    assert rep["humans"]["excluded"]["not_completed_participants"] == 1
    assert rep["humans"]["excluded"]["not_completed_games"] == 2          # c's two finished games
    everyone = rows(rc, "/researcher/studies/t/export/games.csv?participants=all")
    assert {g["actor"] for g in everyone if g["actor_kind"] == "human"} == {"a", "b", "c"}
    assert rc.get("/researcher/studies/t/report.json?participants=all").json()["humans"]["participants"] == 3


def test_a_jump_has_no_step_ratio_in_the_export(tmp_path):
    """The Global baseline's one jump is not a path: no step ratio (d / 1 would exceed 1), in the
    export as in the evaluation's tables."""
    from app.db import make_engine, session_factory
    from app.schema import init_schema

    engine = make_engine(f"sqlite:///{tmp_path}/db.sqlite")
    init_schema(engine)
    game = GameSpec("ab" * 32, "area-1", (0, 0), (3, 3), 10, None, "test")
    jump = Trajectory("global", "agent", game, [Step(0, (0, 0), -1, (3, 3), think_ms=4.0)], outcome="success")
    walk = Trajectory("airloc", "agent", game, [Step(i, (i, i), 3, (i + 1, i + 1), think_ms=1.5) for i in range(3)],
                      outcome="success")
    with session_factory(engine)() as db:
        plays = [store_trajectory(db, t, datetime(2025, 1, 1, tzinfo=timezone.utc)) for t in (jump, walk)]
        text = ex.write_csv(ex.GAME_COLUMNS, [ex.PlayRow(p, None, None, False, "t") for p in plays])
    got = list(csv.DictReader(io.StringIO(text)))
    assert [g["step_ratio"] for g in got] == ["", "1.0"]
    assert [g["time_used_s"] for g in got] == ["0.004", "0.0045"]
    assert [g["success"] for g in got] == ["true", "true"]


def test_time_used_is_the_records_one_definition():
    """A human's time on the clock (kept through a saved record); an agent's time to choose."""
    game = GameSpec("ab" * 32, "area-1", (0, 0), (1, 1), 10, 60.0, "test")
    human = Trajectory("p", "human", game, [Step(0, (0, 0), 3, (1, 1), reaction_ms=900.0)], "success", clock_s=1.25)
    agent = Trajectory("a", "agent", game, [Step(0, (0, 0), 3, (1, 1), think_ms=0.1234567)], "success")
    assert human.time_used_s == 1.25 and agent.time_used_s == 0.000123
    assert Trajectory.from_dict(human.to_dict()).time_used_s == 1.25
    assert Trajectory("p", "human", game).time_used_s is None
