"""Checkpoints rebuild only the config classes of an explicit registry: a file naming any other
class is refused with a clear error before anything is imported, and the stored arguments must
be fields of the registered class. The committed checkpoints name registered classes."""

from __future__ import annotations

import io
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from model import checkpoint
from model.checkpoint import CONFIG_CLASSES, CheckpointError
from model.nets.embedder import EmbedderConfig, EmbedderModelConfig
from model.nets.policy import AgentConfig, AirLocPolicy
from model.nets.unet import SegModelConfig, UNetConfig
from model.paths import PROJECT_ROOT


def forged(path: Path, config: dict, kind: str = "agent") -> Path:
    """A file in the checkpoint format with `config` as its config dict."""
    buf = io.BytesIO()
    torch.save({"format": checkpoint.FORMAT, "version": checkpoint.VERSION, "kind": kind, "config": config,
                "state_dict": {}, "meta": {}}, buf)
    path.write_bytes(buf.getvalue())
    return path


def test_committed_checkpoints_name_registered_classes():
    paths = sorted((PROJECT_ROOT / "checkpoints").glob("*/*.pt"))
    assert paths
    for p in paths:
        name = torch.load(p, map_location="cpu", weights_only=True)["config"]["__class__"]
        assert name in CONFIG_CLASSES, (p, name)
        assert isinstance(checkpoint.load(p)["config"], CONFIG_CLASSES[name])


@pytest.mark.parametrize("cfg", [AgentConfig(use_lstm=False), EmbedderConfig(n_out=80),
                                 EmbedderModelConfig(), SegModelConfig(), UNetConfig(base=2),
                                 AgentConfig(seg="unet", embedder=EmbedderConfig(in_channels=4), unet=UNetConfig())])
def test_every_registered_class_round_trips(tmp_path, cfg):
    p = checkpoint.save(tmp_path / "c.pt", "x", cfg, {})
    assert checkpoint.load(p)["config"] == cfg


@pytest.mark.parametrize("name", ["this:s", "os:system", "subprocess:Popen", "builtins:eval",
                                  "model.nets.policy:AirLocPolicy", "model.nets.position:PositionConfig",
                                  "", None, 3])
def test_a_foreign_class_is_refused_with_the_allowed_ones_listed(tmp_path, name):
    p = forged(tmp_path / "evil.pt", {"__class__": name})
    with pytest.raises(CheckpointError) as e:
        checkpoint.load(p)
    msg = str(e.value)
    assert str(p) in msg and repr(name) in msg and "not one a checkpoint may name" in msg
    assert all(allowed in msg for allowed in CONFIG_CLASSES)
    assert isinstance(e.value, ValueError)


def test_a_foreign_class_is_not_imported(tmp_path, monkeypatch):
    # a module that leaves a mark when imported, on the import path
    marker = tmp_path / "imported"
    (tmp_path / "airloc_probe_module.py").write_text(f"open({str(marker)!r}, 'w').close()\nclass Cfg:\n    pass\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    p = forged(tmp_path / "probe.pt", {"__class__": "airloc_probe_module:Cfg"})
    with pytest.raises(CheckpointError, match="airloc_probe_module:Cfg"):
        checkpoint.load(p)
    assert not marker.exists() and "airloc_probe_module" not in sys.modules


def test_this_is_not_imported_in_a_fresh_interpreter(tmp_path):
    # `import this` prints the Zen of Python: what the old loader did for `this:s`
    p = forged(tmp_path / "this.pt", {"__class__": "this:s"})
    q = forged(tmp_path / "os.pt", {"__class__": "os:system", "command": "touch " + str(tmp_path / "ran")})
    code = ("import sys\nfrom model import checkpoint\n"
            f"for p in ({str(p)!r}, {str(q)!r}):\n"
            "    try:\n        checkpoint.load(p)\n    except checkpoint.CheckpointError as e:\n        print('refused', e)\n"
            "    else:\n        print('LOADED')\n"
            "print('this imported' if 'this' in sys.modules else 'this not imported')\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         cwd=PROJECT_ROOT).stdout
    assert out.count("refused") == 2 and "LOADED" not in out, out
    assert "this not imported" in out and "Beautiful is better than ugly" not in out, out
    assert not (tmp_path / "ran").exists()


def test_only_the_fields_of_the_class_are_accepted(tmp_path):
    good = checkpoint.config_to_dict(AgentConfig())
    with pytest.raises(CheckpointError, match=r"AgentConfig has no field\(s\) __init__, evil"):
        checkpoint.load(forged(tmp_path / "a.pt", {**good, "evil": 1, "__init__": 2}))
    nested = {**good, "embedder": {**good["embedder"], "__class__": "os:system"}}
    with pytest.raises(CheckpointError, match=r"EmbedderConfig has no field\(s\) __class__"):
        checkpoint.load(forged(tmp_path / "b.pt", nested))
    with pytest.raises(CheckpointError, match="AgentConfig.embedder: expected the fields of EmbedderConfig"):
        checkpoint.load(forged(tmp_path / "c.pt", {**good, "embedder": "os:system"}))
    with pytest.raises(CheckpointError, match="AgentConfig.hidden: expected a number"):
        checkpoint.load(forged(tmp_path / "d.pt", {**good, "hidden": torch.zeros(2)}))
    with pytest.raises(CheckpointError, match="AgentConfig.norm_mean: expected a sequence"):
        checkpoint.load(forged(tmp_path / "e.pt", {**good, "norm_mean": {"a": 1}}))
    with pytest.raises(CheckpointError, match="not a valid AgentConfig .*unknown segmentation mode"):
        checkpoint.load(forged(tmp_path / "f.pt", {**good, "seg": "magic"}))
    with pytest.raises(CheckpointError, match="the config is a list"):
        checkpoint.load(forged(tmp_path / "g.pt", [1, 2]))
    # fields left out take their defaults (older files)
    short = {"__class__": good["__class__"], "hidden": 256}
    assert checkpoint.load(forged(tmp_path / "h.pt", short))["config"] == AgentConfig()


def test_an_unregistered_config_is_not_saved(tmp_path):
    from model.nets.position import PositionConfig

    with pytest.raises(CheckpointError, match="PositionConfig is not a registered checkpoint config class"):
        checkpoint.save(tmp_path / "p.pt", "x", PositionConfig(), {})
    assert not (tmp_path / "p.pt").exists()


def test_an_upload_naming_a_foreign_class_is_an_upload_error(tmp_path):
    from app.services.agent_uploads import UploadError, _load_checked

    p = forged(tmp_path / "evil.pt", {"__class__": "this:s"})
    with pytest.raises(UploadError) as e:
        _load_checked(p, "evil.pt")
    msg = str(e.value)
    assert msg.startswith("evil.pt: ") and "'this:s'" in msg and "model.nets.policy:AgentConfig" in msg
    assert str(tmp_path) not in msg           # the server's path stays out of the reason
    # a good one still passes
    good = checkpoint.save(tmp_path / "good.pt", "agent", AgentConfig(), AirLocPolicy().state_dict())
    assert _load_checked(good, "good.pt") == "airloc"
