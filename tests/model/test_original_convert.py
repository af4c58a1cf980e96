"""`airloc checkpoint import-original`: recognising release files, what the converted checkpoint
records, and clear errors for anything else. Release-shaped files are generated here (random
weights under the release's key names); the real release is exercised in the other test files."""

from __future__ import annotations

import hashlib
from collections import OrderedDict

import pytest
import torch

from app.cli import main
from model import checkpoint
from model import original
from model.nets.embedder import EmbedderConfig, PairEmbedder
from model.nets.policy import AgentConfig, AirLocPolicy
from model.nets.unet import SegModelConfig, UNet


def save_plain(path, sd) -> str:
    """A plain state dict, as the authors' code saved it."""
    torch.save(OrderedDict((k, v.clone()) for k, v in sd.items()), path)
    return str(path)


@pytest.fixture
def release(tmp_path):
    torch.manual_seed(0)
    d = tmp_path / "release"
    for sub in ("agent-rgb", "agent-semseg", "embedder-rgb", "embedder-semseg", "unet"):
        (d / sub).mkdir(parents=True)
    files = {
        "agent": save_plain(d / "agent-rgb" / "final_model", AirLocPolicy(AgentConfig()).state_dict()),
        "agent4": save_plain(d / "agent-semseg" / "final_model",
                             AirLocPolicy(AgentConfig(embedder=EmbedderConfig(in_channels=4), seg="gt")).state_dict()),
        "emb": save_plain(d / "embedder-rgb" / "doerch_embedder", PairEmbedder().state_dict()),
        "emb4": save_plain(d / "embedder-semseg" / "doerch_embedder", PairEmbedder(EmbedderConfig(4)).state_dict()),
        "unet": save_plain(d / "unet" / "final_unet", UNet().state_dict()),
    }
    (d / "agent-rgb" / "info.json").write_text('{"AgentType": "EEAgent", "FinishedOnIter": 42110}')
    return files


def run(capsys, *args) -> tuple[int, str, str]:
    rc = main(["checkpoint", "import-original", *map(str, args)])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def raw(path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=True)


def test_rgb_agent_becomes_an_ordinary_agent_checkpoint(release, tmp_path, capsys):
    from model.agents.airloc import AirLocAgent

    out = tmp_path / "a.pt"
    rc, text, _ = run(capsys, release["agent"], "--out", out)
    assert rc == 0 and "airloc-original-rgb" in text and f"airloc:{out}" in text
    ck = checkpoint.load(out)
    assert ck["kind"] == "agent"
    cfg = ck["config"]
    assert isinstance(cfg, AgentConfig)
    assert (cfg.position.index, cfg.position.table_rows, cfg.position.stride, cfg.position.patch) == \
        ("pixel_over_patch", 29, 52, 48)
    assert cfg.logits_in_input and cfg.residual and cfg.use_lstm and cfg.seg == "none"
    assert cfg.norm_mean == original.REFERENCE_NORM_MEAN and cfg.norm_std == original.REFERENCE_NORM_STD
    assert cfg.off_area_fill == cfg.norm_mean
    src = raw(release["agent"])
    assert ck["state_dict"].keys() == src.keys()
    assert all(torch.equal(ck["state_dict"][k], v) for k, v in src.items())
    m = ck["meta"]
    assert m["name"] == "airloc-original-rgb" and m["repository"] == "aleksispi/airloc"
    assert m["source"]["sha256"] == hashlib.sha256(open(release["agent"], "rb").read()).hexdigest()
    assert m["source"]["authors_info"]["FinishedOnIter"] == 42110
    diffs = "\n".join(m["differences"])
    for field in ("position.index", "position.table_rows", "norm_mean", "norm_std", "off_area_fill"):
        assert f"{field} = " in diffs
    conv = "\n".join(m["conventions"])
    assert "[x ; l]" in conv and "residual=True" in conv and "antialiased" in conv
    agent = AirLocAgent.from_checkpoint(out)
    assert agent.name == "airloc-original-rgb" and agent.off_area_fill == cfg.norm_mean


def test_every_config_difference_is_listed():
    cfg = original.agent_config(EmbedderConfig(), 256, False, (0.1, 0.2, 0.3), (0.2, 0.2, 0.2), None)
    listed = {line.split(" = ")[0] for line in original.differences(cfg)}
    assert listed == {"position.index", "position.table_rows", "logits_in_input", "norm_mean", "norm_std",
                      "off_area_fill"}


def test_release_folder_and_default_output(release, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("AIRLOC_RUNS", str(tmp_path / "runs"))
    rc, _, _ = run(capsys, tmp_path / "release" / "agent-rgb")
    assert rc == 0
    assert checkpoint.load(tmp_path / "runs" / "original" / "airloc-original-rgb.pt")["kind"] == "agent"


def test_embedder_and_unet_files(release, tmp_path, capsys):
    from model.agents.local import LocalAgent
    from model.nets.embedder import EmbedderModelConfig

    rc, _, _ = run(capsys, release["emb"], "--out", tmp_path / "e.pt")
    assert rc == 0
    ck = checkpoint.load(tmp_path / "e.pt")
    assert ck["kind"] == "embedder" and isinstance(ck["config"], EmbedderModelConfig)
    assert ck["config"].net == EmbedderConfig(3, 48, 256, 8) and ck["config"].seg == "none"
    assert ck["config"].off_area_fill == ck["config"].norm_mean == original.REFERENCE_NORM_MEAN
    assert ck["meta"]["name"] == "airloc-original-embedder-rgb"
    local = LocalAgent.from_checkpoint(tmp_path / "e.pt")
    assert local.off_area_fill == original.REFERENCE_NORM_MEAN

    rc, _, _ = run(capsys, release["emb4"], "--out", tmp_path / "e4.pt")
    ck = checkpoint.load(tmp_path / "e4.pt")
    assert rc == 0 and ck["config"].net.in_channels == 4 and ck["config"].seg == "gt"
    assert ck["meta"]["name"] == "airloc-original-embedder-semseg"

    rc, _, _ = run(capsys, release["unet"], "--out", tmp_path / "u.pt", "--name", "my-unet")
    ck = checkpoint.load(tmp_path / "u.pt")
    assert rc == 0 and ck["kind"] == "unet" and ck["meta"]["name"] == "my-unet"
    assert isinstance(ck["config"], SegModelConfig) and ck["config"].norm_mean == original.REFERENCE_NORM_MEAN
    net = UNet(ck["config"].net)
    net.load_state_dict(ck["state_dict"])   # BatchNorm statistics and counters included


def test_semseg_agent_takes_its_unet(release, tmp_path, capsys):
    out = tmp_path / "s.pt"
    rc, text, _ = run(capsys, release["agent4"], "--unet", release["unet"], "--embedder", release["emb4"],
                      "--out", out)
    assert rc == 0, text
    ck = checkpoint.load(out)
    cfg = ck["config"]
    assert cfg.seg == "unet" and cfg.embedder.in_channels == 4 and cfg.unet.base == 4
    u = raw(release["unet"])
    assert all(torch.equal(ck["state_dict"][f"seg_net.{k}"], v) for k, v in u.items())
    assert ck["meta"]["name"] == "airloc-original-semseg"
    assert ck["meta"]["embedder_file"]["equals_agent_patch_emb"] is False   # random weights here
    assert ck["meta"]["unet_file"]["sha256"] == hashlib.sha256(open(release["unet"], "rb").read()).hexdigest()


def test_agent_without_patch_emb_takes_the_embedder_file(release, tmp_path, capsys):
    sd = {k: v for k, v in raw(release["agent"]).items() if not k.startswith("patch_emb.")}
    p = save_plain(tmp_path / "final_model", sd)
    rc, _, _ = run(capsys, p, "--embedder", release["emb"], "--out", tmp_path / "a.pt")
    assert rc == 0
    ck = checkpoint.load(tmp_path / "a.pt")
    e = raw(release["emb"])
    assert all(torch.equal(ck["state_dict"][f"patch_emb.{k}"], v) for k, v in e.items())


def test_normalisation_overrides(release, tmp_path, capsys, tiny_dataset):
    rc, _, _ = run(capsys, release["agent"], "--norm-mean", 0.4, 0.5, 0.6, "--norm-std", 0.2, 0.3, 0.25,
                   "--out", tmp_path / "n.pt")
    cfg = checkpoint.load(tmp_path / "n.pt")["config"]
    assert rc == 0 and cfg.norm_mean == (0.4, 0.5, 0.6) and cfg.norm_std == (0.2, 0.3, 0.25)
    assert cfg.off_area_fill == (0.4, 0.5, 0.6)

    rc, _, _ = run(capsys, release["agent"], "--stats-from", tiny_dataset.path, "--out", tmp_path / "s.pt")
    ck = checkpoint.load(tmp_path / "s.pt")
    import numpy as np

    a = np.asarray(tiny_dataset.areas[tiny_dataset.split_indices("train")], np.float64)
    assert rc == 0
    assert np.allclose(ck["config"].norm_mean, a.mean((0, 2, 3)), atol=1e-9)
    assert np.allclose(ck["config"].norm_std, a.std((0, 2, 3)), atol=1e-9)
    assert "split train" in ck["meta"]["normalisation"]["from"]


def test_checkpoint_info(release, tmp_path, capsys):
    run(capsys, release["agent"], "--out", tmp_path / "a.pt")
    assert main(["checkpoint", "info", str(tmp_path / "a.pt")]) == 0
    text = capsys.readouterr().out
    assert "aleksispi/airloc" in text and "position.table_rows = 29" in text


# -- errors -----------------------------------------------------------------------------------
def expect_error(capsys, *args, match: str) -> str:
    rc, _, err = run(capsys, *args)
    assert rc == 2, err
    assert err.startswith("airloc: error: ") and match in err, err
    return err


def test_not_a_release_file(tmp_path, capsys):
    expect_error(capsys, tmp_path / "nothing", match="no such file")
    (tmp_path / "notes.txt").write_text("hello")
    expect_error(capsys, tmp_path / "notes.txt", match="not a PyTorch file")
    torch.save([torch.zeros(2)], tmp_path / "list.pt")
    expect_error(capsys, tmp_path / "list.pt", match="holds a list, not a state dict")
    torch.save({"epoch": 3}, tmp_path / "wrapped.pt")
    expect_error(capsys, tmp_path / "wrapped.pt", match="entry 'epoch' is a int, not a tensor")
    torch.save({"encoder.weight": torch.zeros(2, 2)}, tmp_path / "other.pt")
    expect_error(capsys, tmp_path / "other.pt", match="match none of the original AiRLoc agent, embedder or U-Net")
    torch.save({}, tmp_path / "empty.pt")
    expect_error(capsys, tmp_path / "empty.pt", match="empty state dict")
    (tmp_path / "folder").mkdir()
    expect_error(capsys, tmp_path / "folder", match="final_model or doerch_embedder or final_unet")


def test_already_converted(release, tmp_path, capsys):
    run(capsys, release["agent"], "--out", tmp_path / "a.pt")
    expect_error(capsys, tmp_path / "a.pt", "--out", tmp_path / "b.pt", match="already an AiRLoc checkpoint")


def test_unknown_keys_and_wrong_shapes_are_named(release, tmp_path, capsys):
    sd = raw(release["agent"])
    extra = save_plain(tmp_path / "extra", {**sd, "rnn.weight_ih_l1": torch.zeros(3)})
    expect_error(capsys, extra, match="rnn.weight_ih_l1")
    missing = save_plain(tmp_path / "missing", {k: v for k, v in sd.items() if k != "fc.bias"})
    expect_error(capsys, missing, match="lacks: fc.bias")
    bad = save_plain(tmp_path / "bad", {**sd, "patch_emb.fc_int.weight": torch.zeros(256, 900)})
    expect_error(capsys, bad, match="patch_emb.fc_int.weight has shape [256,900] in the file, "
                                     "but the product's AiRLoc policy")
    err = expect_error(capsys, bad, match="expects [256,972]")
    assert "bad" in err
    e = raw(release["emb"])
    five = save_plain(tmp_path / "five", {**e, "start_double_conv1.block1.conv.weight": torch.zeros(6, 5, 3, 3)})
    expect_error(capsys, five, match="takes 5 input channels")
    lstm = save_plain(tmp_path / "lstm", {**sd, "rnn.weight_ih_l0": torch.zeros(1024, 100)})
    expect_error(capsys, lstm, match="rnn.weight_ih_l0 has shape [1024,100]")


def test_semseg_agent_needs_a_unet(release, tmp_path, capsys):
    expect_error(capsys, release["agent4"], "--out", tmp_path / "s.pt", match="pass --unet PATH")
    assert not (tmp_path / "s.pt").exists()
    expect_error(capsys, release["agent4"], "--unet", release["emb"], match="an original embedder file, not a U-Net")
    expect_error(capsys, release["agent"], "--unet", release["unet"], match="--unet is for the segmentation agent")
    expect_error(capsys, release["emb"], "--unet", release["unet"], match="only apply to agents")
    u = raw(release["unet"])
    badu = save_plain(tmp_path / "final_unet", {**u, "up1.up.weight": torch.zeros(64, 16, 2, 2)})
    expect_error(capsys, release["agent4"], "--unet", badu,
                 match="up1.up.weight has shape [64,16,2,2] in the file, but the product's U-Net")


def test_existing_output_is_kept(release, tmp_path, capsys):
    out = tmp_path / "a.pt"
    out.write_bytes(b"precious")
    expect_error(capsys, release["agent"], "--out", out, match="already exists")
    assert out.read_bytes() == b"precious"
    rc, _, _ = run(capsys, release["agent"], "--out", out, "--overwrite")
    assert rc == 0 and checkpoint.load(out)["kind"] == "agent"


def test_bad_normalisation_options(release, tmp_path, capsys, tiny_dataset):
    expect_error(capsys, release["agent"], "--norm-mean", 0.5, 0.5, 0.5, match="give both --norm-mean and --norm-std")
    expect_error(capsys, release["agent"], "--norm-mean", 0.5, 0.5, 0.5, "--norm-std", 0.2, 0, 0.2,
                 match="std must be positive")
    expect_error(capsys, release["agent"], "--stats-from", tiny_dataset.path, "--norm-mean", 0.5, 0.5, 0.5,
                 "--norm-std", 0.2, 0.2, 0.2, match="not both")
    expect_error(capsys, release["agent"], "--stats-from", tmp_path / "nope", match="not a prepared dataset")


def test_the_converter_lives_in_model_original_and_its_old_path_still_works():
    import model.agents.original as old
    from model.original import release

    assert old is release and original.convert is release.convert and original.REPOSITORY == release.REPOSITORY
