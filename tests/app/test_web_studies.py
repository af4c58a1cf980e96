"""Study definition files: the demo parses, and every kind of mistake gets a clear message."""

from __future__ import annotations

from pathlib import Path

import pytest

from app.cli import main as cli
from app.services.studies import open_study
from app.studies import StudyError, load_study, parse_study
from helpers import build_test_dataset, study_toml
from model.paths import PROJECT_ROOT


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return build_test_dataset(tmp_path_factory.mktemp("data"))


def test_demo_study_is_valid():
    d = load_study(PROJECT_ROOT / "studies" / "demo.toml")
    assert d.id == "demo" and d.dataset == "default" and d.split == "test" and d.practice_split == "train"
    assert d.games.per_difficulty == {1: 3, 2: 3, 3: 3, 4: 3} and d.games.n_scored == 12
    assert d.games.max_moves == 10 and d.games.time_limit_s == 60
    assert "Withdraw" in d.text.consent


def base(**over) -> str:
    text = study_toml("/nowhere")
    for k, v in over.items():
        text = text.replace(k, v)
    return text


@pytest.mark.parametrize("edit, says", [
    ({'split = "test"': 'split = "dev"'}, "split: Value error, unknown split 'dev'"),
    ({'practice_split = "train"': 'practice_split = "test"'}, "practice_split must differ"),
    ({'id = "t"': 'id = "Bad Id"'}, "id: String should match pattern"),
    ({"time_limit_s = 60": "time_limit_s = -1"}, "games.time_limit_s: Input should be greater than 0"),
    ({"time_limit_s = 60": "time_limit_s = 60\ncolour = 'red'"}, "games.colour: unknown key"),
    ({"[text]": "[texts]"}, "texts: unknown key"),
    ({'redirect_url = ""': 'redirect_url = "ftp://x"'}, "completion.redirect_url: Value error, must start with https://"),
    ({"{ 1 = 1, 2 = 1, 3 = 1, 4 = 1 }": "{ 1 = 0 }"}, "at least one scored game"),
    ({'title = "Test study t"': 'title = "Test study t'}, "not valid TOML"),
])
def test_bad_definitions_say_what_is_wrong(edit, says):
    with pytest.raises(StudyError) as e:
        parse_study(base(**edit), "studies/x.toml")
    assert str(e.value).startswith("studies/x.toml:") and says in str(e.value)


def test_missing_text_is_named():
    text = study_toml("/nowhere").split("[text]")[0]
    with pytest.raises(StudyError, match="text: required key is missing"):
        parse_study(text, "s.toml")


def test_missing_file():
    with pytest.raises(StudyError, match="no such study definition file"):
        load_study("/nowhere/study.toml")


def test_checked_against_the_dataset(dataset, tmp_path):
    ok = open_study(parse_study(study_toml(dataset.path), "ok.toml"))
    assert {d: len(p) for d, p in ok.scored_pool.items()} == {1: 1, 2: 1, 3: 1, 4: 1}
    assert len(ok.practice_pool) == 8 and all(g.split == "train" for g in ok.practice_pool)
    with pytest.raises(StudyError, match="asks for 2 games of difficulty 3, but the 'test' list .* has only 1"):
        open_study(parse_study(study_toml(dataset.path, per_difficulty={3: 2}), "s.toml"))
    with pytest.raises(StudyError, match="difficulty 5 is impossible on the 5x5 grid"):
        open_study(parse_study(study_toml(dataset.path, per_difficulty={5: 1}), "s.toml"))
    with pytest.raises(StudyError, match="dataset '/nowhere/data': .* not a prepared dataset"):
        open_study(parse_study(study_toml("/nowhere/data"), "s.toml"))


def test_study_check_and_list_commands(dataset, tmp_path, capsys):
    good = tmp_path / "good.toml"
    good.write_text(study_toml(dataset.path))
    bad = tmp_path / "bad.toml"
    bad.write_text(study_toml(dataset.path, split="val", practice_split="val"))
    assert cli(["study", "check", str(good)]) == 0
    out = capsys.readouterr().out
    assert "ok - study 't'" in out and "4 scored games from 'test'" in out and "8 practice games" in out
    assert cli(["study", "check", str(bad)]) == 2
    assert "practice_split must differ" in capsys.readouterr().err
    assert cli(["study", "list", "--dir", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "INVALID" in out and "Test study t" in out
