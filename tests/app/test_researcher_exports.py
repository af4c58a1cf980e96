"""Exports: one schema for human and agent rows, a dictionary of every column, and text that a
spreadsheet would run as a formula written so that it is only shown."""

from __future__ import annotations

import csv
import io
import warnings

import pytest

warnings.filterwarnings("ignore", message=".*httpx.*")
from fastapi.testclient import TestClient  # noqa: E402

from app.main import create_app  # noqa: E402
from app.services import exports as ex  # noqa: E402
from app.settings import Settings  # noqa: E402
from helpers import TEST_PASSWORD, agents_toml, build_test_dataset, researcher_client, study_toml  # noqa: E402
from pgtest import db_url  # noqa: E402


@pytest.mark.parametrize("raw, shown", [
    ("=HYPERLINK(\"http://x\")", "'=HYPERLINK(\"http://x\")"), ("+1-555", "'+1-555"), ("-2+3", "'-2+3"),
    ("@SUM(A1)", "'@SUM(A1)"), ("\tcmd", "'\tcmd"), ("\rcmd", "'\rcmd"), ("a=1", "a=1"), ("", ""), ("p1", "p1"),
])
def test_text_that_would_run_as_a_formula_is_neutralised(raw, shown):
    assert ex.cell(raw) == shown


def test_numbers_stay_numbers():
    assert ex.cell(-1) == "-1" and ex.cell(-0.5) == "-0.5" and ex.cell(True) == "true" and ex.cell(None) == ""


def test_every_column_is_described_once():
    for name, cols in ex.SCHEMAS.items():
        names = [c.name for c in cols]
        assert len(names) == len(set(names)), name
        for c in cols:
            assert c.type in ("string", "integer", "number", "boolean", "datetime") and c.description
            assert c.applies_to in ("both", "human", "agent")
    assert set(ex.FILES) == set(ex.SCHEMAS)


def test_hostile_ids_and_headers_arrive_inert(tmp_path):
    ds = build_test_dataset(tmp_path / "data")
    f = tmp_path / "study.toml"
    f.write_text(study_toml(ds.path) + agents_toml(["privileged-random"]))
    app = create_app(Settings(database_url=db_url(tmp_path), studies=[f],
                              researcher_password=TEST_PASSWORD))
    hostile = {"+1-555": "=HYPERLINK(\"http://evil\",\"x\")", "@SUM": "-2+3 cmd", "-x": "\tTAB"}
    for pid, agent in hostile.items():
        c = TestClient(app, base_url="http://testserver", headers={"user-agent": agent})
        c.get("/s/t", params={"PROLIFIC_PID": pid, "STUDY_ID": "+1+1", "SESSION_ID": "@x"})
        c.post("/s/t/consent", data={"decision": "accept", "PROLIFIC_PID": pid, "STUDY_ID": "+1+1", "SESSION_ID": "@x"})
        g = c.post("/api/s/t/practice").json()
        c.post(f"/api/games/{g['game']}/start")
        c.post(f"/api/games/{g['game']}/moves", json={"step": 0, "action": 0})
    rc, _ = researcher_client(app)
    # (they are practising, not completed: asked for with participants=all)
    text = rc.get("/researcher/studies/t/export/participants.csv?participants=all").text
    rows = list(csv.DictReader(io.StringIO(text)))
    assert [r["participant"] for r in rows] == ["'+1-555", "'@SUM", "'-x"]
    assert [r["user_agent"] for r in rows] == ["'" + v for v in hostile.values()]
    assert {r["prolific_study_id"] for r in rows} == {"'+1+1"} and {r["prolific_session_id"] for r in rows} == {"'@x"}
    for line in csv.reader(io.StringIO(text)):          # no cell at all starts a formula
        assert not any(v[:1] in ("=", "+", "-", "@", "\t", "\r") for v in line)
    moves = list(csv.DictReader(io.StringIO(rc.get("/researcher/studies/t/export/moves.csv?practice=1&participants=all").text)))
    assert {r["actor"] for r in moves} == {"'+1-555", "'@SUM", "'-x"} and {r["practice"] for r in moves} == {"true"}
    assert rc.get("/researcher/studies/t/export/nothing.csv").status_code == 404
