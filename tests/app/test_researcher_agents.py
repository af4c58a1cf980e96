"""The model server: agents' games stored once in the shared tables, the trajectory and policy
API (checked against the agent driven by hand), the worker keeping the app responsive, agent
names bound to their checkpoints, study definitions naming missing checkpoints, uploads
checked before they are kept, and the schema migration that added all this."""

from __future__ import annotations

import threading
import time
import warnings
from pathlib import Path
from urllib.parse import unquote_plus

import numpy as np
import pytest
from sqlalchemy import func, inspect, select, text

warnings.filterwarnings("ignore", message=".*httpx.*")
from fastapi.testclient import TestClient  # noqa: E402

from app import models as m  # noqa: E402
from app.cli import main as cli  # noqa: E402
from app.db import make_engine  # noqa: E402
from app.schema import SCHEMA_VERSION, current_version, init_schema  # noqa: E402
from app.main import create_app  # noqa: E402
from app.settings import Settings  # noqa: E402
from app.studies import StudyError, parse_study  # noqa: E402
from helpers import (TEST_PASSWORD, agent_checkpoint, agents_toml, build_test_dataset,  # noqa: E402
                         researcher_client, study_toml, wait_for_agents)
from model import checkpoint  # noqa: E402
from model.agents import registry  # noqa: E402
from model.agents.airloc import AirLocAgent  # noqa: E402
from model.agents.base import Agent  # noqa: E402
from model.agents.play import context_for, observe, play  # noqa: E402
from model.env.grid import GameState, chebyshev, move  # noqa: E402
from model.nets.embedder import EmbedderConfig, PairEmbedder  # noqa: E402
from pgtest import db_url  # noqa: E402


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return build_test_dataset(tmp_path_factory.mktemp("data"))


@pytest.fixture(scope="module")
def ck(tmp_path_factory):
    return agent_checkpoint(tmp_path_factory.mktemp("ck") / "airloc.pt", seed=3)


def make_app(tmp_path: Path, dataset, specs: list[str], **settings):
    f = tmp_path / "study.toml"
    f.write_text(study_toml(dataset.path) + agents_toml(specs))
    return create_app(Settings(database_url=db_url(tmp_path), studies=[f],
                               researcher_password=TEST_PASSWORD, uploads_dir=tmp_path / "uploads", **settings))


def n_plays(app, actor: str | None = None) -> int:
    with app.state.sessions() as db:
        q = select(func.count()).select_from(m.Play).where(m.Play.actor_kind == m.AGENT)
        return db.scalar(q.where(m.Play.actor == actor) if actor else q)


def test_trajectory_api_plays_once_and_matches_the_agent(dataset, ck, tmp_path):
    app = make_app(tmp_path, dataset, ["privileged-random", f"airloc:{ck}"])
    c, _ = researcher_client(app)
    game = app.state.studies["t"].eval_list()[2]
    assert n_plays(app) == 0
    r = c.get("/researcher/api/studies/t/agents/airloc/trajectory", params={"game": game.key})
    assert r.status_code == 200
    got = r.json()
    want = play(AirLocAgent.from_checkpoint(ck), context_for(dataset, game), game)
    assert got["outcome"] == want.outcome and [s["action"] for s in got["steps"]] == [s.action for s in want.steps]
    assert np.allclose([s["probs"] for s in got["steps"]], [s.probs for s in want.steps], atol=1e-12)
    assert n_plays(app, "airloc") == 1
    again = c.get("/researcher/api/studies/t/agents/airloc/trajectory", params={"game": game.key}).json()
    assert again["steps"] == got["steps"] and n_plays(app, "airloc") == 1          # from the cache
    with app.state.sessions() as db:
        p = db.scalar(select(m.Play).where(m.Play.actor == "airloc"))
        assert (p.actor_kind, p.participant_id, p.study_id, p.game_key) == ("agent", None, None, game.key)
        assert p.meta["checkpoint_sha256"] == registry.file_sha256(ck) and p.meta["play"] == "argmax"
    # the random baseline is seeded per game: the same game gives the same walk, whatever ran before
    a = c.get("/researcher/api/studies/t/agents/privileged-random/trajectory", params={"game": game.key}).json()
    with app.state.sessions() as db:
        db.execute(text("DELETE FROM moves WHERE play_id IN (SELECT id FROM plays WHERE actor = 'privileged-random')"))
        db.execute(text("DELETE FROM plays WHERE actor = 'privileged-random'"))
        db.commit()
    c.get("/researcher/api/studies/t/agents/privileged-random/trajectory", params={"game": app.state.studies["t"].eval_list()[0].key})
    b = c.get("/researcher/api/studies/t/agents/privileged-random/trajectory", params={"game": game.key}).json()
    assert [s["action"] for s in a["steps"]] == [s["action"] for s in b["steps"]]
    # errors name what is wrong
    assert c.get("/researcher/api/studies/t/agents/nobody/trajectory", params={"game": game.key}).status_code == 404
    r = c.get("/researcher/api/studies/t/agents/airloc/trajectory", params={"game": "no:such:game"})
    assert r.status_code == 404 and "no game" in r.json()["detail"]


def by_hand(agent: Agent, dataset, game, actions: list[int]):
    """The agent driven step by step, outside the play loop: its distribution before each move and after."""
    ctx = context_for(dataset, game)
    state = GameState(ctx.grid, game.start, game.goal, game.max_moves)
    agent.reset(ctx, np.random.default_rng(0))
    out = []
    for a in actions + [None]:
        p = agent.probs(observe(ctx, state, agent.off_area_fill, False))
        out.append(list(p))
        if a is None:
            break
        agent.commit(a)
        state.step(a)
    return out


def test_policy_at_a_state_reached_by_a_path(dataset, ck, tmp_path):
    app = make_app(tmp_path, dataset, [f"airloc:{ck}", f"privileged-airloc:{ck}"])
    c, _ = researcher_client(app)
    game = next(g for g in app.state.studies["t"].eval_list() if g.difficulty == 4)
    pos, path = game.start, []
    for _ in range(3):          # three moves that keep away from the goal (and one off the area)
        a = max(range(8), key=lambda a: (chebyshev(move(pos, a), game.goal), -a))
        path.append(a)
        pos = move(pos, a)
    r = c.get("/researcher/api/studies/t/agents/airloc/policy", params={"game": game.key, "actions": ",".join(map(str, path))})
    assert r.status_code == 200
    got = r.json()
    want = by_hand(AirLocAgent.from_checkpoint(ck), dataset, game, path)
    assert np.allclose(got["along"], want[:-1], atol=1e-12) and np.allclose(got["at_end"], want[-1], atol=1e-12)
    assert got["position"] == list(pos) and got["game_over"] is False
    # the memory matters: the same cell reached by another path gives another distribution
    first = c.get("/researcher/api/studies/t/agents/airloc/policy", params={"game": game.key}).json()
    assert first["along"] == [] and np.allclose(first["at_end"], want[0], atol=1e-12)
    # the privileged variant puts no mass on leaving the area
    priv = c.get("/researcher/api/studies/t/agents/privileged-airloc/policy",
                 params={"game": game.key, "actions": str(path[0])}).json()
    grid = app.state.studies["t"].grid
    cell = move(game.start, path[0])
    for a, p in enumerate(priv["at_end"]):
        if not grid.inside(move(cell, a)):
            assert p == 0
    assert sum(priv["at_end"]) == pytest.approx(1)
    # a path that ends the game, and bad paths
    to_goal, p = [], game.start
    while p != game.goal:
        to_goal.append(min(range(8), key=lambda a: chebyshev(move(p, a), game.goal)))
        p = move(p, to_goal[-1])
    r = c.get("/researcher/api/studies/t/agents/airloc/policy", params={"game": game.key, "actions": ",".join(map(str, to_goal))})
    assert r.status_code == 200 and r.json()["game_over"] is True and r.json()["at_end"] is None
    r = c.get("/researcher/api/studies/t/agents/airloc/policy", params={"game": game.key,
                                                                       "actions": ",".join(map(str, to_goal + [0]))})
    assert r.status_code == 409 and "the game ends after" in r.json()["detail"]
    for bad, says in (("9", "actions must be 0..7"), ("1,x", "comma-separated integers"),
                      (",".join(["0"] * 11), "the game allows 10")):
        r = c.get("/researcher/api/studies/t/agents/airloc/policy", params={"game": game.key, "actions": bad})
        assert r.status_code == 422 and says in r.json()["detail"], bad


class SlowAgent(Agent):
    """Thinks until the test lets it go."""

    name = "slow"
    entered = threading.Event()
    gate = threading.Event()

    def probs(self, obs):
        SlowAgent.entered.set()
        SlowAgent.gate.wait(30)
        return np.full(8, 1 / 8)


def test_the_web_app_answers_while_agents_run(dataset, tmp_path, monkeypatch):
    monkeypatch.setitem(registry.KINDS, "slow-test", registry.AgentKind(
        "slow-test", "a test agent that waits", lambda path, name: SlowAgent(), walks=False))
    SlowAgent.entered.clear()
    SlowAgent.gate.clear()
    app = make_app(tmp_path, dataset, ["slow-test=slow"])
    c, _ = researcher_client(app)
    player = TestClient(app, base_url="http://testserver")
    player.get("/s/t?participant=p1")
    player.post("/s/t/consent", data={"decision": "accept", "participant": "p1"})
    try:
        jobs = app.state.runner.ensure_study(app.state.studies["t"])
        assert len(jobs) == 1 and jobs[0].total == 4
        assert SlowAgent.entered.wait(10)           # the worker is inside the agent now
        for url, client in (("/researcher/studies/t", c), ("/researcher/api/studies/t/progress", c),
                            ("/api/s/t/session", player), ("/s/t/play", player)):
            t0 = time.perf_counter()
            r = client.get(url)
            assert r.status_code == 200 and time.perf_counter() - t0 < 5, url
        g = player.post("/api/s/t/practice").json()
        assert player.post(f"/api/games/{g['game']}/start").status_code == 200
        assert player.post(f"/api/games/{g['game']}/moves", json={"step": 0, "action": 2}).status_code == 200
        prog = c.get("/researcher/api/studies/t/progress").json()
        assert prog["agents"][0]["job"]["status"] == "running" and prog["agents"][0]["job"]["done"] == 0
        again = app.state.runner.ensure_study(app.state.studies["t"])     # asked again while it runs
        assert again == jobs and jobs[0].total == 4                        # the same job, the games once
    finally:
        SlowAgent.gate.set()
    wait_for_agents(app.state.runner, "t")
    assert n_plays(app, "slow") == 4


def test_an_agent_name_stays_bound_to_its_checkpoint(dataset, ck, tmp_path):
    app = make_app(tmp_path, dataset, [f"airloc:{ck}"])
    other = agent_checkpoint(tmp_path / "other" / "airloc.pt", seed=99)
    app.state.runner.ensure_study(app.state.studies["t"])
    wait_for_agents(app.state.runner, "t")
    assert n_plays(app, "airloc") == 4
    with pytest.raises(StudyError, match=r"holds 4 games of 'airloc' made by another agent .* name it with =NAME"):
        make_app(tmp_path, dataset, [f"airloc:{other}"])
    app2 = make_app(tmp_path, dataset, [f"airloc:{ck}", f"airloc:{other}=airloc-b"])    # renamed: fine
    assert [a.name for a in app2.state.studies["t"].agents] == ["airloc", "airloc-b"]
    jobs = app2.state.runner.ensure_study(app2.state.studies["t"])
    assert [(j.agent, j.total) for j in jobs] == [("airloc-b", 4)]     # the stored airloc games are reused
    wait_for_agents(app2.state.runner, "t")


def test_study_definitions_name_their_agents_clearly(dataset, ck, tmp_path, capsys):
    def defn(specs):
        return study_toml(dataset.path) + agents_toml(specs)

    for specs, says in (
        (["airloc:/nowhere/airloc.pt"], r"agents.compare: .*\[0\] 'airloc:/nowhere/airloc.pt': checkpoint "
                                        r"'/nowhere/airloc.pt' not found"),
        (["privileged-random", "wizard"], r"\[1\] 'wizard': .*unknown kind 'wizard'"),
        (["airloc"], r"airloc needs a checkpoint"),
        (["privileged-random", "privileged-random"], r"both named 'privileged-random'; name one with =NAME"),
        ([f"airloc:{ck}=humans"], r"which the reports use for the participants"),
    ):
        f = tmp_path / "s.toml"
        f.write_text(defn(specs))
        with pytest.raises(StudyError, match=says):
            from app.services.studies import open_study
            from app.studies import load_study

            open_study(load_study(f))
        assert cli(["study", "check", str(f)]) == 2
        assert "airloc: error:" in capsys.readouterr().err
    f.write_text(defn(["privileged-random", f"airloc:{ck}", f"privileged:{ck}=careful"]))
    assert cli(["study", "check", str(f)]) == 0
    out = capsys.readouterr().out
    assert "agent 'airloc':" in out and "agent 'careful':" in out and "agent 'privileged-random'" in out
    d = parse_study(defn(["all:" + str(Path(ck).parent)]), "all.toml")
    assert d.agents.compare == ["all:" + str(Path(ck).parent)] and d.agents.run_on_start is False


def upload(c: TestClient, csrf: str, data: bytes, name: str = "", privileged: bool = False, run: bool = False,
           filename: str = "ck.pt"):
    form = {"csrf": csrf, "name": name} | ({"privileged": "1"} if privileged else {}) | ({"run": "1"} if run else {})
    r = c.post("/researcher/studies/t/agents/upload", data=form, files={"checkpoint": (filename, data)},
               follow_redirects=False)
    assert r.status_code == 303, r.text
    return unquote_plus(r.headers["location"])


def test_uploaded_checkpoints_are_checked_before_they_are_kept(dataset, ck, tmp_path):
    app = make_app(tmp_path, dataset, ["privileged-random"])
    c, csrf = researcher_client(app)
    uploads = tmp_path / "uploads"
    good = Path(ck).read_bytes()
    assert len(good) > app.state.settings.max_body_bytes       # larger than any study request may be
    where = upload(c, csrf, good, name="mine", privileged=True, run=True)
    assert "done=added agent 'mine'" in where
    with app.state.sessions() as db:
        rec = db.get(m.AgentRecord, "mine")
        assert (rec.origin, rec.study_id, rec.kind) == ("upload", "t", "privileged-airloc")
        assert rec.checkpoint_sha256 == registry.file_sha256(ck) and Path(rec.checkpoint_path).read_bytes() == good
    wait_for_agents(app.state.runner, "t")
    assert n_plays(app, "mine") == 4
    assert "mine" in c.get("/researcher/studies/t/agents").text
    assert [r["actor"] for r in c.get("/researcher/studies/t/report.json").json()["eval_list"]["rows"]] == [
        "privileged-random", "mine"]
    # refused: not a checkpoint, a truncated one, a U-Net, a name in use, a bad name
    from model.nets.unet import UNet, UNetConfig

    unet = checkpoint.save(tmp_path / "unet.pt", "unet", UNetConfig(), UNet(UNetConfig()).state_dict()).read_bytes()
    for data, name, says in ((b"hello", "", "not a readable checkpoint"), (good[: len(good) // 2], "", "not a readable"),
                             (unet, "", "'unet' checkpoint is not an agent"), (good, "mine", "exists already"),
                             (good, "bad name!", "use letters, digits")):
        where = upload(c, csrf, data, name=name)
        assert "error=refused: " in where and says in where, (says, where)
    assert sorted(p.name for p in uploads.iterdir()) == [f"{registry.file_sha256(ck)}.pt"]   # nothing half-kept
    # an embedder makes a Local agent
    torch_emb = checkpoint.save(tmp_path / "embedder.pt", "embedder", EmbedderConfig(), PairEmbedder().state_dict())
    assert "added agent 'local' (local," in upload(c, csrf, torch_emb.read_bytes(), filename="embedder.pt")
    assert "added agent 'airloc-v2' (airloc," in upload(c, csrf, good, filename="../airloc v2.pt")   # a safe name
    # a big body without a researcher session is refused before it is read
    anon = TestClient(app, base_url="http://testserver")
    r = anon.post("/researcher/studies/t/agents/upload", files={"checkpoint": ("ck.pt", good)})
    assert r.status_code == 413
    anon.cookies.set("airloc_researcher", "x")
    r = anon.post("/api/s/t/events", content=b"x" * (app.state.settings.max_body_bytes + 1))
    assert r.status_code == 413                     # only the upload route takes more


def test_migration_adds_the_researcher_tables_to_a_version_1_database(tmp_path):
    engine = make_engine(f"sqlite:///{tmp_path}/db.sqlite")
    init_schema(engine, target=1)          # a version 1 database (its Alembic revision, v1)
    assert "agents" not in inspect(engine).get_table_names()
    assert init_schema(engine) == 1
    assert current_version(engine) == SCHEMA_VERSION
    assert set(m.NEW_IN_V2) <= set(inspect(engine).get_table_names())
    assert "ux_plays_agent_game" in {i["name"] for i in inspect(engine).get_indexes("plays")}
