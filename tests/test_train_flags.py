"""train.py's common flags are shorthands of --set: one list of assignments, applied in
command-line order by config.override, so a shorthand and its --set give the same config."""

from __future__ import annotations

from pathlib import Path

import pytest

import train
from jaxnormals import predict

ROOT = Path(__file__).resolve().parents[1]
PAPER = ["--config", str(ROOT / "configs" / "paper.py")]


def _config(*argv):
    return train.build_config(train.parse_args(list(argv)))


@pytest.mark.parametrize("flag, field, value", [
    ("--scales", "model.scales", "0.01,0.03,0.05"),
    ("--scales", "model.scales", "0.02"),
    ("--data", "data.data_dir", "/some/pcpnet"),
    ("--epochs", "train.epochs", "7"),
    ("--batch-size", "train.batch_size", "8"),
    ("--seed", "train.seed", "3"),
    ("--init-from", "train.init_from", "runs/a,runs/b,runs/c"),
])
@pytest.mark.parametrize("preset", [[], PAPER])
def test_a_shorthand_gives_the_config_of_its_set(flag, field, value, preset):
    extra = [] if flag == "--scales" else ["--scales", "0.01,0.03,0.05"]
    by_flag = _config(*preset, *extra, flag, value)
    by_set = _config(*preset, *extra, "--set", f"{field}={value}")
    assert by_flag == by_set
    assert train.parse_args([flag, value]).set == [f"{field}={value}"]


def test_scales_set_either_way_reach_the_preset():
    # configs/paper.py derives the batch from the scales: 16 for several, 64 for one.
    assert _config(*PAPER, "--scales", "0.01,0.03").train.batch_size == 16
    assert _config(*PAPER, "--set", "model.scales=0.01,0.03").train.batch_size == 16
    assert _config(*PAPER, "--set", "model.scales=0.01,0.03",
                   "--scales", "0.05").train.batch_size == 64
    assert _config(*PAPER).train.batch_size == 64


def test_the_later_of_two_assignments_of_a_field_wins():
    assert _config("--epochs", "5", "--set", "train.epochs=3").train.epochs == 3
    assert _config("--set", "train.epochs=3", "--epochs", "5").train.epochs == 5
    assert _config("--seed", "1", "--seed", "2").train.seed == 2
    args = train.parse_args(["--seed", "1", "--set", "model.pooling=mean", "--epochs", "4",
                             "--set", "train.seed=9"])
    assert args.set == ["train.seed=1", "model.pooling=mean", "train.epochs=4", "train.seed=9"]
    config = train.build_config(args)
    assert (config.train.seed, config.train.epochs, config.model.pooling) == (9, 4, "mean")


def test_default_and_spaces_in_init_from_either_way():
    shipped = (str(predict.default_model_path()),)
    assert _config("--scales", "0.03,0.04", "--init-from", "default").train.init_from == shipped
    assert _config("--scales", "0.03,0.04", "--set",
                   "train.init_from=default").train.init_from == shipped
    assert _config("--scales", "0.03,0.04", "--set",
                   "train.init_from=runs/a, runs/b").train.init_from == ("runs/a", "runs/b")


def test_resume_reads_the_run_config_unless_scales_are_set(tmp_path):
    from jaxnormals import config as config_lib

    run = tmp_path / "run"
    run.mkdir()
    saved = _config("--scales", "0.02", "--set", "model.pooling=mean")
    config_lib.save_json(saved, run / "config.json")
    resumed = _config("--workdir", str(run), "--resume", "--epochs", "9")
    assert resumed.model == saved.model and resumed.train.epochs == 9
    for argv in (["--scales", "0.04"], ["--set", "model.scales=0.04"]):
        fresh = _config("--workdir", str(run), "--resume", *argv)
        assert fresh.model.scales == (0.04,) and fresh.model.pooling != "mean"


def test_each_shorthand_names_its_field_in_the_help(capsys):
    with pytest.raises(SystemExit):
        train.parse_args(["--help"])
    text = capsys.readouterr().out
    for flag, field, *_ in train.SHORTHANDS:
        assert flag in text and f"shorthand of --set {field}=" in text
