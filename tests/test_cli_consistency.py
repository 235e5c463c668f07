"""One command line: the same model names, list syntax and flags in predict, train.py and
evaluate.py, --version everywhere, and every argument checked before any work starts."""

from __future__ import annotations

from importlib import metadata

import numpy as np
import pytest

import evaluate
import train
from jaxnormals import predict
from jaxnormals.errors import InputError


def _no_work(monkeypatch):
    """Makes loading a model, building the benchmark or predicting fail the test."""
    import jaxnormals.datasets
    from jaxnormals import inference

    def fail(*args, **kwargs):
        pytest.fail("work started before the arguments were checked")

    for module, name in ((predict, "resolve_model"), (predict, "load_default_model"),
                         (predict, "cloud_normals"), (inference, "load_model"),
                         (jaxnormals.datasets, "ensure_builtin")):
        monkeypatch.setattr(module, name, fail)


@pytest.mark.parametrize("kwargs, match", [
    ({"settings": ["inference.orient_neighbours=0"]}, "orient_neighbours must be >= 1"),
    ({"orient": "sideways"}, "orientation must be one of none, consistent, towards, sensor"),
    ({"orient": (1.0, 2.0)}, "a point to face must be 3 finite numbers"),
    ({"orient": (0.0, float("nan"), 1.0)}, "a point to face must be 3 finite numbers"),
    ({"neighbourhood": "knn:2"}, "needs an integer K >= 3"),
    ({"neighbourhood": "radius:-1"}, "needs a finite R > 0"),
    ({"preset": "quick"}, "preset must be one of exact, balanced, fast"),
    ({"batch_size": 0}, "batch_size must be an integer >= 1"),
])
def test_library_checks_its_choices_before_predicting(monkeypatch, tmp_path, kwargs, match):
    from jaxnormals.options import PredictOptions

    _no_work(monkeypatch)
    points = np.random.default_rng(0).normal(size=(50, 3))
    with pytest.raises(InputError, match=match):
        predict.estimate_normals(points, **kwargs)
    np.savetxt(tmp_path / "c.xyz", points)
    with pytest.raises(InputError, match=match):
        predict.write_normals([tmp_path / "c.xyz"], tmp_path / "o.xyz",
                              PredictOptions(**kwargs))
    assert not (tmp_path / "o.xyz").exists()


@pytest.mark.parametrize("argv, match", [
    (["--baselines", "nosuch"], "unknown baseline 'nosuch'"),
    (["--ckpt", "default", "--baselines", "pca,nosuch"], "unknown baseline 'nosuch'"),
    (["--baselines", "pca", "--k-sweep", "2,18"], "--k-sweep needs neighbourhood sizes >= 3"),
    (["--k-sweep", "a,b"], "--k-sweep expects comma-separated integers"),
    (["--ckpt", "default", "--radii", "0.1,x"], "--radii expects comma-separated numbers"),
    (["--ckpt", "default", "--data", "/nonexistent/pcpnet"], "folder /nonexistent/pcpnet"),
])
def test_evaluate_refuses_bad_arguments_before_any_work(monkeypatch, capsys, argv, match):
    _no_work(monkeypatch)
    assert evaluate.main([*argv, "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and match in err, err


def test_evaluate_takes_o_like_predict():
    assert evaluate.parse_args(["-o", "res"]).out == "res"
    assert evaluate.parse_args(["--out", "res"]).out == "res"
    assert evaluate.parse_args(["--output", "res"]).out == "res"


@pytest.mark.parametrize("script", [train, evaluate])
def test_version_everywhere(script, capsys):
    with pytest.raises(SystemExit) as info:
        script.parse_args(["--version"])
    assert info.value.code == 0
    assert capsys.readouterr().out.strip() == f"jaxnormals {metadata.version('jaxnormals')}"


@pytest.mark.parametrize("script, argv", [
    (train, ["--epochs", "0"]), (train, ["--batch-size", "-3"]), (train, ["--seed", "-1"]),
    (evaluate, ["--batch-size", "0"]), (evaluate, ["--seed", "x"]),
])
def test_numbers_are_checked_when_parsed(script, argv, capsys):
    with pytest.raises(SystemExit) as info:
        script.parse_args(argv)
    assert info.value.code == 2
    assert "expected a" in capsys.readouterr().err


def test_train_init_from_default_is_the_shipped_weights():
    args = train.parse_args(["--scales", "0.03,0.04", "--init-from", "default"])
    config = train.build_config(args)
    assert config.train.init_from == (str(predict.default_model_path()),)
    args = train.parse_args(["--scales", "0.03,0.04", "--init-from", "runs/a, runs/b"])
    assert train.build_config(args).train.init_from == ("runs/a", "runs/b")
