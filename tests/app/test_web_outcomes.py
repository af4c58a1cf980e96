"""Outcomes and statuses that mean what they say (issue 12): a game left mid-game ends as
`abandoned`, not `timeout` (the sweep, a closed or hidden page, a withdrawal), is exported as
such and left out of the comparison; participants' statuses (completed, in progress,
returned, timed out, withdrawn, pilot) on the researcher pages and in the exports; the results
take completed participants only unless asked for; the schema migration to version 4."""

from __future__ import annotations

import csv
import io
import re
import warnings

import pytest
from sqlalchemy import inspect, select

warnings.filterwarnings("ignore", message=".*httpx.*")
from fastapi.testclient import TestClient  # noqa: E402

from app import models as m  # noqa: E402
from app.db import Base, make_engine  # noqa: E402
from app.schema import SCHEMA_VERSION, current_version, init_schema  # noqa: E402
from app.main import create_app  # noqa: E402
from app.services import sweep  # noqa: E402
from app.settings import Settings  # noqa: E402
from helpers import (TEST_PASSWORD, FakeClock, build_test_dataset, researcher_client,  # noqa: E402
                         start_and_goal, study_toml)
from model.env.grid import chebyshev, move  # noqa: E402


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return build_test_dataset(tmp_path_factory.mktemp("data"))


def make_app(tmp_path, dataset, **study):
    clock = FakeClock()
    f = tmp_path / "study.toml"
    f.write_text(study_toml(dataset.path, **study))
    app = create_app(Settings(database_url=f"sqlite:///{tmp_path}/db.sqlite", studies=[f],
                              researcher_password=TEST_PASSWORD), clock=clock)
    return app, clock


def joined(app, who: str) -> TestClient:
    c = TestClient(app, base_url="http://testserver")
    c.get(f"/s/t?participant={who}")
    c.post("/s/t/consent", data={"decision": "accept", "participant": who})
    return c


def play_game(app, clock, c: TestClient, token: str, to_goal: bool = True) -> dict:
    pos, goal = start_and_goal(app, token)
    c.post(f"/api/games/{token}/start")
    g = c.get(f"/api/games/{token}").json()
    while g["status"] == "playing":
        pick = min if to_goal else max
        a = pick(range(8), key=lambda a: chebyshev(move(pos, a), goal))
        g = c.post(f"/api/games/{token}/moves", json={"step": g["moves_made"], "action": a,
                                                      "reaction_ms": 400}).json()
        pos = move(pos, a)
        clock.advance(1)
    return g


def finish_all(app, clock, c: TestClient) -> None:
    s = c.post("/api/s/t/scored").json()
    while s.get("current"):
        play_game(app, clock, c, s["current"]["game"])
        s = c.get("/api/s/t/session").json()


def rows(r) -> list[dict]:
    assert r.status_code == 200, r.text
    return list(csv.DictReader(io.StringIO(r.text)))


def play_of(app, token: str) -> m.Play:
    with app.state.sessions() as db:
        return db.scalar(select(m.Play).where(m.Play.token == token))


def test_leaving_mid_game_is_abandoned_exported_and_left_out_of_the_comparison(dataset, tmp_path):
    app, clock = make_app(tmp_path, dataset)
    finish_all(app, clock, joined(app, "done1"))
    c = joined(app, "leaver")
    s = c.post("/api/s/t/scored").json()
    first = s["current"]["game"]
    play_game(app, clock, c, first)                   # one game played to the goal
    cur = c.get("/api/s/t/session").json()["current"]["game"]
    c.post(f"/api/games/{cur}/start")
    c.post(f"/api/games/{cur}/moves", json={"step": 0, "action": 0, "reaction_ms": 300})
    c.post("/api/s/t/events", json={"kind": "unload", "game": cur})       # the browser is closed
    clock.advance(90)
    out = sweep.run_committed(app.state.sessions, app.state.studies, clock)
    assert out["games_abandoned"] == 1 and out["games_timed_out"] == 0
    row = play_of(app, cur)
    assert row.outcome == "abandoned" and row.status == "finished" and row.n_moves == 1
    with app.state.sessions() as db:
        ev = db.scalar(select(m.Event).where(m.Event.kind == "game_abandoned"))
        assert ev.play_id == row.id and "closed" in ev.detail["reason"]

    rc, _ = researcher_client(app)
    games = [g for g in rows(rc.get("/researcher/studies/t/export/games.csv?participants=all"))
             if g["actor"] == "leaver"]
    assert {g["outcome"] for g in games} == {"success", "abandoned"}
    ab = next(g for g in games if g["outcome"] == "abandoned")
    assert ab["success"] == "" and ab["participant_status"] == "in_progress" and ab["game_number"] == "2"

    # the comparison: abandoned games are left out of the rate and counted beside it
    rep = rc.get("/researcher/studies/t/report.json?participants=all").json()
    assert rep["humans"]["games"] == 5 and rep["humans"]["excluded"]["abandoned_games"] == 1
    assert rep["same_games"][0]["summary"]["success_pct"] == 100.0
    page = rc.get("/researcher/studies/t/stats?participants=all").text
    assert "Abandoned games (the player left mid-game) are left out of every rate: 1." in page
    assert "5 (+1 abandoned, left out)" in page
    counted = rc.get("/researcher/studies/t/report.json?participants=all&abandoned=1").json()
    assert counted["humans"]["games"] == 6 and counted["same_games"][0]["summary"]["successes"] == 5
    # completed participants only, by default, and said so
    rep = rc.get("/researcher/studies/t/report.json").json()
    assert rep["humans"]["participants"] == 1 and rep["humans"]["games"] == 4
    assert rep["humans"]["excluded"]["not_completed_participants"] == 1
    assert rep["humans"]["excluded"]["not_completed_games"] == 2
    md = rc.get("/researcher/studies/t/report.md").text
    assert "Participants: completed participants only" in md and "Small sample: 1 participant" in md
    assert "bootstrap, participants" not in md              # not shown with fewer than 10 participants


def test_timeout_when_there_abandoned_when_away_at_the_deadline(dataset, tmp_path):
    app, clock = make_app(tmp_path, dataset)
    c = joined(app, "p")
    tok = c.post("/api/s/t/practice").json()["game"]
    c.post(f"/api/games/{tok}/start")
    clock.advance(60.5)                                    # the page's countdown asks at the deadline
    assert c.post(f"/api/games/{tok}/timeout").json()["outcome"] == "timeout"

    tok = c.post("/api/s/t/practice").json()["game"]
    c.post(f"/api/games/{tok}/start")
    clock.advance(20)
    c.post("/api/s/t/events", json={"kind": "hidden", "game": tok})     # another tab, and not back
    clock.advance(41)
    g = c.post(f"/api/games/{tok}/timeout").json()          # the hidden page's own timer still asks
    assert g["outcome"] == "abandoned" and g["status"] == "finished"

    tok = c.post("/api/s/t/practice").json()["game"]
    c.post(f"/api/games/{tok}/start")
    clock.advance(20)
    c.post("/api/s/t/events", json={"kind": "hidden", "game": tok})
    clock.advance(5)
    c.post("/api/s/t/events", json={"kind": "visible", "game": tok})    # back before the deadline
    clock.advance(40)
    r = c.post(f"/api/games/{tok}/moves", json={"step": 0, "action": 1})
    assert r.status_code == 409 and r.json()["error"] == "time_up" and "timed out" in r.json()["detail"]
    assert play_of(app, tok).outcome == "timeout"


def test_withdrawing_mid_game_abandons_it(dataset, tmp_path):
    app, clock = make_app(tmp_path, dataset)
    c = joined(app, "w1")
    s = c.post("/api/s/t/scored").json()
    tok = s["current"]["game"]
    c.post(f"/api/games/{tok}/start")
    clock.advance(5)
    c.post("/s/t/withdraw")
    row = play_of(app, tok)
    assert row.outcome == "abandoned" and row.status == "finished"

    other = joined(app, "w2")
    tok2 = other.post("/api/s/t/scored").json()["current"]["game"]
    other.post(f"/api/games/{tok2}/start")
    rc, csrf = researcher_client(app)
    page = rc.get("/researcher/studies/t").text
    assert page.count("in a game") == 1                          # w2 only: a withdrawn participant is in none
    with app.state.sessions() as db:
        pid = db.scalar(select(m.Participant.id).where(m.Participant.external_id == "w2"))
    rc.post(f"/researcher/studies/t/participants/{pid}/withdraw", data={"csrf": csrf})
    assert play_of(app, tok2).outcome == "abandoned"
    page = rc.get("/researcher/studies/t").text
    assert "in a game" not in page and page.count('data-status="withdrawn"') == 2
    assert rc.get("/researcher/api/studies/t/progress").json()["playing_now"] == 0


def test_statuses_on_the_researcher_pages_and_in_the_exports(dataset, tmp_path):
    app, clock = make_app(tmp_path, dataset, release_after_min=30)
    finish_all(app, clock, joined(app, "complete"))
    joined(app, "closer").post("/api/s/t/events", json={"kind": "unload"})    # closed the page, gone
    joined(app, "quiet").post("/api/s/t/events", json={"kind": "page_load"})  # the page went silent
    joined(app, "quits").post("/s/t/withdraw")
    clock.advance(31 * 60)
    joined(app, "fresh")                                                     # still here
    rc, _ = researcher_client(app)
    with app.state.sessions() as db:
        token = db.get(m.Study, "t").pilot_token
    pilot = TestClient(app, base_url="http://testserver")
    assert "Before you start" in pilot.get(f"/s/t?participant=pilot1&pilot={token}").text
    pilot.post("/s/t/consent", data={"decision": "accept", "participant": "pilot1", "pilot": token})

    want = {"complete": "completed", "closer": "returned", "quiet": "timed_out", "quits": "withdrawn",
            "fresh": "in_progress", "pilot1": "pilot"}
    page = rc.get("/researcher/studies/t").text
    for who, status in want.items():
        assert re.search(rf'data-status="{status}">\s*<td>\d+</td>\s*<td><a [^>]+>{who}</a>', page), who
    progress = rc.get("/researcher/api/studies/t/progress").json()
    assert progress["statuses"] == {"completed": 1, "in_progress": 1, "returned": 1, "timed_out": 1,
                                    "withdrawn": 1, "pilot": 1}
    people = rows(rc.get("/researcher/studies/t/export/participants.csv"))
    assert [(p["participant"], p["status"]) for p in people] == [("complete", "completed")]
    people = rows(rc.get("/researcher/studies/t/export/participants.csv?participants=all&withdrawn=1&pilot=1"))
    assert {p["participant"]: p["status"] for p in people} == want
    assert {p["participant"]: p["pilot"] for p in people}["pilot1"] == "true"
    r = rc.get("/researcher/studies/t/export/participants.csv?participants=all")
    assert r.headers["content-disposition"] == 'attachment; filename="t-all-participants.csv"'
    assert "all participants" in rc.get("/researcher/studies/t/export/selection.txt?participants=all").text
    # events.csv: the page events of the selected participants, with their status
    events = rows(rc.get("/researcher/studies/t/export/events.csv?participants=all"))
    assert {(e["participant"], e["kind"], e["source"]) for e in events if e["source"] == "page"} == {
        ("closer", "unload", "page"), ("quiet", "page_load", "page")}
    assert all(e["participant_status"] == want[e["participant"]] for e in events)
    assert "complete" in {e["participant"] for e in events if e["kind"] == "finished"}


def test_migration_to_version_4_adds_the_columns(tmp_path):
    engine = make_engine(f"sqlite:///{tmp_path}/db.sqlite")
    init_schema(engine, target=3)          # a version 3 database (its Alembic revision, v3)
    assert "pilot" not in {c["name"] for c in inspect(engine).get_columns("participants")}
    assert init_schema(engine) == 3
    assert current_version(engine) == SCHEMA_VERSION >= 4
    for table, columns in m.NEW_COLUMNS_IN_V4.items():
        have = {c["name"] for c in inspect(engine).get_columns(table)}
        assert set(columns) <= have, table
    assert set(Base.metadata.tables["participants"].c.keys()) == {
        c["name"] for c in inspect(engine).get_columns("participants")}
