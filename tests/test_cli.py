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
    (lambda d: (d / "f.xyz").write_text("0 0 0\n"), ["c.xyz", "-o", "f.xyz/o.xyz"],
     r"folder f\.xyz is not a folder"),
    (lambda d: None, ["c.xyz", "-o", "o.off"], r"unsupported output extension"),
    (lambda d: None, ["c.xyz", "-o", "o.e57"], r"writing \.e57 is not supported"),
    (lambda d: None, ["c.xyz", "c.xyz", "-o", "out"], r"c\.xyz and c\.xyz would both be"),
    (lambda d: (d / "empty").mkdir(), ["empty", "-o", "out"], r"empty: no point cloud file"),
    (lambda d: None, ["c.xyz", "-o", "o.xyz", "--columns", "x,y,q"], r"name no z column"),
    (lambda d: _ply_without_xyz(d / "a.ply"), ["a.ply", "-o", "o.ply", "--columns", "x,y,z"],
     r"--columns names the columns of text and \.npy files"),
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


# --- The cases of issue 18: each failed before (data changed, refused, or overwritten). ------

def _coloured_mesh_ply(path: Path, points: np.ndarray, *, text: bool = False) -> np.ndarray:
    n = len(points)
    vertex = np.zeros(n, dtype=[("x", "f8"), ("y", "f8"), ("z", "f8"), ("red", "u1"),
                                ("green", "u1"), ("blue", "u1"), ("intensity", "f4")])
    for i, c in enumerate("xyz"):
        vertex[c] = points[:, i]
    vertex["red"] = np.arange(n) % 256
    vertex["intensity"] = np.linspace(0, 1, n)
    faces = np.zeros(2, dtype=[("vertex_indices", "i4", (3,))])
    faces["vertex_indices"] = [[0, 1, 2], [1, 2, 3]]
    plyfile.PlyData([plyfile.PlyElement.describe(vertex, "vertex"),
                     plyfile.PlyElement.describe(faces, "face")], text=text,
                    comments=["from a scanner"]).write(str(path))
    return vertex


def test_ply_colours_extra_properties_and_faces_survive_predict(tmp_path, model_dir, cloud):
    vertex = _coloured_mesh_ply(tmp_path / "mesh.ply", cloud.astype(np.float64))
    assert _run(tmp_path / "mesh.ply", "-o", tmp_path / "out.ply", "--ckpt", model_dir) == 0
    out = plyfile.PlyData.read(str(tmp_path / "out.ply"))
    assert out.comments == ["from a scanner"] and [e.name for e in out.elements] == [
        "vertex", "face"]
    got = out["vertex"].data
    assert got.dtype.names == (*vertex.dtype.names, "nx", "ny", "nz")
    for name in vertex.dtype.names:
        np.testing.assert_array_equal(got[name], vertex[name])
    want = predict.predict_normals(predict.resolve_model(model_dir), cloud.astype(np.float64))
    np.testing.assert_allclose(np.stack([got["nx"], got["ny"], got["nz"]], axis=1), want,
                               atol=1e-6)
    assert len(out["face"].data) == 2


def test_xyzrgb_with_a_black_point_keeps_its_colours(tmp_path, model_dir, cloud):
    rgb = np.random.default_rng(0).integers(0, 256, (len(cloud), 3))
    rgb[0] = 0  # a black point: once rejected as a "zero-length normal"
    np.savetxt(tmp_path / "scan.xyz", np.hstack([cloud, rgb]), fmt="%.6f %.6f %.6f %d %d %d")
    assert _run(tmp_path / "scan.xyz", "-o", tmp_path / "out.xyz", "--ckpt", model_dir) == 0
    rows = np.loadtxt(tmp_path / "out.xyz")
    assert rows.shape == (len(cloud), 9)
    np.testing.assert_array_equal(rows[:, 3:6], rgb)
    np.testing.assert_allclose(np.linalg.norm(rows[:, 6:], axis=1), 1, atol=1e-6)


def test_1e6_offset_changes_neither_coordinates_nor_normals(tmp_path, model_dir, cloud):
    base = cloud.astype(np.float64) * 10  # a 20 m sphere
    _coloured_mesh_ply(tmp_path / "local.ply", base)
    vertex = _coloured_mesh_ply(tmp_path / "geo.ply", base + [1e6, 2e6, 100.0])
    for name in ("local", "geo"):
        assert _run(tmp_path / f"{name}.ply", "-o", tmp_path / f"{name}_n.ply",
                    "--ckpt", model_dir) == 0
    geo = plyfile.PlyData.read(str(tmp_path / "geo_n.ply"))["vertex"].data
    for c in "xyz":
        assert geo[c].dtype == np.dtype("<f8") and geo[c].tobytes() == vertex[c].tobytes()
    local = plyfile.PlyData.read(str(tmp_path / "local_n.ply"))["vertex"].data
    for c in ("nx", "ny", "nz"):  # float32 patches relative to each centre: same normals
        np.testing.assert_allclose(geo[c], local[c], atol=1e-5)


def test_text_output_keeps_every_digit(tmp_path, model_dir, cloud):
    pts = cloud.astype(np.float64) * 1e-4 + 0.5  # a 0.2 mm cloud: '%.6f' kept ~200 values
    np.savetxt(tmp_path / "mm.txt", pts, fmt="%.17g")
    assert _run(tmp_path / "mm.txt", "-o", tmp_path / "out.txt", "--ckpt", model_dir) == 0
    back = np.loadtxt(tmp_path / "out.txt")
    np.testing.assert_array_equal(back[:, :3], pts)


@pytest.mark.parametrize("spelling", ["same", "dotted", "link"])
def test_output_equal_to_the_input_is_refused(tmp_path, model_dir, cloud, capsys, spelling):
    (tmp_path / "sub").mkdir()
    src = tmp_path / "sub" / "c.xyz"
    np.savetxt(src, cloud)
    before = src.read_bytes()
    dst = {"same": src, "dotted": tmp_path / "sub" / ".." / "sub" / "c.xyz",
           "link": tmp_path / "link.xyz"}[spelling]
    if spelling == "link":
        os.symlink(src, dst)
    assert _run(src, "-o", dst, "--ckpt", model_dir) == 2
    assert "the output is the input file" in capsys.readouterr().err
    assert src.read_bytes() == before
    assert _run(src, "-o", tmp_path / "sub", "--ckpt", model_dir) == 2  # its own folder
    assert src.read_bytes() == before


def test_output_folder_takes_the_input_name(tmp_path, model_dir, cloud):
    np.savetxt(tmp_path / "c.xyz", cloud)
    (tmp_path / "out").mkdir()
    assert _run(tmp_path / "c.xyz", "-o", tmp_path / "out", "--ckpt", model_dir) == 0
    assert io.read_cloud(tmp_path / "out" / "c.xyz").normals.shape == (len(cloud), 3)
    assert _run(tmp_path / "c.xyz", "-o", f"{tmp_path / 'new'}/", "--ckpt", model_dir) == 0
    assert (tmp_path / "new" / "c.xyz").is_file()


def test_comma_separated_text_with_a_header(tmp_path, model_dir, cloud):
    lines = ["X,Y,Z,Intensity"] + [f"{x!r},{y!r},{z!r},{i}" for i, (x, y, z) in
                                   enumerate(cloud.astype(np.float64).tolist())]
    (tmp_path / "scan.csv").write_text("\n".join(lines) + "\n")
    assert _run(tmp_path / "scan.csv", "-o", tmp_path / "out.csv", "--ckpt", model_dir) == 0
    out = (tmp_path / "out.csv").read_text().splitlines()
    assert out[0] == "X,Y,Z,Intensity,nx,ny,nz"
    assert [row.split(",")[:4] for row in out[1:]] == [row.split(",") for row in lines[1:]]


def test_explicit_columns(tmp_path, model_dir, cloud):
    rgb = np.full((len(cloud), 3), 0.5)
    np.savetxt(tmp_path / "c.txt", np.hstack([rgb, cloud]))
    assert _run(tmp_path / "c.txt", "-o", tmp_path / "o.txt", "--ckpt", model_dir,
                "--columns", "r,g,b,x,y,z") == 0
    back = io.read_cloud(tmp_path / "o.txt", columns=["r", "g", "b", "x", "y", "z", "nx", "ny",
                                                       "nz"])
    np.testing.assert_allclose(back.points, cloud, atol=1e-6)
    np.testing.assert_array_equal(back.fields["g"], 0.5)


def test_ckpt_default_names_the_shipped_weights(tmp_path, model_dir, cloud, monkeypatch):
    from jaxnormals.inference import models

    monkeypatch.setattr(models, "default_model_path", lambda: Path(model_dir))
    np.savetxt(tmp_path / "c.xyz", cloud)
    assert _run(tmp_path / "c.xyz", "-o", tmp_path / "o.xyz", "--ckpt", "default",
                "--scales", "0.05") == 0
    want = predict.predict_normals(predict.resolve_model(model_dir),
                                   io.read_cloud(tmp_path / "c.xyz").points)
    np.testing.assert_allclose(io.read_cloud(tmp_path / "o.xyz").normals, want, atol=1e-6)


def test_lists_are_comma_separated(capsys):
    args = cli.build_parser().parse_args(["predict", "a.ply", "b.ply", "-o", "out", "--scales",
                                          "0.03, 0.04", "--viewpoint", "0,0,10"])
    assert args.scales == (0.03, 0.04) and args.viewpoint == (0.0, 0.0, 10.0)
    assert args.inputs == ["a.ply", "b.ply"]
    for bad in ("0.03,,0.04", "0.03,-1", "x"):
        with pytest.raises(SystemExit):
            cli.build_parser().parse_args(["predict", "a.ply", "-o", "o.ply", "--scales", bad])
    assert "--scales" in capsys.readouterr().err


def test_version(capsys):
    from importlib import metadata

    with pytest.raises(SystemExit) as info:
        cli.main(["--version"])
    assert info.value.code == 0
    assert capsys.readouterr().out.strip() == f"jaxnormals {metadata.version('jaxnormals')}"


def test_many_files_and_a_folder_load_the_model_once(tmp_path, model_dir, cloud, monkeypatch,
                                                    capsys):
    (tmp_path / "folder").mkdir()
    np.savetxt(tmp_path / "folder" / "a.xyz", cloud)
    np.save(tmp_path / "folder" / "b.npy", cloud[::2])
    (tmp_path / "folder" / "notes.md").write_text("not a cloud")
    _coloured_mesh_ply(tmp_path / "c.ply", cloud.astype(np.float64))
    from jaxnormals.inference import models

    loads = []
    real = models.load_model
    monkeypatch.setattr(models, "load_model", lambda *a, **k: loads.append(a) or real(*a, **k))
    code = cli.main(["predict", str(tmp_path / "c.ply"), str(tmp_path / "folder"), "-o",
                     str(tmp_path / "out"), "--ckpt", model_dir, "--no-progress"])
    assert code == 0 and len(loads) == 1
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["a.xyz", "b.npy", "c.ply"]
    printed = [line for line in capsys.readouterr().out.splitlines() if "points, model" in line]
    assert [line.split(":")[0] for line in printed] == [
        str(tmp_path / "out" / n) for n in ("c.ply", "a.xyz", "b.npy")]
    model = predict.resolve_model(model_dir)
    for name, pts in (("a.xyz", cloud), ("b.npy", cloud[::2])):
        np.testing.assert_allclose(io.read_cloud(tmp_path / "out" / name).normals,
                                   predict.predict_normals(model, pts), atol=1e-6)


def test_every_path_is_checked_before_the_model_loads(tmp_path, cloud, monkeypatch, capsys):
    np.savetxt(tmp_path / "a.xyz", cloud)
    monkeypatch.setattr(predict, "resolve_model", lambda m: pytest.fail("model loaded"))
    code = cli.main(["predict", str(tmp_path / "a.xyz"), str(tmp_path / "gone.ply"), "-o",
                     str(tmp_path / "out"), "--no-progress"])
    assert code == 2 and "gone.ply: file not found" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_laz_through_predict(tmp_path, model_dir, cloud):
    laspy = pytest.importorskip("laspy")
    header = laspy.LasHeader(point_format=1, version="1.4")
    header.offsets, header.scales = [650_000.0, 5_000_000.0, 0.0], [1e-4] * 3
    las = laspy.LasData(header)
    pts = cloud.astype(np.float64) * 5 + [650_000.0, 5_000_000.0, 50.0]
    las.x, las.y, las.z = pts.T
    las.classification = np.arange(len(cloud)) % 7
    las.intensity = np.arange(len(cloud)) * 3
    las.write(tmp_path / "tile.laz")
    assert _run(tmp_path / "tile.laz", "-o", tmp_path / "out", "--ckpt", model_dir) == 0
    out = laspy.read(tmp_path / "out" / "tile.laz")
    for dim in ("X", "Y", "Z", "classification", "intensity"):
        np.testing.assert_array_equal(out[dim], las[dim])
    normals = np.stack([out.NormalX, out.NormalY, out.NormalZ], axis=1)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1, atol=1e-6)


def test_missing_las_extra_is_reported_before_the_model_loads(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "laspy", None)
    (tmp_path / "a.laz").write_bytes(b"LASF")
    monkeypatch.setattr(predict, "resolve_model", lambda m: pytest.fail("model loaded"))
    assert _run(tmp_path / "a.laz", "-o", tmp_path / "a.ply") == 2
    assert "pip install 'jaxnormals[las]'" in capsys.readouterr().err
