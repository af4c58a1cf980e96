"""`import model` registers AiRLoc-v0 (idempotently), so a Gymnasium user's first lines work,
and the snippet in docs/data.md runs as written."""

from __future__ import annotations

import re
import subprocess
import sys

import gymnasium as gym

import model
from model.paths import PROJECT_ROOT


def test_import_model_then_gym_make_in_a_fresh_interpreter(env_dataset):
    code = ("import model, gymnasium as gym\n"
            f"env = gym.make('AiRLoc-v0', dataset={str(env_dataset.path)!r})\n"
            "obs, info = env.reset(seed=0)\n"
            "print(type(env.unwrapped).__name__, obs['patch'].shape, env.action_space.n)\n"
            "env = gym.make('model.env.gym_env:AiRLoc-v0', dataset=" + repr(str(env_dataset.path)) + ")\n"
            "print('namespaced ok')\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=PROJECT_ROOT)
    assert r.returncode == 0, r.stderr
    assert "AirLocEnv (3, 48, 48) 8" in r.stdout and "namespaced ok" in r.stdout


def test_registration_is_idempotent():
    spec = gym.spec("AiRLoc-v0")
    model.env.register()
    model.env.register()
    import importlib

    importlib.reload(model)
    assert gym.spec("AiRLoc-v0") == spec and spec.entry_point == "model.env.gym_env:AirLocEnv"
    assert sum(1 for k in gym.registry if k == "AiRLoc-v0") == 1


def test_the_docs_snippet_runs(env_dataset, monkeypatch, capsys):
    text = (PROJECT_ROOT / "docs" / "data.md").read_text()
    snippet = next(s for s in re.findall(r"```python\n(.*?)```", text, re.S) if "AiRLoc-v0" in s)
    from model.data import synth

    monkeypatch.setattr(synth, "ensure_default", lambda *a, **k: env_dataset.path)   # not the 216-area default
    exec(compile(snippet, "docs/data.md", "exec"), {})
    assert "(3, 48, 48)" in capsys.readouterr().out
