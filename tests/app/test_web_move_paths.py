"""The ordinary move and the ordinary start have two implementations: SQL Core
(app/services/next_move.py, the fast paths) and the ORM (games.move and games.start, every other
case); on PostgreSQL a move that does not end its game has a third, one statement without a
transaction (try_move_at_once). Random studies played each way, with the same clock and the same
assignment, must give the same answers and store the same rows."""

from __future__ import annotations

import random
import warnings

import pytest
from sqlalchemy import select

warnings.filterwarnings("ignore", message=".*httpx.*", category=DeprecationWarning)
from fastapi.testclient import TestClient  # noqa: E402

from app import models as m  # noqa: E402
from app.main import create_app  # noqa: E402
from app.services import assignment, next_move  # noqa: E402
from app.settings import Settings  # noqa: E402
from helpers import FakeClock, build_test_dataset, study_toml  # noqa: E402
from pgtest import backend, db_url  # noqa: E402

ON_POSTGRES = backend() == "postgresql"
MOVE_PATH = "try_move_at_once" if ON_POSTGRES else "try_move"     # the ordinary move's first try


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return build_test_dataset(tmp_path_factory.mktemp("data"))


def normal(view: dict) -> dict:
    """A game view without its random names (tokens), which differ from run to run."""
    v = {k: x for k, x in view.items() if k not in ("game", "current_image", "goal_image", "seen")}
    if "seen" in view:
        v["seen"] = sorted(tuple(s["cell"]) for s in view["seen"])
    return v


def session(c) -> dict:
    """The session view, without its game's random names."""
    s = c.get("/api/s/t/session").json()
    return {**s, "current": s.get("current") and normal(s["current"])}


def play_study(tmp_path, dataset, monkeypatch, seed: int, fast: bool, store_practice: bool = True,
               at_once: bool = True):
    """One participant plays a practice game and every scored game with random moves, pauses,
    retried and late moves (`fast`: through the Core paths; `at_once`: PostgreSQL's single-statement
    move among them). Returns (the answers, the stored rows)."""
    rng = random.Random(seed)
    pick = random.Random(seed + 1000)          # the assignment's draws, the same in both runs
    for name in ("random", "shuffle", "choice", "sample", "randrange"):
        monkeypatch.setattr(assignment._rng, name, getattr(pick, name))
    if not (fast and at_once):
        monkeypatch.setattr(next_move, "try_move_at_once", lambda *a, **k: None)
    if not fast:
        monkeypatch.setattr(next_move, "try_move", lambda *a, **k: None)
        monkeypatch.setattr(next_move, "try_start", lambda *a, **k: None)
        monkeypatch.setattr(next_move, "try_session", lambda *a, **k: None)
    clock = FakeClock()
    tmp_path.mkdir(parents=True, exist_ok=True)
    f = tmp_path / "study.toml"
    f.write_text(study_toml(dataset.path, time_limit_s=20, store_practice=store_practice))
    app = create_app(Settings(database_url=db_url(tmp_path), studies=[f]), clock=clock)
    c = TestClient(app, base_url="http://testserver")
    c.post("/s/t/consent", data={"decision": "accept", "participant": "p1"}, follow_redirects=False)
    answers = []

    def last_seen():
        with app.state.sessions() as db:
            return db.scalar(select(m.Participant.last_seen_at))

    def play(g: dict) -> None:
        clock.advance(rng.choice([0.5, 12.0]))
        answers.append((session(c), last_seen()))                 # the page of a game not started
        if rng.random() < 0.3:                                    # a while on the game's page first
            clock.advance(rng.choice([2.0, 12.0]))
        g = c.post(f"/api/games/{g['game']}/start").json()
        answers.append(normal(g))
        with app.state.sessions() as db:                      # what the start wrote, as it wrote it
            answers.append(db.execute(select(m.Participant.last_seen_at, m.Play.started_at, m.Play.deadline_at)
                                      .join(m.Play).where(m.Play.token == g["game"])).one())
        if rng.random() < 0.2:                                    # started twice (a second tab)
            answers.append(normal(c.post(f"/api/games/{g['game']}/start").json()))
        while g["status"] == "playing":
            clock.advance(rng.choice([0.4, 1.5, 3.0, 11.0]))       # 11 s: the last-seen time is written
            step = g["moves_made"]
            r = c.post(f"/api/games/{g['game']}/moves", json={"step": step, "action": rng.randrange(8),
                                                               "reaction_ms": rng.choice([None, 420.5])})
            answers.append((r.status_code, normal(r.json()) if r.status_code == 200 else r.json()))
            if r.status_code != 200:                              # time up: the game is over
                g = c.get(f"/api/games/{g['game']}").json()
                answers.append(normal(g))
                break
            if rng.random() < 0.1:                                # the page reloaded mid-game
                answers.append(session(c))
            if rng.random() < 0.2:                                # a retried request
                again = c.post(f"/api/games/{g['game']}/moves", json={"step": step, "action": 0})
                answers.append((again.status_code, again.json().get("error")))
            g = r.json()

    answers.append(session(c))
    play(c.post("/api/s/t/practice").json())
    answers.append(session(c))
    c.post("/api/s/t/scored")
    with app.state.sessions() as db:                      # a scored game that is not the next one
        last = db.scalar(select(m.Play.token).where(m.Play.practice.is_(False)).order_by(m.Play.ordinal.desc()))
    r = c.post(f"/api/games/{last}/start")
    answers.append((r.status_code, r.json().get("error")))
    while (s := c.get("/api/s/t/session").json()).get("current") is not None:
        answers.append(session(c))
        play(s["current"])
    answers.append(s)
    with app.state.sessions() as db:
        rows = {
            "moves": db.execute(select(m.Play.ordinal, m.Move.step, m.Move.action, m.Move.from_row, m.Move.from_col,
                                       m.Move.to_row, m.Move.to_col, m.Move.outcome, m.Move.server_at,
                                       m.Move.reaction_ms, m.Move.time_left_s, m.Move.probs, m.Move.think_ms)
                                .join(m.Play).order_by(m.Play.ordinal, m.Move.step)).all(),
            "plays": db.execute(select(m.Play.ordinal, m.Play.game_key, m.Play.status, m.Play.outcome,
                                       m.Play.n_moves, m.Play.final_row, m.Play.final_col, m.Play.started_at,
                                       m.Play.ended_at).order_by(m.Play.ordinal)).all(),
            "tokens": db.execute(select(m.Play.ordinal, m.PatchToken.role, m.PatchToken.row, m.PatchToken.col)
                                 .join(m.Play, m.Play.id == m.PatchToken.play_id)
                                 .order_by(m.Play.ordinal, m.PatchToken.role, m.PatchToken.row,
                                           m.PatchToken.col)).all(),
            "participant": db.execute(select(m.Participant.state, m.Participant.last_seen_at,
                                             m.Participant.finished_at)).all(),
            "events": db.execute(select(m.Event.kind, m.Event.at, m.Event.play_id, m.Event.detail)
                                 .order_by(m.Event.at, m.Event.kind)).all(),
        }
    app.state.sessions.dispose()
    return answers, rows


@pytest.mark.parametrize("seed", [1, 2, 3, 4])
def test_fast_and_orm_moves_agree(tmp_path, dataset, monkeypatch, seed):
    fast = play_study(tmp_path / "fast", dataset, monkeypatch, seed, fast=True, store_practice=seed % 2 == 0)
    monkeypatch.undo()
    slow = play_study(tmp_path / "slow", dataset, monkeypatch, seed, fast=False, store_practice=seed % 2 == 0)
    assert fast[0] == slow[0]
    for table in fast[1]:
        assert fast[1][table] == slow[1][table], table
    assert fast[1]["participant"][0].state == m.FINISHED
    assert any(x[0] == 200 for x in fast[0] if isinstance(x, tuple))


@pytest.mark.skipif(not ON_POSTGRES, reason="the single-statement move is PostgreSQL's (AIRLOC_TEST_DATABASE=postgresql)")
@pytest.mark.parametrize("seed", [5, 6])
def test_at_once_and_locked_moves_agree(tmp_path, dataset, monkeypatch, seed):
    at_once = play_study(tmp_path / "once", dataset, monkeypatch, seed, fast=True)
    monkeypatch.undo()
    locked = play_study(tmp_path / "locked", dataset, monkeypatch, seed, fast=True, at_once=False)
    assert at_once[0] == locked[0]
    for table in at_once[1]:
        assert at_once[1][table] == locked[1][table], table


def seeded_assignment(monkeypatch, seed: int) -> None:
    """The assignment's draws from a seeded generator (the same games every run)."""
    pick = random.Random(seed)
    for name in ("random", "shuffle", "choice", "sample", "randrange"):
        monkeypatch.setattr(assignment._rng, name, getattr(pick, name))


def spied(tmp_path, dataset, monkeypatch, path: str):
    """An app whose Core path `path` (a next_move function) records what it returned, with a
    participant consented in one browser: (app, the browser, the list of returns). The practice
    game is one that its first moves right (2) or down-left (5) do not win, so a first move is an
    ordinary one that does not end the game."""
    seeded_assignment(monkeypatch, 7)
    taken = []
    real = getattr(next_move, path)
    monkeypatch.setattr(next_move, path, lambda *a, **k: taken.append(r := real(*a, **k)) or r)
    f = tmp_path / "study.toml"
    f.write_text(study_toml(dataset.path))
    app = create_app(Settings(database_url=db_url(tmp_path), studies=[f]), clock=FakeClock())
    c = TestClient(app, base_url="http://testserver")
    c.post("/s/t/consent", data={"decision": "accept", "participant": "p1"}, follow_redirects=False)
    return app, c, taken


def test_answers_written_in_the_handler_are_fastapis(tmp_path, dataset, monkeypatch):
    """The game API writes its response model's JSON in the handler's thread (app/routes/game.py,
    `lean`); handing FastAPI the plain views instead gives the same answers and rows."""
    from app.routes import game as game_routes
    ours = play_study(tmp_path / "lean", dataset, monkeypatch, 7, fast=True)
    monkeypatch.undo()
    monkeypatch.setattr(game_routes, "lean", lambda model, view: view)
    theirs = play_study(tmp_path / "fastapi", dataset, monkeypatch, 7, fast=True)
    assert ours == theirs


def test_a_game_request_takes_one_trip_to_the_thread_pool(tmp_path, dataset, monkeypatch):
    """Each trip wakes a worker thread and then the event loop, contended for the interpreter lock
    at a launch: a game request makes one (its handler), not a second one for FastAPI's response
    validation."""
    import fastapi.dependencies.utils as fastapi_deps
    import fastapi.routing as fastapi_routing
    trips = []
    for module in (fastapi_routing, fastapi_deps):
        real = module.run_in_threadpool

        async def counted(func, *args, _real=real, **kwargs):
            trips.append(func)
            return await _real(func, *args, **kwargs)
        monkeypatch.setattr(module, "run_in_threadpool", counted)
    f = tmp_path / "study.toml"
    f.write_text(study_toml(dataset.path))
    app = create_app(Settings(database_url=db_url(tmp_path), studies=[f]))
    c = TestClient(app, base_url="http://testserver")
    c.post("/s/t/consent", data={"decision": "accept", "participant": "p1"}, follow_redirects=False)

    def one_trip(method: str, url: str, **kw):
        trips.clear()
        r = c.request(method, url, **kw)
        assert r.status_code == 200, (url, r.text)
        assert len(trips) == 1, (url, trips)
        return r.json()

    g = one_trip("POST", "/api/s/t/practice")
    one_trip("GET", "/api/s/t/session")
    g = one_trip("POST", f"/api/games/{g['game']}/start")
    one_trip("POST", f"/api/games/{g['game']}/moves", json={"step": 0, "action": 2})
    one_trip("GET", f"/api/games/{g['game']}")
    one_trip("POST", f"/api/games/{g['game']}/timeout")
    app.state.sessions.dispose()


def test_fast_path_is_taken(tmp_path, dataset, monkeypatch):
    """The ordinary move goes through the Core path (the equality above would hold trivially
    if it never did)."""
    app, c, taken = spied(tmp_path, dataset, monkeypatch, MOVE_PATH)
    g = c.post(f"/api/games/{c.post('/api/s/t/practice').json()['game']}/start").json()
    assert c.post(f"/api/games/{g['game']}/moves", json={"step": 0, "action": 2}).status_code == 200
    assert c.post(f"/api/games/{g['game']}/moves", json={"step": 0, "action": 2}).json()["repeated"] is True
    other = TestClient(app, base_url="http://testserver")
    assert other.post(f"/api/games/{g['game']}/moves", json={"step": 1, "action": 2}).status_code == 401
    assert [x is not None for x in taken] == [True, False, False]
    app.state.sessions.dispose()


def test_fast_start_is_taken(tmp_path, dataset, monkeypatch):
    """The ordinary start goes through the Core path; another browser's and a second start go
    through the ORM (and get its answers)."""
    app, c, taken = spied(tmp_path, dataset, monkeypatch, "try_start")
    token = c.post("/api/s/t/practice").json()["game"]
    other = TestClient(app, base_url="http://testserver")
    assert other.post(f"/api/games/{token}/start").status_code == 401
    first = c.post(f"/api/games/{token}/start")
    assert first.status_code == 200 and first.json()["status"] == m.STARTED
    again = c.post(f"/api/games/{token}/start").json()
    assert normal(again) == normal(first.json()) and again["goal_image"] == first.json()["goal_image"]
    assert [x is not None for x in taken] == [False, True, False]
    app.state.sessions.dispose()


def test_fast_session_view_is_taken_between_games_only(tmp_path, dataset, monkeypatch):
    app, c, taken = spied(tmp_path, dataset, monkeypatch, "try_session")
    assert TestClient(app, base_url="http://testserver").get("/api/s/t/session").status_code == 401  # no cookie
    assert "current" not in c.get("/api/s/t/session").json()              # consented, no game yet
    token = c.post("/api/s/t/practice").json()["game"]
    assert c.get("/api/s/t/session").json()["current"]["game"] == token   # assigned, not started
    c.post(f"/api/games/{token}/start")
    assert c.get("/api/s/t/session").json()["current"]["status"] == m.STARTED   # running: the ORM's
    assert [x is not None for x in taken] == [False, True, True, False]
    app.state.sessions.dispose()


def test_a_games_history_is_read_again_once_another_worker_has_moved(tmp_path, dataset, monkeypatch):
    """The Core path keeps a game's moves and tokens from its start and its last move
    (next_move.RECENT) and uses them only while the move count read with the play still matches.
    A move made elsewhere (another worker; here the ORM path, which leaves the memo behind)
    raises the count, so the next move reads the history from the database and answers as if
    there were no memo."""
    pick = random.Random(7)                    # a practice game these four moves do not win
    for name in ("random", "shuffle", "choice", "sample", "randrange"):
        monkeypatch.setattr(assignment._rng, name, getattr(pick, name))
    got = []                                   # (which memo lookup, did it answer)
    for kind in ("get", "latest"):               # (latest: PostgreSQL's single statement, the play too)
        real = getattr(next_move.RECENT, kind)
        monkeypatch.setattr(next_move.RECENT, kind,
                            lambda *a, _real=real, _kind=kind: got.append((_kind, (r := _real(*a)) is not None)) or r)
    f = tmp_path / "study.toml"
    f.write_text(study_toml(dataset.path, time_limit_s=600))
    app = create_app(Settings(database_url=db_url(tmp_path), studies=[f]), clock=FakeClock())
    c = TestClient(app, base_url="http://testserver")
    c.post("/s/t/consent", data={"decision": "accept", "participant": "p1"}, follow_redirects=False)
    g = c.post(f"/api/games/{c.post('/api/s/t/practice').json()['game']}/start").json()

    def move(step, action):
        r = c.post(f"/api/games/{g['game']}/moves", json={"step": step, "action": action})
        assert r.status_code == 200, r.text
        return r.json()

    move(0, 2)                                   # the memo of the start
    move(1, 2)                                   # the memo of move 0
    with monkeypatch.context() as orm_only:
        orm_only.setattr(next_move, "try_move", lambda *a, **k: None)
        orm_only.setattr(next_move, "try_move_at_once", lambda *a, **k: None)
        elsewhere = move(2, 4)                   # as another worker would: the memo is now behind
    after = move(3, 6)
    if ON_POSTGRES:     # the memo's play is a move behind, so the play is read, and its history
        assert got == [("latest", True)] * 3 + [("get", False)]
    else:
        assert got == [("get", True), ("get", True), ("get", False)]
    next_move.RECENT.clear()
    fresh = c.get(f"/api/games/{g['game']}").json()
    assert normal(after) == {**normal(fresh), "repeated": False}      # path, seen cells, position, image
    assert elsewhere["moves_made"] == 3 and after["moves_made"] == 4
    with app.state.sessions() as db:
        steps = db.scalars(select(m.Move.step).order_by(m.Move.step)).all()
    assert steps == [0, 1, 2, 3]
    app.state.sessions.dispose()


def writes_counted(app, monkeypatch) -> dict:
    """Count the app's write transactions, and mark the thread inside one (`inside()`)."""
    from contextlib import contextmanager
    import threading

    db, real = app.state.db, app.state.db.write
    seen, mark = {"writes": 0}, threading.local()

    @contextmanager
    def write():
        seen["writes"] += 1
        mark.on = True
        try:
            with real() as s:
                yield s
        finally:
            mark.on = False
    monkeypatch.setattr(db, "write", write)
    seen["inside"] = lambda: getattr(mark, "on", False)
    return seen


def test_game_views_are_rendered_outside_the_write_transaction(tmp_path, dataset, monkeypatch):
    """The Core start and move render their view (the inline patch image, cut and PNG-encoded)
    once committed: the write lock, which every other write waits for, holds only statements."""
    f = tmp_path / "study.toml"
    f.write_text(study_toml(dataset.path, time_limit_s=600))
    app = create_app(Settings(database_url=db_url(tmp_path), studies=[f]), clock=FakeClock())
    c = TestClient(app, base_url="http://testserver")
    c.post("/s/t/consent", data={"decision": "accept", "participant": "p1"}, follow_redirects=False)
    seen = writes_counted(app, monkeypatch)
    images, calls = app.state.studies["t"].images, []
    real_png = images.png
    monkeypatch.setattr(images, "png", lambda *a: calls.append(seen["inside"]()) or real_png(*a))
    g = c.post(f"/api/games/{c.post('/api/s/t/practice').json()['game']}/start").json()
    g = c.post(f"/api/games/{g['game']}/moves", json={"step": 0, "action": 2}).json()
    assert g["current_image_data"].startswith("data:image/png;base64,")
    assert calls == [False, False]              # the start's and the move's patch, both after the commit
    app.state.sessions.dispose()


def test_page_views_write_only_when_the_participant_is_due_to_be_seen(tmp_path, dataset, monkeypatch):
    """The entry link and the study's pages write nothing unless presence.touch has something to
    write (the last-seen time every TOUCH_EVERY, a participant back after a timeout): a read
    transaction, no write lock. When it is due, the page writes it."""
    clock = FakeClock()
    f = tmp_path / "study.toml"
    f.write_text(study_toml(dataset.path, time_limit_s=600))
    app = create_app(Settings(database_url=db_url(tmp_path), studies=[f]), clock=clock)
    c = TestClient(app, base_url="http://testserver")
    assert TestClient(app, base_url="http://testserver").get("/s/t?participant=new").status_code == 200
    c.post("/s/t/consent", data={"decision": "accept", "participant": "p1"}, follow_redirects=False)
    seen = writes_counted(app, monkeypatch)

    def last_seen():
        with app.state.sessions() as db:
            p = db.scalar(select(m.Participant).where(m.Participant.external_id == "p1"))
            return p.last_seen_at, p.state

    consented = last_seen()[0]
    for url in ("/s/t/instructions", "/s/t/play", "/s/t?participant=p1"):
        assert c.get(url, follow_redirects=False).status_code in (200, 303)
    assert seen["writes"] == 0 and last_seen()[0] == consented
    clock.advance(11)
    assert c.get("/s/t/instructions").status_code == 200
    assert seen["writes"] == 1 and last_seen()[0] == clock.now
    with app.state.sessions() as db:            # as the release after absence leaves them
        p = db.scalar(select(m.Participant).where(m.Participant.external_id == "p1"))
        p.state = m.TIMED_OUT
        db.commit()
    assert c.get("/s/t/instructions").status_code == 200
    assert seen["writes"] == 2 and last_seen()[1] == m.CONSENTED      # back: restored, in a write
    app.state.sessions.dispose()


@pytest.mark.skipif(not ON_POSTGRES, reason="the single-statement move is PostgreSQL's (AIRLOC_TEST_DATABASE=postgresql)")
def test_a_move_made_meanwhile_leaves_the_single_statement_move_unwritten(tmp_path, dataset, monkeypatch):
    """try_move_at_once reads the play without a lock; its one statement writes only if the
    play's move count is still the one it read. Here a second tab's copy of the same move is
    stored between the read and the statement: the statement writes nothing, and the locked path
    answers the first request as the repeat it now is. One move stored, no error."""
    app, c, taken = spied(tmp_path, dataset, monkeypatch, "try_move_at_once")
    token = c.post(f"/api/games/{c.post('/api/s/t/practice').json()['game']}/start").json()["game"]
    real_played, raced = next_move._played, []

    def played_after_another_tab(*kinds):
        if not raced:                             # once: the other tab's request, played to its commit
            raced.append(True)
            from app.services import game_api
            with monkeypatch.context() as locked_only:
                locked_only.setattr(next_move, "try_move_at_once", lambda *a, **k: None)
                other = game_api.move(app.state.db, app.state.studies, token, dict(c.cookies), 0, 5, None,
                                      app.state.services.clock())
            raced.append(other)
        return real_played(*kinds)
    monkeypatch.setattr(next_move, "_played", played_after_another_tab)
    r = c.post(f"/api/games/{token}/moves", json={"step": 0, "action": 5})
    assert r.status_code == 200 and r.json()["repeated"] is True and r.json()["moves_made"] == 1
    assert raced[1]["repeated"] is False and raced[1]["status"] == "playing" and taken == [None]
    with app.state.sessions() as db:
        assert db.execute(select(m.Move.step, m.Move.action)).all() == [(0, 5)]
        assert db.scalar(select(m.Play.n_moves).where(m.Play.token == token)) == 1
    app.state.sessions.dispose()


@pytest.mark.skipif(not ON_POSTGRES, reason="the single-statement move is PostgreSQL's (AIRLOC_TEST_DATABASE=postgresql)")
def test_the_move_that_ends_a_game_takes_the_locked_path(tmp_path, dataset, monkeypatch):
    """A move that ends its game (and may finish the participant) is played in a write
    transaction: the single-statement path declines it before writing."""
    app, c, taken = spied(tmp_path, dataset, monkeypatch, "try_move_at_once")
    g = c.post(f"/api/games/{c.post('/api/s/t/practice').json()['game']}/start").json()
    while g["status"] == "playing":
        g = c.post(f"/api/games/{g['game']}/moves", json={"step": g["moves_made"], "action": 0}).json()
    assert [x is not None for x in taken] == [True] * (g["moves_made"] - 1) + [False]
    with app.state.sessions() as db:
        assert db.scalar(select(m.Play.status).where(m.Play.token == g["game"])) == m.DONE
        assert len(db.scalars(select(m.Move.id)).all()) == g["moves_made"]
    app.state.sessions.dispose()


@pytest.mark.skipif(not ON_POSTGRES, reason="the single-statement move is PostgreSQL's (AIRLOC_TEST_DATABASE=postgresql)")
def test_a_running_games_next_move_is_one_statement(tmp_path, dataset, monkeypatch):
    """The memo keeps the play's row from the start and from each move of this process, so the
    next move of the game sends only its own statement (no read of the play)."""
    from sqlalchemy import event
    app, c, taken = spied(tmp_path, dataset, monkeypatch, "try_move_at_once")
    token = c.post(f"/api/games/{c.post('/api/s/t/practice').json()['game']}/start").json()["game"]
    sent = []
    listen = lambda conn, cursor, statement, *a: sent.append(statement)       # noqa: E731
    event.listen(app.state.db.read_engine, "before_cursor_execute", listen)
    for step, action in enumerate((2, 5)):
        sent.clear()
        assert c.post(f"/api/games/{token}/moves", json={"step": step, "action": action}).status_code == 200
        assert len(sent) == 1 and sent[0].lstrip().startswith("WITH played AS"), sent
    event.remove(app.state.db.read_engine, "before_cursor_execute", listen)
    assert [x is not None for x in taken] == [True, True]
    app.state.sessions.dispose()


@pytest.mark.skipif(not ON_POSTGRES, reason="the single-statement move is PostgreSQL's (AIRLOC_TEST_DATABASE=postgresql)")
@pytest.mark.parametrize("change", ["cookie", "timed_out"])
def test_a_participant_changed_since_the_memo_leaves_the_single_statement_unwritten(tmp_path, dataset, monkeypatch,
                                                                                      change):
    """What the memo's play says of its participant may be out of date: another worker resumed
    them in another browser (a new cookie) or released them after an absence. The statement
    checks both against the stored row, writes nothing, and the locked path answers from what
    is stored: the old browser is refused (401: its cookie is nobody's now); the participant back after a timeout is played as
    games.move plays them."""
    app, c, taken = spied(tmp_path, dataset, monkeypatch, "try_move_at_once")
    token = c.post(f"/api/games/{c.post('/api/s/t/practice').json()['game']}/start").json()["game"]
    assert c.post(f"/api/games/{token}/moves", json={"step": 0, "action": 2}).status_code == 200
    with app.state.sessions() as db:             # as another worker would leave the participant
        p = db.scalar(select(m.Participant).where(m.Participant.external_id == "p1"))
        if change == "cookie":
            p.cookie_hash = "0" * 64
        else:
            p.state = m.TIMED_OUT
        db.commit()
    r = c.post(f"/api/games/{token}/moves", json={"step": 1, "action": 5})
    assert taken[-1] is None and next_move.RECENT.latest(token) is None
    with app.state.sessions() as db:
        stored = db.scalars(select(m.Move.step).join(m.Play).where(m.Play.token == token)).all()
    if change == "cookie":
        assert r.status_code == 401 and stored == [0]       # (no participant holds that cookie now)
    else:
        assert r.status_code == 200 and r.json()["moves_made"] == 2 and stored == [0, 1]
    app.state.sessions.dispose()


@pytest.mark.skipif(not ON_POSTGRES, reason="the bound is for PostgreSQL's study row lock (AIRLOC_TEST_DATABASE=postgresql)")
def test_at_most_two_assignments_of_a_process_hold_threads(tmp_path, dataset, monkeypatch):
    """The scored assignment waits for the study's lock: a process lets ASSIGNING_AT_ONCE of its
    pool's threads do it, the rest wait on the event loop holding no thread, and one that has
    not had its turn within the write wait gets a 503 with Retry-After."""
    import asyncio
    import threading
    import time

    import httpx
    from app.routes import game as game_routes
    from app.services import game_api
    inside, most, lock = [0], [0], threading.Lock()

    def slow_assignment(*a, **k):
        with lock:
            inside[0] += 1
            most[0] = max(most[0], inside[0])
        time.sleep(1.5)                   # (longer than the write wait)
        with lock:
            inside[0] -= 1
        return {"state": "playing", "phase": "scored", "practice_played": 1, "scored_total": 2, "scored_done": 0,
                "current": None}
    monkeypatch.setattr(game_api, "begin_scored", slow_assignment)
    f = tmp_path / "study.toml"
    f.write_text(study_toml(dataset.path))
    app = create_app(Settings(database_url=db_url(tmp_path), studies=[f], write_wait_s=0.5))

    async def launch(n: int) -> list[httpx.Response]:
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://testserver",
                                     timeout=30) as c:
            return await asyncio.gather(*(c.post("/api/s/t/scored") for _ in range(n)))
    replies = asyncio.run(launch(5))      # two assign; three wait 0.5 s for a turn, in vain
    assert most[0] == game_routes.ASSIGNING_AT_ONCE
    codes = sorted(r.status_code for r in replies)
    assert codes == [200, 200, 503, 503, 503], codes
    busy = next(r for r in replies if r.status_code == 503)
    assert busy.json()["error"] == "busy" and busy.headers["retry-after"]
    assert all(r.json()["phase"] == "scored" for r in replies if r.status_code == 200)
    app.state.sessions.dispose()
