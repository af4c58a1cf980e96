"""The participant flow through the HTTP API: consent, practice, scored games, the end page,
resuming, timeouts, the sweep, withdrawal, and every bad request the issue lists."""

from __future__ import annotations

import re
import warnings
from dataclasses import dataclass
from pathlib import Path

import pytest
from sqlalchemy import func, select

warnings.filterwarnings("ignore", message=".*httpx.*", category=DeprecationWarning)
from fastapi.testclient import TestClient  # noqa: E402

from app import models as m  # noqa: E402
from app.main import create_app  # noqa: E402
from app.settings import Settings  # noqa: E402
from helpers import FakeClock, build_test_dataset, study_toml  # noqa: E402
from model.env.grid import chebyshev, move  # noqa: E402
from pgtest import db_url  # noqa: E402


@dataclass
class Web:
    app: object
    clock: FakeClock
    tmp: Path

    def client(self) -> TestClient:
        return TestClient(self.app, base_url="http://testserver")

    def db(self):
        return self.app.state.sessions()

    def count(self, table) -> int:
        with self.db() as db:
            return db.scalar(select(func.count()).select_from(table))

    def play_row(self, token: str) -> m.Play:
        with self.db() as db:
            p = db.scalar(select(m.Play).where(m.Play.token == token))
            p.game, p.moves  # load while the session is open
            return p


def make_web(tmp_path: Path, dataset_path: Path, **study) -> Web:
    clock = FakeClock()
    f = tmp_path / "study.toml"
    f.write_text(study_toml(dataset_path, **study))
    app = create_app(Settings(database_url=db_url(tmp_path), studies=[f]), clock=clock)
    return Web(app, clock, tmp_path)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return build_test_dataset(tmp_path_factory.mktemp("data"))


@pytest.fixture
def web(dataset, tmp_path) -> Web:
    return make_web(tmp_path, dataset.path)


def join(c: TestClient, query: str = "participant=p1") -> None:
    r = c.get(f"/s/t?{query}")
    assert r.status_code == 200 and "Before you start" in r.text
    fields = dict(x.split("=") for x in query.split("&")) if query else {}
    r = c.post("/s/t/consent", data={"decision": "accept", **fields}, follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"] == "/s/t/instructions"


def toward(cell, goal) -> int:
    """An action that brings `cell` one step closer to `goal` (Chebyshev distance)."""
    return min(range(8), key=lambda a: chebyshev(move(cell, a), goal))


def move_req(c: TestClient, token: str, step: int, action: int, reaction_ms=350.0):
    return c.post(f"/api/games/{token}/moves", json={"step": step, "action": action, "reaction_ms": reaction_ms})


def away(web: Web, token: str) -> int:
    """An action that moves away from the goal (the game surely goes on)."""
    row = web.play_row(token)
    pos = (row.moves[-1].to_row, row.moves[-1].to_col) if row.moves else (row.game.start_row, row.game.start_col)
    goal = (row.game.goal_row, row.game.goal_col)
    return max(range(8), key=lambda a: chebyshev(move(pos, a), goal))


def play_to_goal(web: Web, c: TestClient, token: str) -> dict:
    row = web.play_row(token)
    goal = (row.game.goal_row, row.game.goal_col)
    g = c.get(f"/api/games/{token}").json()
    while g["status"] == "playing":
        r = move_req(c, token, g["moves_made"], toward(tuple(g["position"]), goal))
        assert r.status_code == 200, r.text
        g = r.json()
        web.clock.advance(1.5)
    return g


def play_away(web: Web, c: TestClient, token: str) -> dict:
    """Walk away from the goal until the moves run out (never reaching it)."""
    row = web.play_row(token)
    goal = (row.game.goal_row, row.game.goal_col)
    g = c.get(f"/api/games/{token}").json()
    while g["status"] == "playing":
        pos = tuple(g["position"])
        a = max(range(8), key=lambda a: chebyshev(move(pos, a), goal))
        g = move_req(c, token, g["moves_made"], a).json()
        web.clock.advance(1.0)
    return g


# ---- the whole flow ----------------------------------------------------------------------

def test_whole_flow_practice_then_scored_then_completion(web):
    c = web.client()
    join(c)
    assert "Find the goal" in c.get("/s/t/instructions").text
    assert 'data-study="t"' in c.get("/s/t/play").text
    s = c.get("/api/s/t/session").json()
    assert s["state"] == "consented" and s["phase"] == "practice" and "current" not in s

    # two practice games: one reached, one out of moves
    g = c.post("/api/s/t/practice").json()
    assert g["practice"] and g["status"] == "assigned" and "position" not in g
    assert c.post("/api/s/t/practice").json()["game"] == g["game"]      # unstarted: handed back again
    g = c.post(f"/api/games/{g['game']}/start").json()
    assert g["status"] == "playing" and g["time_left_ms"] == 60_000 and g["moves_left"] == 10
    end = play_to_goal(web, c, g["game"])
    assert end["outcome"] == "success" and end["status"] == "finished"
    g2 = c.post("/api/s/t/practice").json()
    assert g2["game"] != g["game"]
    c.post(f"/api/games/{g2['game']}/start")
    assert play_away(web, c, g2["game"])["outcome"] == "out_of_moves"
    s = c.get("/api/s/t/session").json()
    assert s["state"] == "practising" and s["practice_played"] == 2

    # scored games: the study's mix (1 of each difficulty on the tiny data), in random order
    s = c.post("/api/s/t/scored").json()
    assert s["state"] == "playing" and s["phase"] == "scored" and s["scored_total"] == 4
    assert c.post("/api/s/t/practice").status_code == 409            # no practice after this
    outcomes = []
    for k in range(4):
        cur = c.get("/api/s/t/session").json()["current"]
        assert cur["number"] == k + 1 and cur["of"] == 4 and not cur["practice"]
        c.post(f"/api/games/{cur['game']}/start")
        if k == 2:   # this one runs out of time
            web.clock.advance(61)
            r = move_req(c, cur["game"], 0, 0)
            assert r.status_code == 409 and r.json()["error"] == "time_up"
            outcomes.append(c.get(f"/api/games/{cur['game']}").json()["outcome"])
        else:
            outcomes.append(play_to_goal(web, c, cur["game"])["outcome"])
    assert outcomes == ["success", "success", "timeout", "success"]
    s = c.get("/api/s/t/session").json()
    assert s["state"] == "finished" and s["phase"] == "done" and s["scored_done"] == 4

    done = c.get("/s/t/done")
    with web.db() as db:
        p = db.scalar(select(m.Participant))
        assert p.state == m.FINISHED and p.finished_at is not None and p.external_id == "p1"
        assert p.completion_code in done.text
        plays = db.scalars(select(m.Play).order_by(m.Play.ordinal)).all()
        scored = [x for x in plays if not x.practice]
        assert len(scored) == 4 and sorted(x.game.difficulty for x in scored) == [1, 2, 3, 4]
        assert all(x.game.split == "test" for x in scored)
        assert all(x.game.split == "train" for x in plays if x.practice)
        assert all(x.actor == "p1" and x.actor_kind == "human" for x in plays)
        # every move is stored with its cells, outcome after it, server time, reaction and time left
        for x in plays:
            if x.outcome == "timeout":
                assert x.moves == []
                continue
            assert [mv.step for mv in x.moves] == list(range(len(x.moves)))
            for a, b in zip(x.moves, x.moves[1:]):
                assert (a.to_row, a.to_col) == (b.from_row, b.from_col)
                assert b.server_at > a.server_at and b.time_left_s < a.time_left_s
            assert all(mv.reaction_ms == 350.0 for mv in x.moves)
            assert x.moves[-1].outcome == x.outcome and all(mv.outcome == "playing" for mv in x.moves[:-1])
            assert x.n_moves == len(x.moves)
        kinds = [e.kind for e in db.scalars(select(m.Event).order_by(m.Event.id))]
        assert kinds[0] == "consented" and "scored_started" in kinds and kinds[-1] == "finished"
        assert "move_refused_late" in kinds
    # a finished participant lands on the end page from the entry link
    assert c.get("/s/t?participant=p1", follow_redirects=False).headers["location"] == "/s/t/done"


def test_decline_stores_only_the_refusal(web):
    c = web.client()
    r = c.post("/s/t/consent", data={"decision": "decline", "PROLIFIC_PID": "abc"})
    assert r.status_code == 200 and "nothing about you was stored" in r.text
    assert "set-cookie" not in r.headers
    assert web.count(m.Refusal) == 1
    assert web.count(m.Participant) == 0 and web.count(m.Event) == 0
    with web.db() as db:
        row = db.scalar(select(m.Refusal))
        assert row.study_id == "t" and row.at is not None


def test_consent_needs_a_choice(web):
    r = web.client().post("/s/t/consent", data={})
    assert r.status_code == 400 and web.count(m.Participant) == 0 and web.count(m.Refusal) == 0


def test_same_id_resumes_only_with_the_resume_code_and_never_starts_twice(web):
    a = web.client()
    join(a, "PROLIFIC_PID=pid42&STUDY_ID=st1&SESSION_ID=se1")
    code = re.search(r"Your resume code: <strong>([A-Z0-9-]+)</strong>", a.get("/s/t/instructions").text).group(1)
    a.post("/api/s/t/practice")
    b = web.client()   # another browser, same Prolific id: an id in a link is no secret
    r = b.get("/s/t?PROLIFIC_PID=pid42&STUDY_ID=st1&SESSION_ID=se1", follow_redirects=False)
    assert r.status_code == 200 and "resume code" in r.text and code not in r.text
    assert b.get("/api/s/t/session").status_code == 401           # no takeover
    r = b.post("/s/t/consent", data={"decision": "accept", "PROLIFIC_PID": "pid42"}, follow_redirects=False)
    assert r.status_code == 200 and "resume code" in r.text       # consenting again does not take over either
    r = b.post("/s/t/resume", data={"PROLIFIC_PID": "pid42", "resume_code": "WRONG123"}, follow_redirects=False)
    assert r.status_code == 403 and a.get("/api/s/t/session").json()["state"] == "practising"
    r = b.post("/s/t/resume", data={"PROLIFIC_PID": "pid42", "resume_code": code.lower()}, follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"] == "/s/t/play"
    assert b.get("/api/s/t/session").json()["state"] == "practising"
    assert a.get("/api/s/t/session").status_code == 401          # the newest browser holds the session
    assert web.count(m.Participant) == 1
    with web.db() as db:
        p = db.scalar(select(m.Participant))
        assert (p.id_source, p.prolific_study_id, p.prolific_session_id) == ("prolific", "st1", "se1")


def test_anonymous_participants_get_distinct_ids_and_resume_by_cookie(web):
    a, b = web.client(), web.client()
    join(a, "")
    join(b, "")
    assert a.get("/s/t", follow_redirects=False).headers["location"] == "/s/t/instructions"
    with web.db() as db:
        ids = [p.external_id for p in db.scalars(select(m.Participant))]
    assert len(set(ids)) == 2 and all(i.startswith("anon-") for i in ids)


def test_bad_participant_id_is_refused(web):
    r = web.client().get("/s/t?PROLIFIC_PID=<script>")
    assert r.status_code == 400 and "PROLIFIC_PID" in r.text and web.count(m.Participant) == 0


def test_unknown_study(web):
    assert web.client().get("/s/nope").status_code == 404
    r = web.client().get("/api/s/nope/session")
    assert r.status_code == 404 and r.json()["error"] == "not_found"


# ---- clock, refresh, resume -----------------------------------------------------------------

def started_practice(web: Web, c: TestClient) -> str:
    join(c)
    tok = c.post("/api/s/t/practice").json()["game"]
    c.post(f"/api/games/{tok}/start")
    return tok


def test_refresh_resumes_same_state_and_clock(web):
    c = web.client()
    tok = started_practice(web, c)
    g = c.get(f"/api/games/{tok}").json()
    for step in range(2):
        g = move_req(c, tok, step, away(web, tok)).json()
    web.clock.advance(20)
    cur = c.get("/api/s/t/session").json()["current"]   # what a reloaded page asks first
    assert cur["game"] == tok and cur["status"] == "playing"
    assert cur["position"] == g["position"] and cur["moves_made"] == 2 and cur["path"] == g["path"]
    assert cur["time_left_ms"] == 40_000
    assert {s["image"] for s in cur["seen"]} == {s["image"] for s in g["seen"]}


def test_move_after_deadline_is_refused_and_game_times_out(web):
    c = web.client()
    tok = started_practice(web, c)
    first = away(web, tok)
    move_req(c, tok, 0, first)
    web.clock.advance(60.0)   # exactly at the deadline: too late
    r = move_req(c, tok, 1, 2)
    assert r.status_code == 409 and r.json()["error"] == "time_up" and "after the deadline" in r.json()["detail"]
    row = web.play_row(tok)
    assert row.outcome == "timeout" and row.status == "finished" and len(row.moves) == 1
    r = move_req(c, tok, 1, 2)
    assert r.status_code == 409 and r.json()["error"] == "game_over"
    assert move_req(c, tok, 0, first).json()["repeated"] is True   # the stored move is still answered


def test_client_clock_running_out_early_does_not_end_the_game(web):
    c = web.client()
    tok = started_practice(web, c)
    web.clock.advance(59.5)
    g = c.post(f"/api/games/{tok}/timeout").json()
    assert g["status"] == "playing" and g["time_left_ms"] == 500
    web.clock.advance(0.5)
    g = c.post(f"/api/games/{tok}/timeout").json()
    assert g["status"] == "finished" and g["outcome"] == "timeout" and g["time_used_s"] == 60.0


def test_sweep_ends_games_left_running(web):
    """The sweep ends a game left running past its deadline: abandoned when nothing was heard
    from the participant near the deadline (the page had gone), timed out when they were there
    (issue 12: the two used to be one outcome)."""
    from app.services import sweep

    c = web.client()
    tok = started_practice(web, c)
    web.clock.advance(120)
    out = sweep.run_committed(web.app.state.sessions, web.app.state.studies, web.clock)
    assert out["games_abandoned"] == 1 and out["games_timed_out"] == 0
    assert web.play_row(tok).outcome == "abandoned"

    tok = c.post("/api/s/t/practice").json()["game"]
    c.post(f"/api/games/{tok}/start")
    web.clock.advance(55)
    c.post("/api/s/t/ping")                   # the page is there 5 s before the deadline
    web.clock.advance(10)
    assert sweep.run_committed(web.app.state.sessions, web.app.state.studies, web.clock)["games_timed_out"] == 0
    web.clock.advance(10)                     # the sweep decides once the page's own call could have come
    out = sweep.run_committed(web.app.state.sessions, web.app.state.studies, web.clock)
    assert out["games_timed_out"] == 1 and web.play_row(tok).outcome == "timeout"


def test_abandoned_scored_slots_are_released_and_refilled_on_return(web):
    c = web.client()
    join(c)
    c.post("/api/s/t/scored")
    first = c.get("/api/s/t/session").json()["current"]["game"]
    c.post(f"/api/games/{first}/start")
    play_to_goal(web, c, first)
    web.clock.advance(31 * 60)            # release_after_min = 30
    other = web.client()
    join(other, "participant=p2")
    other.post("/api/s/t/scored")          # the sweep runs on assignment
    with web.db() as db:
        p1 = db.scalar(select(m.Participant).where(m.Participant.external_id == "p1"))
        assert p1.state == m.TIMED_OUT
        st = sorted(x.status for x in p1.plays)
        assert st == ["finished", "released", "released", "released"]
        p2 = db.scalar(select(m.Participant).where(m.Participant.external_id == "p2"))
        p2_keys = {x.game_key for x in p2.plays}
        released = {x.game_key for x in p1.plays if x.status == "released"}
        assert released <= p2_keys                     # the released games went to p2 (load 0)
    s = c.get("/api/s/t/session").json()               # p1 comes back
    assert s["state"] == "playing" and s["scored_total"] == 4 and s["scored_done"] == 1
    with web.db() as db:
        p1 = db.scalar(select(m.Participant).where(m.Participant.external_id == "p1"))
        live = [x for x in p1.plays if x.status != "released"]
        assert sorted(x.game.difficulty for x in live) == [1, 2, 3, 4]
        assert "back_after_timeout" in [e.kind for e in db.scalars(select(m.Event))]


def test_withdraw(web):
    c = web.client()
    join(c)
    c.post("/api/s/t/scored")
    r = c.post("/s/t/withdraw", follow_redirects=False)
    assert r.headers["location"] == "/s/t/withdrawn"
    assert "withdrawn" in c.get("/s/t/withdrawn").text
    assert c.get("/api/s/t/session").json()["phase"] == "withdrawn"
    cur_games = c.get("/s/t/play", follow_redirects=False)
    assert cur_games.status_code == 303
    with web.db() as db:
        p = db.scalar(select(m.Participant))
        assert p.state == m.WITHDRAWN and all(x.status == "released" for x in p.plays)
    assert c.post("/api/s/t/practice").json()["error"] == "withdrawn"


def test_fixed_completion_code_and_redirect(dataset, tmp_path):
    web = make_web(tmp_path, dataset.path, per_difficulty={1: 1}, code="C0DE42",
                   redirect_url="https://example.org/done?cc={code}")
    c = web.client()
    join(c)
    c.post("/api/s/t/scored")
    cur = c.get("/api/s/t/session").json()["current"]
    c.post(f"/api/games/{cur['game']}/start")
    play_to_goal(web, c, cur["game"])
    page = c.get("/s/t/done").text
    assert "C0DE42" in page and "https://example.org/done?cc=C0DE42" in page


# ---- bad requests: clear 4xx JSON, nothing changed --------------------------------------------

def snapshot(web: Web) -> tuple:
    with web.db() as db:
        plays = [(p.token, p.status, p.outcome, p.n_moves, p.deadline_at) for p in db.scalars(select(m.Play))]
        moves = [(x.play_id, x.step, x.action) for x in db.scalars(select(m.Move))]
        parts = [(p.state, p.last_seen_at) for p in db.scalars(select(m.Participant))]
    return plays, moves, parts


@pytest.mark.parametrize("body, status, code, says", [
    ({"step": 0, "action": 8}, 422, "invalid_request", "unknown action 8"),
    ({"step": 0, "action": -1}, 422, "invalid_request", "unknown action -1"),
    ({"step": 0, "action": "2"}, 422, "invalid_request", "action"),
    ({"step": 0, "action": 2.0}, 422, "invalid_request", "action"),
    ({"step": 0}, 422, "invalid_request", "action: required"),
    ({"action": 1}, 422, "invalid_request", "step: required"),
    ({"step": 0, "action": 1, "goal": [1, 1]}, 422, "invalid_request", "goal: unknown field"),
    ({"step": 0, "action": 1, "reaction_ms": -5}, 422, "invalid_request", "reaction_ms"),
    ({"step": -1, "action": 1}, 422, "invalid_request", "step"),
    ([0, 1], 422, "invalid_request", "JSON object"),
    ({"step": 3, "action": 1}, 409, "wrong_step", "step 1"),
    ({"step": 0, "action": 5}, 409, "step_taken", "already played"),
])
def test_bad_moves_change_nothing(web, body, status, code, says):
    c = web.client()
    tok = started_practice(web, c)
    first = away(web, tok)
    assert move_req(c, tok, 0, first).status_code == 200
    web.clock.advance(1)
    if code == "step_taken":
        body = {**body, "action": (first + 1) % 8}
    before = snapshot(web)
    r = c.post(f"/api/games/{tok}/moves", json=body)
    assert r.status_code == status, r.text
    assert r.headers["content-type"] == "application/json"
    assert r.json()["error"] == code and says in r.json()["detail"]
    assert snapshot(web) == before


def test_malformed_json_and_wrong_content(web):
    c = web.client()
    tok = started_practice(web, c)
    before = snapshot(web)
    r = c.post(f"/api/games/{tok}/moves", content=b'{"step": 0, "action": ', headers={"content-type": "application/json"})
    assert r.status_code == 422 and "not valid JSON" in r.json()["detail"]
    r = c.post(f"/api/games/{tok}/moves", content=b"step=0&action=1",
               headers={"content-type": "application/x-www-form-urlencoded"})
    assert r.status_code == 422
    assert snapshot(web) == before


def test_repeated_step_counts_once(web):
    c = web.client()
    tok = started_practice(web, c)
    a = move_req(c, tok, 0, 3)
    b = move_req(c, tok, 0, 3)
    assert a.status_code == b.status_code == 200
    assert a.json()["repeated"] is False and b.json()["repeated"] is True
    assert a.json()["position"] == b.json()["position"] and b.json()["moves_made"] == 1
    assert len(web.play_row(tok).moves) == 1


def test_oversized_requests_are_refused(web):
    c = web.client()
    tok = started_practice(web, c)
    before = snapshot(web)
    big = b'{"step": 0, "action": 1, "pad": "' + b"x" * 20_000 + b'"}'
    r = c.post(f"/api/games/{tok}/moves", content=big, headers={"content-type": "application/json"})
    assert r.status_code == 413 and r.json()["error"] == "too_large"

    def chunks():   # no declared length: the limit still holds
        for _ in range(40):
            yield b"x" * 1000

    r = c.post(f"/api/games/{tok}/moves", content=chunks(), headers={"content-type": "application/json"})
    assert r.status_code == 413
    r = c.post("/s/t/consent", data={"decision": "accept", "participant": "x" * 20_000})
    assert r.status_code == 413
    assert snapshot(web) == before


def test_moves_on_finished_unstarted_foreign_and_unknown_games(web):
    a, b = web.client(), web.client()
    join(a, "participant=alice")
    join(b, "participant=bob")
    ta = a.post("/api/s/t/practice").json()["game"]
    r = move_req(a, ta, 0, 1)
    assert r.status_code == 409 and r.json()["error"] == "not_started"
    a.post(f"/api/games/{ta}/start")
    before = snapshot(web)
    for method, path in (("post", f"/api/games/{ta}/moves"), ("get", f"/api/games/{ta}"),
                         ("post", f"/api/games/{ta}/start"), ("post", f"/api/games/{ta}/timeout")):
        kw = {"json": {"step": 0, "action": 1}} if method == "post" else {}
        r = getattr(b, method)(path, **kw)
        assert r.status_code == 403 and r.json()["error"] == "not_your_game", path
    img = a.get(f"/api/games/{ta}").json()["current_image"]
    assert b.get(img).status_code == 403
    r = move_req(b, "no-such-token", 0, 1)
    assert r.status_code == 404 and r.json()["error"] == "not_found"
    assert b.get("/api/img/AAAAAAAAAAAAAAAAAAAAAAAA").status_code == 404
    r = web.client().post(f"/api/games/{ta}/moves", json={"step": 0, "action": 1})
    assert r.status_code == 401 and r.json()["error"] == "no_session"
    assert snapshot(web) == before
    play_to_goal(web, a, ta)
    r = move_req(a, ta, 99, 1)
    assert r.status_code == 409 and r.json()["error"] == "game_over"


def test_unknown_api_route_and_method_are_json(web):
    c = web.client()
    r = c.get("/api/nothing")
    assert r.status_code == 404 and r.json()["error"] == "not_found"
    r = c.get("/api/games/abc/moves")
    assert r.status_code == 405 and r.json()["error"] == "method_not_allowed"


def test_page_events_are_stored(web):
    c = web.client()
    tok = started_practice(web, c)
    r = c.post("/api/s/t/events", json={"kind": "focus_lost", "client_ms": 1234.5, "game": tok,
                                         "detail": {"navigation": "reload"}})
    assert r.status_code == 204
    assert c.post("/api/s/t/events", json={"kind": "reload", "client_ms": 10}).status_code == 204
    assert c.post("/api/s/t/events", json={"kind": "hack"}).status_code == 422
    assert c.post("/api/s/t/events", json={"kind": "hidden", "game": "nope"}).status_code == 404
    assert c.post("/api/s/t/ping").status_code == 204
    with web.db() as db:
        ev = db.scalars(select(m.Event).where(m.Event.kind.in_(["focus_lost", "reload"]))).all()
        assert [(e.kind, e.client_ms, e.play_id is not None) for e in ev] == [("focus_lost", 1234.5, True),
                                                                               ("reload", 10.0, False)]
        assert ev[0].detail == {"navigation": "reload"}


def test_starting_a_game_out_of_turn_is_refused(web):
    c = web.client()
    join(c)
    c.post("/api/s/t/scored")
    with web.db() as db:
        later = db.scalars(select(m.Play).order_by(m.Play.ordinal.desc())).first().token
    r = c.post(f"/api/games/{later}/start")
    assert r.status_code == 409 and r.json()["error"] == "not_next"


def test_closed_study_takes_no_one_new_but_lets_participants_finish(web):
    c = web.client()
    join(c)
    with web.db() as db:
        db.get(m.Study, "t").is_open = False
        db.commit()
    r = web.client().get("/s/t?participant=newcomer")
    assert "This study is closed" in r.text and "consent-accept" not in r.text
    r = web.client().post("/s/t/consent", data={"decision": "accept", "participant": "newcomer"})
    assert "This study is closed" in r.text
    assert c.get("/s/t", follow_redirects=False).headers["location"] == "/s/t/instructions"
    assert c.post("/api/s/t/practice").status_code == 200
    assert web.count(m.Participant) == 1


def test_the_instructions_lead_back_to_a_running_game(web):
    """Back from the game page (or a typed address) reaches the instructions while the clock
    runs: the server sends the participant back to the game."""
    c = web.client()
    join(c)
    g = c.post("/api/s/t/practice").json()
    assert c.get("/s/t/instructions", follow_redirects=False).status_code == 200     # not yet started
    c.post(f"/api/games/{g['game']}/start")
    r = c.get("/s/t/instructions", follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"] == "/s/t/play"
