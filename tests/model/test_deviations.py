"""docs/deviations.md is what `airloc train deviations` writes from the presets: regenerated here
and compared, so the table cannot drift from the code."""

from __future__ import annotations

import typing

from model.paths import PROJECT_ROOT
from model.train import deviations, presets


def test_the_committed_table_is_the_generated_one():
    committed = (PROJECT_ROOT / "docs" / "deviations.md").read_text()
    assert deviations.render() == committed, (
        "docs/deviations.md is out of date: run `airloc train deviations --out docs/deviations.md`")


def test_every_row_is_a_deviation_and_every_value_a_valid_setting():
    classes = deviations._args_classes()
    for p in presets.POINTS:
        cls = classes[p.trainer]
        default = deviations._field(cls, p.field).default
        _, committed = deviations.committed_args(p.trainer)
        ours = {default, committed.get(p.field, default)}
        theirs = {v for v in (p.thesis, p.code) if v is not presets.UNSTATED}
        assert theirs and ours != theirs or len(ours) > 1, p.field     # differs somewhere
        for name in ("thesis", "authors-code"):
            # each preset builds a valid Args (Literal choices included) and sets what the point says
            a = presets.args(cls, name, dataset="ds", **({"embedder": "e"} if p.trainer == "agent" else {}))
            v = p.thesis if name == "thesis" else p.code
            assert getattr(a, p.field) == (default if v is presets.UNSTATED else v)
            choices = typing.get_args(typing.get_type_hints(cls)[p.field])
            if isinstance(v, str):
                assert v in choices, (p.field, v, choices)
    assert {p.field for p in presets.POINTS} >= {"freeze_embedder", "reward", "lr", "position_freq", "residual",
                                                 "logits_in_input", "norm_group", "difficulty", "jumps"}


def test_the_command_writes_and_checks(tmp_path, capsys):
    from app.cli import main

    out = tmp_path / "d.md"
    assert main(["train", "deviations", "--out", str(out)]) == 0
    assert out.read_text() == deviations.render()
    assert main(["train", "deviations", "--out", str(out), "--check"]) == 0
    out.write_text("stale")
    assert main(["train", "deviations", "--out", str(out), "--check"]) == 1
    assert "differs" in capsys.readouterr().out
