"""`airloc serve`: a real server process, the default study wiring, and start-up errors."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from app.main import create_app
from app.services import studies as st
from app.settings import Settings
from app.studies import StudyError, parse_study
from helpers import build_test_dataset, free_port, study_toml
from model.paths import PROJECT_ROOT


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return build_test_dataset(tmp_path_factory.mktemp("data"))


def test_serve_runs_a_real_server(dataset, tmp_path):
    f = tmp_path / "s.toml"
    f.write_text(study_toml(dataset.path))
    port = free_port()
    db = tmp_path / "var" / "study.sqlite"
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", "serve", "--study", str(f), "--port", str(port),
                             "--db", f"sqlite:///{db}", "--log-level", "warning"],
                            cwd=PROJECT_ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 30
        while True:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/s/t", timeout=2) as r:
                    page = r.read().decode()
                break
            except OSError:
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise AssertionError(f"server did not come up: {proc.stdout.read() if proc.poll() is not None else ''}")
                time.sleep(0.2)
        assert "Before you start" in page
        req = urllib.request.Request(f"http://127.0.0.1:{port}/api/s/t/session")
        with pytest.raises(urllib.error.HTTPError) as e:
            urllib.request.urlopen(req, timeout=2)
        assert e.value.code == 401 and json.loads(e.value.read())["error"] == "no_session"
        assert db.exists()
    finally:
        proc.terminate()
        out, _ = proc.communicate(timeout=10)
    assert f"entry link: http://127.0.0.1:{port}/s/t" in out


def test_serve_reports_a_bad_study_and_exits_2(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text("id = 'x'\n")
    r = subprocess.run([sys.executable, "-m", "app.cli", "serve", "--study", str(f), "--db",
                        f"sqlite:///{tmp_path}/db.sqlite"], cwd=PROJECT_ROOT, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2
    assert "airloc: error:" in r.stderr and "title: required key is missing" in r.stderr


def test_default_dataset_comes_from_ensure_default(dataset, monkeypatch):
    calls = []

    def fake_ensure_default(path=None, progress=True):
        calls.append(progress)
        return dataset.path

    import model.data.synth

    monkeypatch.setattr(model.data.synth, "ensure_default", fake_ensure_default)
    text = study_toml("x").replace('dataset = "x"', 'dataset = "default"')
    s = st.open_study(parse_study(text, "s.toml"))
    assert calls == [True] and s.dataset.hash == dataset.hash


def test_default_settings_serve_the_demo_study():
    s = Settings()
    assert s.studies == [PROJECT_ROOT / "studies" / "demo.toml"]
    assert s.database_url == "sqlite:///var/airloc.sqlite"


def test_settings_from_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("AIRLOC_DATABASE_URL", f"sqlite:///{tmp_path}/env.sqlite")
    monkeypatch.setenv("AIRLOC_MAX_BODY_BYTES", "2048")
    s = Settings()
    assert s.database_url.endswith("env.sqlite") and s.max_body_bytes == 2048


def test_request_threads_follow_the_backend_unless_set(monkeypatch):
    monkeypatch.delenv("AIRLOC_THREADS", raising=False)
    assert Settings(database_url="sqlite:///x.sqlite").request_threads == 40
    assert Settings(database_url="postgresql+psycopg://u@h/db").request_threads == 8
    assert Settings(database_url="postgresql+psycopg://u@h/db", threads=24).request_threads == 24
    monkeypatch.setenv("AIRLOC_THREADS", "12")
    assert Settings(database_url="sqlite:///x.sqlite").request_threads == 12


def test_same_study_id_twice_is_refused(dataset, tmp_path):
    a, b = tmp_path / "a.toml", tmp_path / "b.toml"
    a.write_text(study_toml(dataset.path))
    b.write_text(study_toml(dataset.path))
    with pytest.raises(ValueError, match="study id 't' is also used by"):
        create_app(Settings(database_url=f"sqlite:///{tmp_path}/db.sqlite", studies=[a, b]))


def test_changed_dataset_under_a_running_study_is_refused(dataset, tmp_path):
    from fastapi.testclient import TestClient

    f = tmp_path / "s.toml"
    f.write_text(study_toml(dataset.path))
    url = f"sqlite:///{tmp_path}/db.sqlite"
    c = TestClient(create_app(Settings(database_url=url, studies=[f])))
    c.post("/s/t/consent", data={"decision": "accept", "participant": "p"})
    other = build_test_dataset(tmp_path / "other", seed=1)
    f.write_text(study_toml(other.path))
    with pytest.raises(StudyError, match="already has 1 participants on dataset"):
        create_app(Settings(database_url=url, studies=[f]))
