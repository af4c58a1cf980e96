"""The researcher area: the login (generated or configured password, only a hash stored),
sessions that expire, CSRF-checked forms, nothing reachable without a researcher session
(a participant's cookie gives none), live progress, withdrawing and deleting a participant
(atomically), opening and closing a study (web and command line)."""

from __future__ import annotations

import io
import re
from urllib.parse import unquote_plus
import warnings
import zipfile
from pathlib import Path

import pytest
from sqlalchemy import func, select

warnings.filterwarnings("ignore", message=".*httpx.*")
from fastapi.testclient import TestClient  # noqa: E402

from app import models as m  # noqa: E402
from app.cli import main as cli  # noqa: E402
from app.main import create_app  # noqa: E402
from app.services import researcher as rs  # noqa: E402
from app.services import researcher_auth as auth  # noqa: E402
from app.settings import Settings  # noqa: E402
from helpers import (TEST_PASSWORD, FakeClock, agents_toml, build_test_dataset,  # noqa: E402
                         csrf_of, researcher_client, start_and_goal, study_toml)
from model.env.grid import chebyshev, move  # noqa: E402
from pgtest import db_url  # noqa: E402


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return build_test_dataset(tmp_path_factory.mktemp("data"))


def make_app(tmp_path: Path, dataset, clock=None, password: str | None = TEST_PASSWORD, extra: str = "", **settings):
    f = tmp_path / "study.toml"
    f.write_text(study_toml(dataset.path) + extra)
    s = Settings(database_url=db_url(tmp_path), studies=[f], researcher_password=password, **settings)
    return create_app(s, clock=clock or FakeClock())


def participant(app, who: str, games: int = 4, clock=None) -> TestClient:
    """A participant who plays `games` scored games (heading for the goal) through the API."""
    c = TestClient(app, base_url="http://testserver")
    c.get(f"/s/t?participant={who}")
    c.post("/s/t/consent", data={"decision": "accept", "participant": who})
    sess = c.post("/api/s/t/scored").json()
    for _ in range(games):
        g = sess["current"]
        pos, goal = start_and_goal(app, g["game"])
        c.post(f"/api/games/{g['game']}/start")
        for step in range(10):
            a = min(range(8), key=lambda a: chebyshev(move(pos, a), goal))
            r = c.post(f"/api/games/{g['game']}/moves", json={"step": step, "action": a, "reaction_ms": 500})
            pos = move(pos, a)
            if r.json()["status"] == "finished":
                break
        sess = c.get("/api/s/t/session").json()
    return c


def login(c: TestClient, password: str, next_url: str = "/researcher"):
    page = c.get("/researcher/login")
    token = re.search(r'name="login_token" value="([^"]+)"', page.text).group(1)
    return c.post("/researcher/login", data={"login_token": token, "username": "researcher", "password": password,
                                             "next": next_url}, follow_redirects=False)


PAGES = ["/researcher", "/researcher/studies/t", "/researcher/studies/t/games", "/researcher/studies/t/stats",
         "/researcher/studies/t/export", "/researcher/studies/t/agents", "/researcher/studies/t/participants/1",
         "/researcher/studies/t/replay/1", "/researcher/studies/t/report.md", "/researcher/studies/t/report.json",
         "/researcher/studies/t/export/moves.csv", "/researcher/studies/t/export/all.zip",
         "/researcher/studies/t/figures/success-by-difficulty.png"]
API = ["/researcher/api/studies/t/progress", "/researcher/api/studies/t/replay/1",
       "/researcher/img/t/play/1/area.png", "/researcher/img/t/play/1/patch/0/0.png",
       "/researcher/api/studies/t/agents", "/researcher/api/studies/t/agents/privileged-random/trajectory?game=x",
       "/researcher/api/studies/t/agents/privileged-random/policy?game=x"]


def test_nothing_without_a_researcher_session(dataset, tmp_path):
    app = make_app(tmp_path, dataset, extra=agents_toml(["privileged-random"]))
    p = participant(app, "p1", games=1)          # a participant's cookie opens nothing here
    for c in (TestClient(app, base_url="http://testserver"), p):
        for url in PAGES:
            r = c.get(url, follow_redirects=False)
            assert r.status_code == 303 and r.headers["location"].startswith("/researcher/login?next="), url
        for url in API:
            r = c.get(url)
            assert r.status_code == 401 and r.json()["error"] == "login_required", url
            assert not r.headers["content-type"].startswith("image/")
        for url in ("/researcher/studies/t/open", "/researcher/studies/t/participants/1/delete",
                    "/researcher/studies/t/agents/run", "/researcher/logout"):
            r = c.post(url, data={"open": "0", "confirm": "p1"}, follow_redirects=False)
            assert r.status_code == 303 and "/researcher/login" in r.headers["location"], url
        assert c.post("/researcher/api/studies/t/agents/run").status_code == 401
    with app.state.sessions() as db:
        assert db.get(m.Study, "t").is_open and db.scalar(select(func.count()).select_from(m.Participant)) == 1
    # the participant's own pages and API never point into the researcher area
    for url in ("/s/t/play", "/s/t/instructions", "/api/s/t/session", "/static/js/game.js"):
        assert "/researcher" not in p.get(url).text


def test_generated_password_is_printed_once_and_only_its_hash_stored(dataset, tmp_path, capsys):
    app = make_app(tmp_path, dataset, password=None)
    out = capsys.readouterr().out
    password = re.search(r"password '([^']+)'\s+\(generated now", out).group(1)
    assert len(password) >= 16
    app2 = make_app(tmp_path, dataset, password=None)          # a second start prints nothing
    assert "password" not in capsys.readouterr().out
    c = TestClient(app2, base_url="http://testserver")
    assert login(c, "wrong password!!").status_code == 401
    assert login(c, password).status_code == 303 and c.get("/researcher").status_code == 200
    with app.state.sessions() as db:
        row = db.get(m.ResearcherCredential, "researcher")
        assert row.password_hash.startswith("scrypt$") and password not in row.password_hash
        session = db.scalar(select(m.ResearcherSession))
        assert c.cookies.get(auth.COOKIE) not in (session.token_hash, session.csrf_token)
        assert session.token_hash == auth.sha256(c.cookies.get(auth.COOKIE))
    db_bytes = b"".join(p.read_bytes() for p in tmp_path.glob("db.sqlite*"))
    assert password.encode() not in db_bytes and c.cookies.get(auth.COOKIE).encode() not in db_bytes
    # `airloc study password` sets a new one and ends the sessions
    assert cli(["study", "password", "--db", app.state.settings.database_url]) == 0
    new = re.search(r"new password '([^']+)'", capsys.readouterr().out).group(1)
    assert c.get("/researcher", follow_redirects=False).status_code == 303
    assert login(c, password).status_code == 401 and login(c, new).status_code == 303


def test_password_from_the_environment(dataset, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("AIRLOC_RESEARCHER_PASSWORD", "from the environment")
    f = tmp_path / "study.toml"
    f.write_text(study_toml(dataset.path))
    app = create_app(Settings(database_url=db_url(tmp_path), studies=[f]))
    assert "password" not in capsys.readouterr().out
    c = TestClient(app, base_url="http://testserver")
    assert login(c, "from the environment").status_code == 303
    with app.state.sessions() as db:
        assert db.get(m.ResearcherCredential, "researcher") is None       # nothing stored at all
    monkeypatch.setenv("AIRLOC_RESEARCHER_PASSWORD", "short")
    with pytest.raises(ValueError, match="at least 10 characters"):
        Settings()


def test_login_form_guards(dataset, tmp_path):
    app = make_app(tmp_path, dataset)
    c = TestClient(app, base_url="http://testserver")
    # without the login page's token (a forged cross-site form) the password is not even checked
    r = c.post("/researcher/login", data={"username": "researcher", "password": TEST_PASSWORD})
    assert r.status_code == 403 and "expired" in r.text
    # after a login, `next` only leads inside the researcher area
    r = login(c, TEST_PASSWORD, next_url="https://evil.example/")
    assert r.headers["location"] == "/researcher"
    cookie = r.headers["set-cookie"]
    assert "HttpOnly" in cookie and "SameSite=strict" in cookie and "Path=/researcher" in cookie
    # too many wrong passwords: refused for a while, even the right one
    d = TestClient(app, base_url="http://testserver")
    for _ in range(auth.MAX_FAILURES):
        assert login(d, "not it at all").status_code == 401
    assert login(d, TEST_PASSWORD).status_code == 429


def test_sessions_expire_when_idle_and_after_their_lifetime(dataset, tmp_path):
    clock = FakeClock()
    app = make_app(tmp_path, dataset, clock=clock, researcher_idle_minutes=30, researcher_session_hours=2)
    c, _ = researcher_client(app)
    clock.advance(29 * 60)
    assert c.get("/researcher", follow_redirects=False).status_code == 200
    clock.advance(31 * 60)                      # idle for more than 30 minutes
    r = c.get("/researcher/studies/t", follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"] == "/researcher/login?next=/researcher/studies/t"
    c, _ = researcher_client(app)
    for _ in range(4):                          # busy, but the login is 2 hours old at the end
        clock.advance(29 * 60)
        assert c.get("/researcher", follow_redirects=False).status_code == 200
    clock.advance(5 * 60)
    assert c.get("/researcher", follow_redirects=False).status_code == 303
    with app.state.sessions() as db:
        assert db.scalar(select(func.count()).select_from(m.ResearcherSession)) == 0   # expired ones are removed


def test_forms_need_the_sessions_csrf_token(dataset, tmp_path):
    app = make_app(tmp_path, dataset)
    participant(app, "p1", games=1)
    c, csrf = researcher_client(app)
    other, other_csrf = researcher_client(app)
    assert csrf != other_csrf
    for token in (None, "", "x" * 43, other_csrf):
        data = {"open": "0"} | ({} if token is None else {"csrf": token})
        r = c.post("/researcher/studies/t/open", data=data)
        assert r.status_code == 403 and "form has expired" in r.text
        r = c.post("/researcher/studies/t/participants/1/withdraw", data={"csrf": token} if token else {})
        assert r.status_code == 403
        r = c.post("/researcher/api/studies/t/agents/run", headers={"x-csrf-token": token or ""})
        assert r.status_code == 403 and r.json()["error"] == "csrf"
    with app.state.sessions() as db:
        assert db.get(m.Study, "t").is_open and db.get(m.Participant, 1).state != m.WITHDRAWN
    r = c.post("/researcher/studies/t/open", data={"csrf": csrf, "open": "0"}, follow_redirects=False)
    assert r.status_code == 303
    with app.state.sessions() as db:
        assert not db.get(m.Study, "t").is_open
    # logging out ends the session (the cookie is useless afterwards)
    secret = c.cookies.get(auth.COOKIE)
    assert c.post("/researcher/logout", data={"csrf": csrf}, follow_redirects=False).status_code == 303
    d = TestClient(app, base_url="http://testserver", cookies={auth.COOKIE: secret})
    assert d.get("/researcher", follow_redirects=False).status_code == 303


def test_progress_is_live(dataset, tmp_path):
    clock = FakeClock()
    app = make_app(tmp_path, dataset, clock=clock)
    c, _ = researcher_client(app)
    first = c.get("/researcher/api/studies/t/progress").json()
    assert (first["participants"], first["scored_finished"], first["open"]) == (0, 0, True)
    participant(app, "p1", games=2)
    participant(app, "p2", games=4)
    TestClient(app, base_url="http://testserver").post("/s/t/consent", data={"decision": "decline"})
    p = c.get("/researcher/api/studies/t/progress").json()
    assert p["participants"] == 2 and p["states"]["finished"] == 1 and p["states"]["playing"] == 1
    assert p["online"] == 1 and p["scored_finished"] == 6    # online: still playing, seen lately
    assert p["scored_assigned"] == 8 and p["refusals"] == 1
    assert p["pool_games"] == 4 and p["pool_played"] == 4
    clock.advance(600)
    assert c.get("/researcher/api/studies/t/progress").json()["online"] == 0
    page = c.get("/researcher/studies/t")
    assert 'data-progress-url="/researcher/api/studies/t/progress"' in page.text
    assert re.search(r'<td><a href="/researcher/studies/t/participants/\d+">p2</a>', page.text)


def test_withdraw_leaves_the_data_out_of_results(dataset, tmp_path):
    app = make_app(tmp_path, dataset)
    participant(app, "p1", games=4)
    participant(app, "p2", games=4)
    c, csrf = researcher_client(app)
    assert c.get("/researcher/studies/t/report.json").json()["humans"]["participants"] == 2
    with app.state.sessions() as db:
        pid = db.scalar(select(m.Participant.id).where(m.Participant.external_id == "p2"))
    r = c.post(f"/researcher/studies/t/participants/{pid}/withdraw", data={"csrf": csrf}, follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"].endswith("done=withdrawn")
    rep = c.get("/researcher/studies/t/report.json").json()
    assert rep["humans"]["participants"] == 1 and rep["humans"]["excluded"]["withdrawn_participants"] == 1
    assert "p2" not in c.get("/researcher/studies/t/export/participants.csv").text
    assert "p2" not in c.get("/researcher/studies/t/export/moves.csv").text
    assert "p2" in c.get("/researcher/studies/t/export/participants.csv?withdrawn=1").text
    with app.state.sessions() as db:
        p = db.get(m.Participant, pid)
        assert p.state == m.WITHDRAWN and len(p.plays) == 4        # kept, only left out
        assert "withdrawn_by_researcher" in [e.kind for e in db.scalars(select(m.Event).where(m.Event.participant_id == pid))]


def counts(app) -> dict[str, int]:
    with app.state.sessions() as db:
        return {t.__tablename__: db.scalar(select(func.count()).select_from(t))
                for t in (m.Participant, m.Play, m.Move, m.PatchToken, m.Event)}


def test_delete_removes_everything_of_one_participant(dataset, tmp_path):
    app = make_app(tmp_path, dataset)
    participant(app, "p1", games=4)
    keep = participant(app, "p2", games=2)
    c, csrf = researcher_client(app)
    with app.state.sessions() as db:
        pid = db.scalar(select(m.Participant.id).where(m.Participant.external_id == "p1"))
        mine = db.scalars(select(m.Play.id).where(m.Play.participant_id == pid)).all()
        n_other_moves = db.scalar(select(func.count()).select_from(m.Move).join(m.Play)
                                  .where(m.Play.participant_id != pid))
    before = counts(app)
    page = c.get(f"/researcher/studies/t/participants/{pid}/delete")
    assert "Type the participant's id" in page.text
    r = c.post(f"/researcher/studies/t/participants/{pid}/delete", data={"csrf": csrf, "confirm": "p2"},
               follow_redirects=False)                                 # the wrong id: nothing happens
    assert "error=" in r.headers["location"] and counts(app) == before
    r = c.post(f"/researcher/studies/t/participants/{pid}/delete", data={"csrf": csrf, "confirm": "p1"},
               follow_redirects=False)
    assert r.status_code == 303 and "deleted" in r.headers["location"]
    after = counts(app)
    with app.state.sessions() as db:
        assert db.get(m.Participant, pid) is None
        assert not db.scalars(select(m.Play).where(m.Play.id.in_(mine))).all()
        assert not db.scalars(select(m.Move).where(m.Move.play_id.in_(mine))).all()
        assert not db.scalars(select(m.PatchToken).where(m.PatchToken.play_id.in_(mine))).all()
        assert not db.scalars(select(m.Event).where((m.Event.participant_id == pid) | m.Event.play_id.in_(mine))).all()
        assert db.scalar(select(func.count()).select_from(m.Move)) == n_other_moves
        gone = db.scalar(select(m.Event).where(m.Event.kind == "participant_deleted"))
        assert gone.participant_id is None and gone.detail["plays"] == len(mine)
        assert "p1" not in str(gone.detail)
    assert after["participants"] == before["participants"] - 1 and after["plays"] == before["plays"] - len(mine)
    z = zipfile.ZipFile(io.BytesIO(c.get("/researcher/studies/t/export/all.zip?withdrawn=1&practice=1").content))
    assert all("p1" not in z.read(n).decode() for n in z.namelist() if not n.endswith("dictionary.csv"))
    assert keep.get("/api/s/t/session").json()["scored_done"] == 2        # the others carry on
    assert c.get(f"/researcher/studies/t/participants/{pid}").status_code == 404


def test_a_failed_delete_changes_nothing(dataset, tmp_path, monkeypatch):
    app = make_app(tmp_path, dataset)
    participant(app, "p1", games=3)
    c, csrf = researcher_client(app)
    before = counts(app)
    real = rs.delete_participant

    def failing(db, p, now):
        real(db, p, now)                       # everything deleted inside the transaction...
        raise RuntimeError("disk full")        # ...then a failure before the commit

    monkeypatch.setattr(rs, "delete_participant", failing)
    with pytest.raises(RuntimeError):
        c.post("/researcher/studies/t/participants/1/delete", data={"csrf": csrf, "confirm": "p1"})
    assert counts(app) == before


def test_open_and_close_from_the_command_line(dataset, tmp_path, capsys):
    app = make_app(tmp_path, dataset)
    db = db_url(tmp_path)
    assert cli(["study", "close", "t", "--db", db]) == 0
    assert "closed to new participants" in capsys.readouterr().out
    r = TestClient(app, base_url="http://testserver").get("/s/t")
    assert "This study is closed" in r.text
    assert cli(["study", "open", str(tmp_path / "study.toml"), "--db", db]) == 0      # by its file too
    assert "Before you start" in TestClient(app, base_url="http://testserver").get("/s/t").text
    assert cli(["study", "open", "nope", "--db", db]) == 2
    assert "'nope' is not in this database" in capsys.readouterr().err
    assert cli(["study", "open", "t", "--db", f"sqlite:///{tmp_path}/none.sqlite"]) == 2
    assert "no database at" in capsys.readouterr().err
    c, csrf = researcher_client(app)
    assert 'id="btn-close"' in c.get("/researcher/studies/t").text
    c.post("/researcher/studies/t/open", data={"csrf": csrf, "open": "0"})
    assert 'id="btn-open"' in c.get("/researcher/studies/t").text
    assert csrf_of(c.get("/researcher").text) == csrf


def test_a_new_resume_code_lets_the_participant_continue_in_another_browser(dataset, tmp_path):
    app = make_app(tmp_path, dataset)
    a = TestClient(app, base_url="http://testserver")
    a.post("/s/t/consent", data={"decision": "accept", "participant": "lost"})
    c, csrf = researcher_client(app)
    with app.state.sessions() as db:
        pid = db.scalar(select(m.Participant.id).where(m.Participant.external_id == "lost"))
    assert 'id="btn-resume-code"' in c.get(f"/researcher/studies/t/participants/{pid}").text
    r = c.post(f"/researcher/studies/t/participants/{pid}/resume-code", data={"csrf": csrf}, follow_redirects=False)
    code = re.search(r"new resume code ([A-Z0-9]{4}-[A-Z0-9]{4})", unquote_plus(r.headers["location"])).group(1)
    b = TestClient(app, base_url="http://testserver")
    r = b.post("/s/t/resume", data={"participant": "lost", "resume_code": code}, follow_redirects=False)
    assert r.status_code == 303 and b.get("/api/s/t/session").status_code == 200
    assert c.post(f"/researcher/studies/t/participants/{pid}/resume-code", data={"csrf": "wrong"}).status_code == 403
