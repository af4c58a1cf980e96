"""The work's direct 500 -> 256 resize against ours (260 -> centre crop 256): with the direct
resize the edge patches' outermost pixel lines come from a filter cut off at the image border,
and a simple probe (sharpness of the outermost line against the next one) tells which side of a
patch lies on the area's edge; with ours it cannot (docs/results/appendix-a.md)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from app.cli import main
from model.data.areas import AreaParams, border_for, preprocessing_text, to_area
from model.data.border_leak import SIDES, border_leak, on_area_edge, outer_sharpness
from model.rules import Grid
from conftest import DUBAI, need


def _noise(seed=0, size=1500):
    return np.random.default_rng(seed).integers(0, 256, (size, size, 3), dtype=np.uint8)


def test_direct_resize_is_the_plain_resize_to_256():
    src = _noise(size=500)
    t = torch.from_numpy(src.copy()).permute(2, 0, 1).float().div(255)[None]
    plain = F.interpolate(t, size=(256, 256), mode="bilinear", align_corners=False, antialias=True)[0].numpy()
    p = AreaParams(500, 256, border_for("direct"))
    assert p.resize == "direct" and p.border == 0 and AreaParams().resize == "crop"
    np.testing.assert_array_equal(to_area(src, p), plain)
    assert border_for("crop") == 2 and border_for("crop", 3) == 3
    with pytest.raises(ValueError, match="no border"):
        border_for("direct", 2)
    # the manifest text of a default import is the one every earlier import wrote (hashes do not move)
    assert preprocessing_text(2) == ("float [0,1] -> bilinear antialiased resize to area_px + 2*border -> "
                                     "centre crop area_px")
    assert "direct" in preprocessing_text(0)


@pytest.mark.parametrize("out", [256, 260])
def test_only_the_outermost_row_has_a_cut_off_kernel(out):
    """Impulse responses of the 500 -> out resize: the kernel of row 0 (and of the last row) loses
    the tap that would fall outside the image and is renormalised, so it sits 0.21 source px
    further in and keeps more of the source's noise than any other row. Ours trims those rows of
    the 260 resize (it keeps rows 2 .. 257); the direct resize keeps them."""
    eye = torch.eye(500)[None, None]
    W = F.interpolate(eye, size=(out, 500), mode="bilinear", align_corners=False, antialias=True)[0, 0]
    taps = (W.abs() > 1e-7).sum(1)
    assert taps[0] == taps[-1] == 3 and int(taps.max()) == 4
    centre = (W * torch.arange(500.0)).sum(1)
    shift = (centre - ((torch.arange(out) + 0.5) * 500 / out - 0.5)).abs()
    assert shift[0] > 0.2 and shift[-1] > 0.2 and float(shift[1:-1].max()) < 0.04
    var = (W ** 2).sum(1)            # white-noise variance each output row keeps
    assert var[0] > 1.2 * var[1] and var[0] > var[1:-1].max() and var[-1] > var[1:-1].max()


def test_edge_sides():
    g = Grid()
    edge = [(c, s) for c in g.cells() for s in SIDES if on_area_edge(g, c, s)]
    assert len(edge) == 20 and ((0, 0), "top") in edge and ((4, 2), "bottom") in edge and ((2, 2), "top") not in edge
    assert not any(on_area_edge(Grid(7, 7, 32, 4), c, s) for c in Grid(7, 7, 32, 4).cells() for s in SIDES)


def test_outer_sharpness_sees_a_sharper_outer_line():
    rng = np.random.default_rng(0)
    p = rng.random((3, 48, 48)).astype(np.float32)
    p[:, 1:, :] = (p[:, 1:, :] + np.roll(p[:, 1:, :], 1, axis=2)) / 2   # every line but the top one smoothed
    assert outer_sharpness(p, "top") > 0.2 and abs(outer_sharpness(p, "left")) < 0.2


def test_probe_detects_the_direct_resize_on_noise():
    r = border_leak([_noise()])
    d, c = r["direct"], r["crop"]
    assert d.sides == c.sides == 900 and d.edge_sides == 180
    assert d.auc > 0.6 and d.p_value < 1e-6 and d.mean_edge > d.mean_interior
    assert abs(c.auc - 0.5) < 0.05 and c.p_value > 0.01


@pytest.mark.shared
def test_probe_detects_the_direct_resize_on_dubai():
    from model.data import importers
    from model.data.prepare import read_rgb

    sources, _ = importers.dubai(need(DUBAI))
    sources = sorted(sources, key=lambda s: s.rel)
    picks = [sources[int(j)] for j in np.linspace(0, len(sources) - 1, 4)]
    r = border_leak([read_rgb(s.image) for s in picks])
    d, c = r["direct"], r["crop"]
    assert d.areas == c.areas >= 8
    assert d.auc > 0.58 and d.p_value < 1e-4
    assert abs(c.auc - 0.5) < 0.06 and c.p_value > 0.01


def test_import_direct_and_the_probe_command(tiny_folder, tmp_path, capsys):
    src, masks = tiny_folder
    out = tmp_path / "direct"
    assert main(["data", "import", "folder", str(src), "--masks", str(masks), "--resize", "direct",
                 "--out", str(out), "--quiet"]) == 0
    m = json.loads((out / "manifest.json").read_text())
    assert m["options"]["border"] == 0 and "direct" in m["preprocessing"]
    assert main(["data", "import", "folder", str(src), "--resize", "direct", "--border", "2",
                 "--out", str(tmp_path / "bad"), "--quiet"]) != 0
    capsys.readouterr()
    assert main(["data", "border-leak", "folder", str(src), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert set(rep) == {"images", "crop", "direct"} and rep["direct"]["sides"] == rep["crop"]["sides"] == 400
