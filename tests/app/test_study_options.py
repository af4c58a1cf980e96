"""Study options in the study file (issue 12), each off by default: the automatic completion
redirect, device rules and the device report, pilot runs, the questionnaire after the last
game, the comprehension check after the instructions, practice games not stored; and the
researcher pages' smaller fixes (AiRLoc first in the replay, scored games numbered 1..n,
the figure's counts)."""

from __future__ import annotations

import csv
import io
import json
import re
import warnings

import pytest
from sqlalchemy import func, select

warnings.filterwarnings("ignore", message=".*httpx.*")
from fastapi.testclient import TestClient  # noqa: E402

from app import models as m  # noqa: E402
from app.cli import main as cli  # noqa: E402
from app.main import create_app  # noqa: E402
from app.services import sweep  # noqa: E402
from app.settings import Settings  # noqa: E402
from app.studies import StudyError, parse_study  # noqa: E402
from helpers import (TEST_PASSWORD, FakeClock, agent_checkpoint, agents_toml, build_test_dataset,  # noqa: E402
                         researcher_client, start_and_goal, study_toml)
from model.env.grid import chebyshev, move  # noqa: E402

QUESTIONNAIRE = '''
[questionnaire]
age = "required"
gender = "optional"
games = "optional"
comments = "optional"
'''
COMPREHENSION = '''
[[comprehension.questions]]
question = "How many moves do you have?"
choices = ["5", "10", "As many as I like"]
answer = "10"
[[comprehension.questions]]
question = "What do you look for?"
choices = ["The goal square", "The centre"]
answer = "The goal square"
'''
DEVICE = '''
[device]
min_width = 1000
min_height = 600
touch = false
'''


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return build_test_dataset(tmp_path_factory.mktemp("data"))


def make_app(tmp_path, dataset, **study):
    clock = FakeClock()
    tmp_path.mkdir(parents=True, exist_ok=True)
    f = tmp_path / "study.toml"
    f.write_text(study_toml(dataset.path, **study))
    app = create_app(Settings(database_url=f"sqlite:///{tmp_path}/db.sqlite", studies=[f],
                              researcher_password=TEST_PASSWORD), clock=clock)
    return app, clock


def joined(app, who: str = "p1") -> TestClient:
    c = TestClient(app, base_url="http://testserver")
    c.get(f"/s/t?participant={who}")
    c.post("/s/t/consent", data={"decision": "accept", "participant": who})
    return c


def play_scored(app, clock, c: TestClient) -> None:
    s = c.post("/api/s/t/scored").json()
    while s.get("current"):
        tok = s["current"]["game"]
        pos, goal = start_and_goal(app, tok)
        c.post(f"/api/games/{tok}/start")
        for step in range(10):
            a = min(range(8), key=lambda a: chebyshev(move(pos, a), goal))
            r = c.post(f"/api/games/{tok}/moves", json={"step": step, "action": a, "reaction_ms": 400})
            pos = move(pos, a)
            clock.advance(1)
            if r.json()["status"] == "finished":
                break
        s = c.get("/api/s/t/session").json()


def rows(r) -> list[dict]:
    assert r.status_code == 200, r.text
    return list(csv.DictReader(io.StringIO(r.text)))


def participant(app, who: str) -> m.Participant:
    with app.state.sessions() as db:
        return db.scalar(select(m.Participant).where(m.Participant.external_id == who))


def loc(r) -> str:
    assert r.status_code == 303, (r.status_code, r.text[:300])
    return r.headers["location"]


# ---- the study file ----------------------------------------------------------------------------

BASE = 'id = "x"\ntitle = "X"\n[text]\nconsent = "c"\ninstructions = "i"\n'


@pytest.mark.parametrize("extra, says", [
    ("[completion]\nauto_redirect = true\n", "auto_redirect needs a redirect_url"),
    ("[completion]\nredirect_url = \"https://e.org\"\nredirect_delay_s = -1\n", "completion.redirect_delay_s"),
    ("[device]\nmin_width = -5\n", "device.min_width"),
    ("[device]\nmouse = true\n", "device.mouse: unknown key"),
    ("[questionnaire]\nage = \"yes\"\n", "questionnaire.age"),
    ("[questionnaire]\nshoe_size = \"optional\"\n", "questionnaire.shoe_size: unknown key"),
    ("[[comprehension.questions]]\nquestion = \"q\"\nchoices = [\"a\", \"b\"]\nanswer = \"c\"\n",
     "answer 'c' is not one of the choices"),
    ("[[comprehension.questions]]\nquestion = \"q\"\nchoices = [\"a\"]\nanswer = \"a\"\n",
     "comprehension.questions.0.choices"),
    ("[games]\nstore_practice = \"no\"\n", "games.store_practice"),
    ("screenshot = \"../../app/main.py\"\n", "text.screenshot: Value error, '../../app/main.py' is not the name of a .png"),
    ("screenshot = \"nothere.png\"\n", "no picture static/img/nothere.png; take one with `airloc study screenshot"),
])
def test_bad_options_say_what_is_wrong(extra, says):
    with pytest.raises(StudyError) as e:
        parse_study(BASE + extra, "s.toml")
    assert says in str(e.value) and "s.toml" in str(e.value)


def test_every_option_is_off_by_default():
    d = parse_study(BASE)
    assert not d.completion.auto_redirect and not d.device.has_rules and d.device.record
    assert not d.questionnaire.enabled and not d.comprehension.enabled and d.games.store_practice


def test_the_instructions_picture_is_the_studys_or_none(dataset, tmp_path):
    """The default picture shows a 5x5 game; a study on another grid shows its own or none."""
    page = joined(make_app(tmp_path / "a", dataset)[0]).get("/s/t/instructions").text
    assert '<img src="/static/img/game-screen.png?v=' in page and 'class="instructions"' in page
    page = joined(make_app(tmp_path / "b", dataset, extra='screenshot = ""\n')[0]).get("/s/t/instructions").text
    assert "<figure" not in page and "game-screen" not in page and 'class="instructions no-picture"' in page
    assert "Find the goal" in page


def test_study_check_lists_the_options(dataset, tmp_path, capsys):
    f = tmp_path / "s.toml"
    f.write_text(study_toml(dataset.path, redirect_url="https://e.org/?cc={code}", auto_redirect=True,
                            store_practice=False, extra=QUESTIONNAIRE + COMPREHENSION + DEVICE))
    assert cli(["study", "check", str(f)]) == 0
    out = capsys.readouterr().out
    assert "ok - study 't'" in out and "automatic redirect to the completion URL after 5 s" in out
    assert "device rules: window at least 1000 x 600 px, no touch-only devices" in out
    assert "questionnaire: age (required), gender (optional), games (optional), comments (optional)" in out
    assert "comprehension check: 2 questions" in out and "practice games not stored" in out


# ---- completion -------------------------------------------------------------------------------

def test_the_end_page_redirects_by_itself_after_showing_the_code(dataset, tmp_path):
    app, clock = make_app(tmp_path, dataset, per_difficulty={1: 1}, code="C0DE42", auto_redirect=True,
                          redirect_delay_s=3, redirect_url="https://example.org/done?cc={code}&x=1")
    c = joined(app)
    play_scored(app, clock, c)
    page = c.get("/s/t/done").text
    assert '<meta http-equiv="refresh" content="3;url=https://example.org/done?cc=C0DE42&amp;x=1">' in page
    assert 'id="completion-code">C0DE42<' in page and "in 3 seconds" in page and 'id="redirect"' in page
    # off by default: a button, no refresh
    app2, clock2 = make_app(tmp_path / "b", dataset, per_difficulty={1: 1}, redirect_url="https://example.org/")
    c2 = joined(app2)
    play_scored(app2, clock2, c2)
    page = c2.get("/s/t/done").text
    assert 'http-equiv="refresh"' not in page and 'id="redirect"' in page


# ---- pilot runs ---------------------------------------------------------------------------------

def test_pilot_runs_are_flagged_and_left_out_by_default(dataset, tmp_path):
    app, clock = make_app(tmp_path, dataset, per_difficulty={1: 1, 2: 1})
    rc, csrf = researcher_client(app)
    link = re.search(r'<a href="(/s/t\?pilot=[^"]+)"><code>', rc.get("/researcher/studies/t").text).group(1)
    rc.post("/researcher/studies/t/open", data={"csrf": csrf, "open": "0"})       # not open yet: pilots still go
    wrong = TestClient(app, base_url="http://testserver").get("/s/t?participant=x&pilot=nope")
    assert wrong.status_code == 400 and "pilot link is not valid" in wrong.text
    assert "closed" in TestClient(app, base_url="http://testserver").get("/s/t?participant=real").text
    c = TestClient(app, base_url="http://testserver")
    page = c.get(link + "&participant=tester")
    token = link.split("pilot=")[1]
    assert f'name="pilot" value="{token}"' in page.text
    assert loc(c.post("/s/t/consent", data={"decision": "accept", "participant": "tester", "pilot": token},
                      follow_redirects=False)) == "/s/t/instructions"
    play_scored(app, clock, c)
    assert participant(app, "tester").pilot and participant(app, "tester").state == m.FINISHED
    rc.post("/researcher/studies/t/open", data={"csrf": csrf, "open": "1"})
    real = joined(app, "real")
    play_scored(app, clock, real)
    assert not participant(app, "real").pilot

    rep = rc.get("/researcher/studies/t/report.json").json()
    assert rep["humans"]["participants"] == 1 and rep["humans"]["excluded"]["pilot_participants"] == 1
    assert "pilot runs left out" in rep["selection"]["text"]
    assert rc.get("/researcher/studies/t/report.json?pilot=1").json()["humans"]["participants"] == 2
    assert [p["participant"] for p in rows(rc.get("/researcher/studies/t/export/participants.csv"))] == ["real"]
    games = rows(rc.get("/researcher/studies/t/export/games.csv?pilot=1"))
    assert {g["actor"]: g["pilot"] for g in games if g["actor_kind"] == "human"} == {"tester": "true", "real": "false"}
    assert rc.get("/researcher/api/studies/t/progress").json()["scored_finished"] == 2      # the real one's
    assert 'data-status="pilot"' in rc.get("/researcher/studies/t").text


# ---- questionnaire ----------------------------------------------------------------------------

def test_questionnaire_after_the_last_game_round_trip_into_the_export(dataset, tmp_path):
    app, clock = make_app(tmp_path, dataset, per_difficulty={1: 1}, extra=QUESTIONNAIRE)
    c = joined(app)
    play_scored(app, clock, c)
    assert c.get("/api/s/t/session").json()["phase"] == "done"
    assert loc(c.get("/s/t/done", follow_redirects=False)) == "/s/t/questionnaire"
    assert loc(c.get("/s/t?participant=p1", follow_redirects=False)) == "/s/t/questionnaire"
    page = c.get("/s/t/questionnaire").text
    assert "Your age" in page and "(required)" in page and "How often do you play video or computer games?" in page
    assert "aerial" not in page                                   # not asked: "off"
    rc, _ = researcher_client(app)
    assert rows(rc.get("/researcher/studies/t/export/participants.csv")) == []           # not completed yet
    assert rows(rc.get("/researcher/studies/t/export/participants.csv?participants=all"))[0]["status"] == "in_progress"

    r = c.post("/s/t/questionnaire", data={"gender": "Woman", "comments": "fun"})
    assert r.status_code == 400 and "Please answer this question." in r.text and 'value="Woman" checked' in r.text
    r = c.post("/s/t/questionnaire", data={"age": "200-300"})
    assert r.status_code == 400 and "Please choose one of the answers." in r.text
    r = c.post("/s/t/questionnaire", data={"age": "25–34", "gender": "Woman", "comments": "=fun, hard"},
               follow_redirects=False)
    assert loc(r) == "/s/t/done"
    assert participant(app, "p1").completion_code in c.get("/s/t/done").text
    assert loc(c.get("/s/t/questionnaire", follow_redirects=False)) == "/s/t/done"      # once only

    answers = rows(rc.get("/researcher/studies/t/export/questionnaire.csv"))
    assert [(a["participant"], a["question"], a["answer"]) for a in answers] == [
        ("p1", "age", "25–34"), ("p1", "gender", "Woman"), ("p1", "games", ""), ("p1", "comments", "'=fun, hard")]
    assert answers[0]["question_text"] == "Your age" and answers[0]["participant_status"] == "completed"
    people = rows(rc.get("/researcher/studies/t/export/participants.csv"))
    assert people[0]["status"] == "completed" and people[0]["questionnaire_at"]
    dictionary = rows(rc.get("/researcher/studies/t/export/data_dictionary.csv"))
    assert {d["column"] for d in dictionary if d["file"] == "questionnaire.csv"} == {
        "study", "participant", "participant_status", "question", "question_text", "answer", "answered_at"}
    assert "25–34" in rc.get(f"/researcher/studies/t/participants/{participant(app, 'p1').id}").text


# ---- comprehension check ------------------------------------------------------------------------

def test_comprehension_check_after_the_instructions(dataset, tmp_path):
    app, clock = make_app(tmp_path, dataset, extra=COMPREHENSION)
    c = joined(app)
    assert 'href="/s/t/check"' in c.get("/s/t/instructions").text
    assert loc(c.get("/s/t/play", follow_redirects=False)) == "/s/t/check"
    assert c.post("/api/s/t/practice").json()["error"] == "comprehension_needed"
    page = c.get("/s/t/check").text
    assert "How many moves do you have?" in page and 'name="q2" value="The centre"' in page
    r = c.post("/s/t/check", data={"q1": "5", "q2": "The goal square"}, follow_redirects=False)
    assert loc(r) == "/s/t/instructions?check=again"
    assert "Some of your answers were not right" in c.get("/s/t/instructions?check=again").text
    assert participant(app, "p1").comprehension_at is None
    r = c.post("/s/t/check", data={"q1": "10", "q2": "The goal square"}, follow_redirects=False)
    assert loc(r) == "/s/t/play"
    assert c.get("/s/t/play").status_code == 200 and c.post("/api/s/t/practice").status_code == 200
    assert loc(c.get("/s/t/check", follow_redirects=False)) == "/s/t/play"          # passed: no second time
    with app.state.sessions() as db:
        kinds = [e.kind for e in db.scalars(select(m.Event).order_by(m.Event.id))]
        failed = db.scalar(select(m.Event).where(m.Event.kind == "comprehension_failed"))
        assert failed.detail["wrong"] == "1" and failed.detail["q1"] == "5"
    assert kinds.count("comprehension_failed") == 1 and kinds.count("comprehension_passed") == 1
    assert participant(app, "p1").comprehension_at is not None


# ---- device rules and the device report ---------------------------------------------------------

def device_report(c: TestClient, w: int, h: int, fine: bool) -> None:
    r = c.post("/api/s/t/events", json={"kind": "device", "client_ms": 12, "detail": {
        "viewport_w": w, "viewport_h": h, "screen_w": w, "screen_h": h + 80, "pixel_ratio": 2.5,
        "pointer": "fine" if fine else "coarse", "any_fine_pointer": fine, "hover": fine,
        "touch_points": 0 if fine else 5, "orientation": "portrait-primary"}})
    assert r.status_code == 204, r.text


def test_device_rules_turn_away_politely_and_the_report_is_exported(dataset, tmp_path):
    app, clock = make_app(tmp_path, dataset, extra=DEVICE)
    c = joined(app, "phone")
    page = c.get("/s/t/instructions").text
    assert 'src="/static/js/study.js' in page and 'data-min-width="1000"' in page and 'data-touch="0"' in page
    assert loc(c.get("/s/t/play", follow_redirects=False)) == "/s/t/instructions"      # not reported yet
    device_report(c, 390, 844, fine=False)
    assert loc(c.get("/s/t/play", follow_redirects=False)) == "/s/t/device"
    page = c.get("/s/t/device").text
    assert "at least 1000 × 600 pixels (yours is 390 × 844)" in page and "a mouse or a trackpad" in page
    assert "Check again" in page
    assert c.post("/api/s/t/practice").json()["error"] == "device_not_suitable"
    assert c.post("/api/s/t/scored").json()["error"] == "device_not_suitable"
    device_report(c, 1280, 720, fine=True)                # a larger window, with a mouse
    assert loc(c.get("/s/t/device", follow_redirects=False)) == "/s/t/play"
    assert c.get("/s/t/play").status_code == 200 and c.post("/api/s/t/practice").status_code == 200

    rc, _ = researcher_client(app)
    p = rows(rc.get("/researcher/studies/t/export/participants.csv?participants=all"))[0]
    assert (p["device_viewport_w"], p["device_viewport_h"], p["device_pixel_ratio"], p["device_pointer"],
            p["device_touch_points"], p["device_ok"]) == ("1280", "720", "2.5", "fine", "0", "true")
    events = [e for e in rows(rc.get("/researcher/studies/t/export/events.csv?participants=all"))
              if e["kind"] == "device"]
    assert len(events) == 2 and all(e["source"] == "page" for e in events)
    first = json.loads(events[0]["detail"])
    assert first["viewport_w"] == 390 and first["ok"] is False and first["problems"] == "narrow,touch"


def test_without_rules_the_report_is_recorded_and_nothing_is_checked(dataset, tmp_path):
    app, clock = make_app(tmp_path, dataset)
    c = joined(app)
    assert 'src="/static/js/study.js' in c.get("/s/t/instructions").text
    device_report(c, 320, 400, fine=False)
    assert c.get("/s/t/play").status_code == 200
    assert participant(app, "p1").device["viewport_w"] == 320 and participant(app, "p1").device["ok"]
    app2, _ = make_app(tmp_path / "b", dataset, extra="[device]\nrecord = false\n")
    assert "study.js" not in joined(app2).get("/s/t/instructions").text


# ---- practice games not stored ------------------------------------------------------------------

def test_practice_games_can_be_left_unstored(dataset, tmp_path):
    app, clock = make_app(tmp_path, dataset, store_practice=False)
    c = joined(app)
    for _ in range(2):
        tok = c.post("/api/s/t/practice").json()["game"]
        c.post(f"/api/games/{tok}/start")
        c.post(f"/api/games/{tok}/moves", json={"step": 0, "action": 0})
        clock.advance(61)
        c.post(f"/api/games/{tok}/timeout")
    assert c.get("/api/s/t/session").json()["practice_played"] == 2        # kept while practice lasts
    c.post("/api/s/t/scored")
    with app.state.sessions() as db:
        assert db.scalar(select(func.count()).select_from(m.Play).where(m.Play.practice.is_(True))) == 0
        assert db.scalar(select(func.count()).select_from(m.Move)) == 0
        ev = db.scalar(select(m.Event).where(m.Event.kind == "practice_discarded"))
        assert ev.detail == {"games": 2}
        assert db.scalar(select(func.count()).select_from(m.Event).where(m.Event.kind == "game_started")) == 2
    # one who practises and goes away: their practice games go when they time out
    other = joined(app, "p2")
    tok = other.post("/api/s/t/practice").json()["game"]
    other.post(f"/api/games/{tok}/start")
    other.post(f"/api/games/{tok}/moves", json={"step": 0, "action": 0})
    clock.advance(31 * 60)
    sweep.run_committed(app.state.sessions, app.state.studies, clock)
    with app.state.sessions() as db:
        assert db.scalar(select(func.count()).select_from(m.Play).where(m.Play.practice.is_(True))) == 0


# ---- researcher pages -------------------------------------------------------------------------

def test_replay_menu_starts_with_airloc_and_scored_games_are_numbered(dataset, tmp_path):
    ck = agent_checkpoint(tmp_path / "ck" / "a.pt")
    f = tmp_path / "study.toml"
    f.write_text(study_toml(dataset.path) + agents_toml(["privileged-random", f"airloc:{ck}"]))
    clock = FakeClock()
    app = create_app(Settings(database_url=f"sqlite:///{tmp_path}/db.sqlite", studies=[f],
                              researcher_password=TEST_PASSWORD), clock=clock)
    c = joined(app)
    tok = c.post("/api/s/t/practice").json()["game"]
    c.post(f"/api/games/{tok}/start")
    clock.advance(61)
    c.post(f"/api/games/{tok}/timeout")
    play_scored(app, clock, c)
    p = participant(app, "p1")
    rc, _ = researcher_client(app)
    page = rc.get(f"/researcher/studies/t/participants/{p.id}").text
    numbers = re.findall(r"<tr><td>([^<]*)</td><td>(practice|scored)</td>", page)
    assert numbers == [("P1", "practice"), ("1", "scored"), ("2", "scored"), ("3", "scored"), ("4", "scored")]
    with app.state.sessions() as db:
        first = db.scalar(select(m.Play).where(m.Play.practice.is_(False)).order_by(m.Play.ordinal))
    replay = rc.get(f"/researcher/studies/t/replay/{first.id}").text
    name = re.search(r'data-agent="([^"]*)"', replay).group(1)
    assert name.startswith("airloc") and f'<option value="{name}" selected>' in replay     # not privileged-random
    assert "scored game 1" in replay
    games = rows(rc.get("/researcher/studies/t/export/games.csv"))
    assert sorted(int(g["game_number"]) for g in games if g["actor_kind"] == "human") == [1, 2, 3, 4]


def test_the_figure_title_counts_what_the_table_holds(tmp_path, monkeypatch):
    from matplotlib.axes import Axes

    from model.eval.plots import difficulty_figure

    titles = []
    real = Axes.set_title
    monkeypatch.setattr(Axes, "set_title", lambda self, t, *a, **k: (titles.append(t), real(self, t, *a, **k))[1])
    by = {str(d): {"games": n, "successes": 1, "success_pct": 100 / n, "success_ci95": [1.0, 60.0]}
          for d, n in ((1, 7), (2, 8), (3, 6), (4, 8))}
    rep = {"config": {"dataset": "d", "split": "test"},
           "results": [{"agent": "humans", "T": 10, "play": "deterministic", "seeds": 0,
                        "summary": {"by_difficulty": by}}]}
    difficulty_figure(rep, 10, tmp_path / "a.png")
    assert "games per difficulty: d1 7, d2 8, d3 6, d4 8" in titles[-1]
    for v in by.values():
        v["games"] = 7
    difficulty_figure(rep, 10, tmp_path / "b.png")
    assert "(7 games per difficulty;" in titles[-1]
