"""The `jaxnormals predict` command: every format round trip, and clean failures."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import plyfile
import pytest

from jaxnormals import cli, inference, io, predict
from jaxnormals.config import load_preset
from jaxnormals.inference import random_model

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    model = random_model(load_preset(ROOT / "configs" / "tiny.py"), seed=0)
    return str(predict.export_model(model, tmp_path_factory.mktemp("m") / "tiny"))


@pytest.fixture(scope="module")
def cloud():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(600, 3))
    return (p / np.linalg.norm(p, axis=1, keepdims=True)).astype(np.float32)


def _write_input(path: Path, points: np.ndarray) -> None:
    ext = path.suffix
    if ext == ".ply" and "ascii" in path.stem:
        record = np.rec.fromarrays(points.T, names="x,y,z", formats="f4,f4,f4")
        plyfile.PlyData([plyfile.PlyElement.describe(record, "vertex")], text=True).write(
            str(path))
    elif ext == ".npy":
        np.save(path, points)
    elif ext == ".ply":
        io.write_cloud(path, points)  # binary little-endian
    else:
        np.savetxt(path, points, fmt="%.6f")


def _run(*argv):
    return cli.main(["predict", *map(str, argv), "--no-progress", "-q"])


@pytest.mark.parametrize("name", ["c_ascii.ply", "c_bin.ply", "c.xyz", "c.pts", "c.txt",
                                  "c.npy"])
def test_round_trip_of_every_format(tmp_path, model_dir, cloud, name):
    src = tmp_path / name
    _write_input(src, cloud)
    dst = tmp_path / ("out" + src.suffix)
    assert _run(src, "-o", dst, "--ckpt", model_dir) == 0
    back = io.read_cloud(dst)
    np.testing.assert_allclose(back.points, cloud, atol=2e-6)
    read = io.read_cloud(src).points  # as parsed (text rounds to 6 decimals)
    want = predict.predict_normals(predict.resolve_model(model_dir), read)
    np.testing.assert_allclose(back.normals, want, atol=2e-6)
    if src.suffix == ".npy":
        assert np.load(dst).shape == (600, 6)
    if src.suffix == ".ply":
        names = plyfile.PlyData.read(str(dst))["vertex"].data.dtype.names
        assert names == ("x", "y", "z", "nx", "ny", "nz")
    if src.suffix in io.TEXT_EXTENSIONS:
        assert len(dst.read_text().splitlines()[0].split()) == 6


def test_orientation_flags(tmp_path, model_dir, cloud):
    src = tmp_path / "c.npy"
    np.save(src, cloud)
    assert _run(src, "-o", tmp_path / "v.npy", "--ckpt", model_dir, "--viewpoint", "0,0,0") == 0
    n = np.load(tmp_path / "v.npy")[:, 3:]
    assert (np.sum(n * -cloud, axis=1) >= 0).all()
    assert _run(src, "-o", tmp_path / "m.npy", "--ckpt", model_dir, "--orient", "--k", "8") == 0
    raw = predict.predict_normals(predict.resolve_model(model_dir), cloud)
    from jaxnormals.orientation import orient_mst

    np.testing.assert_allclose(np.load(tmp_path / "m.npy")[:, 3:], orient_mst(cloud, raw, k=8),
                               atol=1e-6)


def _entries(folder: Path) -> set[str]:
    return {p.name for p in folder.iterdir()}


def _ply_without_xyz(path: Path) -> None:
    record = np.rec.fromarrays([np.ones(4, "f4")], names="a", formats="f4")
    plyfile.PlyData([plyfile.PlyElement.describe(record, "vertex")]).write(str(path))


@pytest.mark.parametrize("setup, args, match", [
    (lambda d: None, ["nope.xyz", "-o", "o.xyz"], r"nope.xyz: file not found"),
    (lambda d: (d / "c.obj").write_text("v 0 0 0\n"), ["c.obj", "-o", "o.xyz"],
     r"unsupported extension '\.obj'"),
    (lambda d: (d / "e.xyz").write_text(""), ["e.xyz", "-o", "o.xyz"], r"e.xyz: empty file"),
    (lambda d: (d / "n.xyz").write_text("0 0 0\n1 0 0\nnan 1 0\n0 1 1\n"),
     ["n.xyz", "-o", "o.xyz"], r"n.xyz:3: NaN or infinite"),
    (lambda d: (d / "d.xyz").write_text("1 2 3\n" * 20), ["d.xyz", "-o", "o.xyz"],
     r"zero extent"),
    (lambda d: (d / "two.xyz").write_text("0 0 0\n1 0 0\n"), ["two.xyz", "-o", "o.xyz"],
     r"at least 3 points"),
    (lambda d: _ply_without_xyz(d / "a.ply"), ["a.ply", "-o", "o.ply"], r"lacks x/y/z"),
    (lambda d: None, ["c.xyz", "-o", "missing/o.xyz"], r"folder missing does not exist"),
    (lambda d: (d / "sub").mkdir(), ["c.xyz", "-o", "sub"], r"unsupported output extension"),
    (lambda d: (d / "sub.xyz").mkdir(), ["c.xyz", "-o", "sub.xyz"], r"is a folder"),
    (lambda d: None, ["c.xyz", "-o", "o.off"], r"unsupported output extension"),
    (lambda d: None, ["c.xyz", "-o", "o.xyz", "--scales", "0.02"], r"trained with scales"),
    (lambda d: None, ["c.xyz", "-o", "o.xyz", "--ckpt", "no_run"], r"no_run does not exist"),
])
def test_errors_are_clean_and_write_nothing(tmp_path, model_dir, cloud, capsys, monkeypatch,
                                           setup, args, match):
    monkeypatch.chdir(tmp_path)
    np.savetxt("c.xyz", cloud)
    setup(tmp_path)
    before = _entries(tmp_path)
    if "--ckpt" not in args:
        args = [*args, "--ckpt", model_dir]
    assert _run(*args) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "Traceback" not in err
    assert pytest.importorskip("re").search(match, err), err
    assert _entries(tmp_path) == before  # no output, no temporary file


def test_no_shipped_weights_and_no_ckpt(tmp_path, cloud, capsys, monkeypatch):
    monkeypatch.setattr(inference.models, "default_model_path", lambda: tmp_path / "absent")
    np.savetxt(tmp_path / "c.xyz", cloud)
    assert _run(tmp_path / "c.xyz", "-o", tmp_path / "o.xyz") == 2
    assert "no shipped weights in this install" in capsys.readouterr().err


def test_interrupt_during_prediction_leaves_nothing(tmp_path, model_dir, cloud, monkeypatch):
    np.savetxt(tmp_path / "c.xyz", cloud)

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(predict, "predict_normals", interrupted)
    assert _run(tmp_path / "c.xyz", "-o", tmp_path / "o.xyz", "--ckpt", model_dir) == 130
    assert _entries(tmp_path) == {"c.xyz"}


def test_interrupt_during_writing_leaves_no_temporary_file(tmp_path, model_dir, cloud,
                                                          monkeypatch):
    np.savetxt(tmp_path / "c.xyz", cloud)
    real_replace = os.replace

    def interrupted(src, dst, *args, **kwargs):
        if str(dst).endswith("o.ply"):
            assert Path(src).exists()  # the temporary file was complete ...
            raise KeyboardInterrupt
        return real_replace(src, dst, *args, **kwargs)

    monkeypatch.setattr(os, "replace", interrupted)
    assert _run(tmp_path / "c.xyz", "-o", tmp_path / "o.ply", "--ckpt", model_dir) == 130
    assert _entries(tmp_path) == {"c.xyz"}  # ... and it was removed


def test_python_dash_m_entry_point(tmp_path, model_dir, cloud):
    np.savetxt(tmp_path / "c.txt", cloud)
    done = subprocess.run([sys.executable, "-m", "jaxnormals", "predict", str(tmp_path / "c.txt"),
                           "-o", str(tmp_path / "o.txt"), "--ckpt", model_dir, "--no-progress"],
                          capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert done.returncode == 0, done.stderr
    assert "600 points" in done.stdout and "points/s" in done.stdout
    assert io.read_cloud(tmp_path / "o.txt").normals.shape == (600, 3)
    bad = subprocess.run([sys.executable, "-m", "jaxnormals", "predict", str(tmp_path / "c.txt"),
                          "-o", str(tmp_path / "o.txt"), "--batch-size", "0"],
                         capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert bad.returncode == 2 and "positive integer" in bad.stderr


def test_export_writes_one_run_or_the_average_of_several(tmp_path, model_dir, cloud, capsys):
    from jaxnormals.inference import average_models, load_model

    other = predict.export_model(random_model(load_preset(ROOT / "configs" / "tiny.py"), seed=1),
                                 tmp_path / "other")
    assert cli.main(["export", model_dir, "-o", str(tmp_path / "copy")]) == 0
    assert cli.main(["export", model_dir, str(other), "-o", str(tmp_path / "soup")]) == 0
    assert "average of" in capsys.readouterr().out
    want = average_models([load_model(model_dir), load_model(other)])
    for name, model in (("copy", load_model(model_dir)), ("soup", want)):
        got = predict.predict_normals(predict.resolve_model(str(tmp_path / name)), cloud)
        np.testing.assert_array_equal(got, predict.predict_normals(model, cloud))


def test_export_errors_are_clear(tmp_path, model_dir, capsys):
    assert cli.main(["export", str(tmp_path / "nope"), "-o", str(tmp_path / "x")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert cli.main(["export", model_dir, "-o", model_dir]) == 2
    assert "one of the runs read" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
