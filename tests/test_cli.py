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


def _normals(model, points) -> np.ndarray:
    """The command's unoriented normals of a cloud with the default options:
    `inference.cloud_normals`."""
    return inference.cloud_normals(model, points).normals


def _run(*argv):
    return cli.main(["predict", *map(str, argv), "-q"])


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
    want = _normals(predict.resolve_model(model_dir), read)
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
    assert _run(src, "-o", tmp_path / "v.npy", "--ckpt", model_dir, "--orient", "0,0,0") == 0
    n = np.load(tmp_path / "v.npy")[:, 3:]
    assert (np.sum(n * -cloud, axis=1) >= 0).all()
    assert _run(src, "-o", tmp_path / "m.npy", "--ckpt", model_dir, "--orient", "consistent",
                "--set", "inference.orient_neighbours=8") == 0
    raw = _normals(predict.resolve_model(model_dir), cloud)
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
    (lambda d: (d / "notes").mkdir() or (d / "notes" / "README.txt").write_text("Station 3\n"),
     ["notes", "-o", "out"], r"notes: no point cloud file .*; README\.txt: not a point cloud "
     r"file \(text with no line of three numbers"),
    (lambda d: None, ["c.xyz", "-o", "o.xyz", "--columns", "x,y,q"], r"name no z column"),
    (lambda d: _ply_without_xyz(d / "a.ply"), ["a.ply", "-o", "o.ply", "--columns", "x,y,z"],
     r"--columns names the columns of text and \.npy files"),
    (lambda d: None, ["c.xyz", "-o", "o.xyz", "--set", "inference.nope=1"],
     r"unknown config field 'nope'"),
    (lambda d: None, ["c.xyz", "-o", "o.xyz", "--set", "model.scales=0.1"],
     r"expected inference\.FIELD=VALUE"),
    (lambda d: None, ["c.xyz", "-o", "o.xyz", "--set", "inference.share_angle=95"],
     r"share_angle must be in \[0, 90\)"),
    (lambda d: None, ["c.xyz", "-o", "o.xyz", "--orient", "sensor"],
     r"c\.xyz: --orient sensor: the file records no sensor position"),
    (lambda d: None, ["c.xyz", "-o", "o.xyz", "--neighbourhood", "knn:601"],
     r"knn:601: the cloud has only 600 points"),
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

    monkeypatch.setattr(predict, "cloud_normals", interrupted)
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
                           "-o", str(tmp_path / "o.txt"), "--ckpt", model_dir],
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
        got = _normals(predict.resolve_model(str(tmp_path / name)), cloud)
        np.testing.assert_array_equal(got, _normals(model, cloud))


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
    want = _normals(predict.resolve_model(model_dir), cloud.astype(np.float64))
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
    assert _run(tmp_path / "c.xyz", "-o", tmp_path / "o.xyz", "--ckpt", "default") == 0
    want = _normals(predict.resolve_model(model_dir), io.read_cloud(tmp_path / "c.xyz").points)
    np.testing.assert_allclose(io.read_cloud(tmp_path / "o.xyz").normals, want, atol=1e-6)


def test_lists_and_choices_are_parsed_once(capsys):
    from jaxnormals.options import Neighbourhood, Orient, Rule

    args = cli.build_parser().parse_args(["predict", "a.ply", "b.ply", "-o", "out", "--columns",
                                          "x, y,z", "--orient", "0,0,10", "--neighbourhood",
                                          "knn:40", "--distributed", "h:1,2,1"])
    assert args.columns == ("x", "y", "z") and args.orient.point == (0.0, 0.0, 10.0)
    assert args.orient.kind is Orient.TOWARDS and args.inputs == ["a.ply", "b.ply"]
    assert args.neighbourhood == Neighbourhood(Rule.KNN, 40)
    assert args.distributed == ("h:1", 2, 1)
    for bad in (["--neighbourhood", "knn:2"], ["--neighbourhood", "ball:3"],
                ["--orient", "up"], ["--orient", "1,2"], ["--distributed", "h:1,2,2"],
                ["--columns", "x,,y"]):
        with pytest.raises(SystemExit):
            cli.build_parser().parse_args(["predict", "a.ply", "-o", "o.ply", *bad])
        assert bad[0] in capsys.readouterr().err


@pytest.mark.parametrize("argv", [["--version"], ["predict", "--version"]])
def test_version(capsys, argv):
    from importlib import metadata

    with pytest.raises(SystemExit) as info:
        cli.main(argv)
    assert info.value.code == 0
    assert capsys.readouterr().out.strip() == f"jaxnormals {metadata.version('jaxnormals')}"


def test_many_files_and_a_folder_load_the_model_once(tmp_path, model_dir, cloud, monkeypatch,
                                                    capsys):
    (tmp_path / "folder").mkdir()
    np.savetxt(tmp_path / "folder" / "a.xyz", cloud)
    np.save(tmp_path / "folder" / "b.npy", cloud[::2])
    (tmp_path / "folder" / "notes.md").write_text("not a cloud")
    (tmp_path / "folder" / "README.txt").write_text("Scanned 2026-12-20, station 3.\n")
    _coloured_mesh_ply(tmp_path / "c.ply", cloud.astype(np.float64))
    from jaxnormals.inference import models

    loads = []
    real = models.load_model
    monkeypatch.setattr(models, "load_model", lambda *a, **k: loads.append(a) or real(*a, **k))
    code = cli.main(["predict", str(tmp_path / "c.ply"), str(tmp_path / "folder"), "-o",
                     str(tmp_path / "out"), "--ckpt", model_dir])
    assert code == 0 and len(loads) == 1
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["a.xyz", "b.npy", "c.ply"]
    out = capsys.readouterr().out
    assert f"skipped: {tmp_path / 'folder' / 'notes.md'}: not a point cloud file" in out
    assert (f"skipped: {tmp_path / 'folder' / 'README.txt'}: not a point cloud file (text "
            "with no line of three numbers") in out
    assert "3 written, 2 skipped, 0 failed" in out
    printed = [line for line in out.splitlines() if "points, model" in line]
    assert [line.split(":")[0] for line in printed] == [
        str(tmp_path / "out" / n) for n in ("c.ply", "a.xyz", "b.npy")]
    model = predict.resolve_model(model_dir)
    for name, pts in (("a.xyz", cloud), ("b.npy", cloud[::2])):
        np.testing.assert_allclose(io.read_cloud(tmp_path / "out" / name).normals,
                                   _normals(model, pts), atol=1e-6)


def test_every_path_is_checked_before_the_model_loads(tmp_path, cloud, monkeypatch, capsys):
    np.savetxt(tmp_path / "a.xyz", cloud)
    monkeypatch.setattr(predict, "resolve_model", lambda m: pytest.fail("model loaded"))
    code = cli.main(["predict", str(tmp_path / "a.xyz"), str(tmp_path / "gone.ply"), "-o",
                     str(tmp_path / "out"), "-q"])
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
    err = capsys.readouterr().err
    assert "pip install 'laspy[lazrs]' pye57" in err and "pip install -e '.[las]'" in err


# --- One surface: the options of the command are those of the library. ---------------------

# Options of the command that are about files or processes, and keywords of the library
# that are about arrays; every other choice has the same name in both.
FILE_ONLY = {"inputs", "output", "columns", "picture", "quiet", "distributed", "help",
             "version"}
LIBRARY_ONLY = {"points", "progress", "return_sources"}


def test_predict_help_fits_one_screen_with_at_most_12_options():
    parser = cli.build_parser()
    predict_parser = parser._subparsers._group_actions[0].choices["predict"]
    options = [a for a in predict_parser._actions
               if a.option_strings and not {"-h", "--version", "-o"} & set(a.option_strings)]
    assert len(options) <= 12, [a.option_strings for a in options]
    text = predict_parser.format_help()
    assert len(text.splitlines()) <= 50, text


def test_the_command_and_estimate_normals_take_the_same_choices():
    import inspect

    predict_parser = cli.build_parser()._subparsers._group_actions[0].choices["predict"]
    command = {a.dest for a in predict_parser._actions} - FILE_ONLY
    library = set(inspect.signature(predict.estimate_normals).parameters) - LIBRARY_ONLY
    assert command == library
    from jaxnormals.options import PredictOptions

    fields = {f for f in PredictOptions.__dataclass_fields__}
    assert fields == library - {"model"}


def test_a_folder_keeps_going_past_a_bad_file(tmp_path, model_dir, cloud, capsys):
    folder = tmp_path / "scans"
    folder.mkdir()
    np.savetxt(folder / "a.xyz", cloud)
    (folder / "b_bad.txt").write_text("0 0 0\n1 0 0\n1 one 0\n")  # a cloud, broken
    (folder / "b_notes.txt").write_text("these are notes, not numbers\n")
    np.savetxt(folder / "c.xyz", cloud[::2])
    (folder / "readme.md").write_text("hello")
    code = cli.main(["predict", str(folder), "-o", str(tmp_path / "out"), "--ckpt", model_dir,
                     "-q"])
    assert code == 2
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["a.xyz", "c.xyz"]
    err = capsys.readouterr().err
    assert f"error: {folder / 'b_bad.txt'}:3:" in err and "Traceback" not in err
    assert f"error: {folder / 'b_notes.txt'}" not in err
    assert "2 written, 2 skipped, 1 failed" in err
    model = predict.resolve_model(model_dir)
    np.testing.assert_allclose(io.read_cloud(tmp_path / "out" / "c.xyz").normals,
                               _normals(model, io.read_cloud(folder / "c.xyz").points),
                               atol=1e-6)


def test_the_summary_says_where_normals_came_from(tmp_path, cloud, capsys, tiny_knn):
    path = predict.export_model(tiny_knn, tmp_path / "knn")
    np.savetxt(tmp_path / "c.xyz", cloud)
    assert cli.main(["predict", str(tmp_path / "c.xyz"), "-o", str(tmp_path / "o.xyz"),
                     "--ckpt", str(path), "--neighbourhood", "knn:40",
                     "--set", "inference.share_angle=10"]) == 0
    line = next(line for line in capsys.readouterr().out.splitlines() if "normals from" in line)
    assert "normals from network" in line and "shared" in line and "40 nearest points" in line
    assert "the neighbourhood override does not reach shared" in line


def _wall_scans(path: Path, pye57) -> tuple[np.ndarray, np.ndarray]:
    """An E57 with two scans of the flat wall z = 0: the half x < 0 seen from above, the
    half x > 0 from below (the second pose also turned a quarter about z). Returns the
    stations (2, 3) and each point's station index, in the file's point order."""
    rng = np.random.default_rng(4)
    stations = np.array([[-0.5, 0.0, 3.0], [0.5, 0.0, -3.0]])
    turns = [np.array([1.0, 0.0, 0.0, 0.0]),
             np.array([np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)])]  # w x y z
    e57 = pye57.E57(str(path), mode="w")
    for side, (station, turn) in enumerate(zip(stations, turns, strict=True)):
        xy = rng.uniform([-1, -1], [0, 1], size=(700, 2)) + [side, 0]
        world = np.c_[xy, np.zeros(len(xy))]
        w, x, y, z = turn  # world = R local + t, so local = R^T (world - t)
        rot = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
        local = (world - station) @ rot
        e57.write_scan_raw({"cartesianX": local[:, 0], "cartesianY": local[:, 1],
                            "cartesianZ": local[:, 2]}, rotation=turn, translation=station)
    e57.close()
    return stations, np.repeat([0, 1], 700)


def test_orient_sensor_faces_each_point_to_its_own_station(tmp_path, model_dir):
    """Two stations on opposite sides of one wall: every normal faces the station of the scan
    its point came from (one shared viewpoint would get half of them wrong)."""
    pye57 = pytest.importorskip("pye57")
    stations, own = _wall_scans(tmp_path / "wall.e57", pye57)
    assert _run(tmp_path / "wall.e57", "-o", tmp_path / "wall.ply", "--ckpt", model_dir,
                "--orient", "sensor") == 0
    out = io.read_cloud(tmp_path / "wall.ply")
    towards_own = np.sum(out.normals * (stations[own] - out.points), axis=1)
    towards_other = np.sum(out.normals * (stations[1 - own] - out.points), axis=1)
    assert (towards_own > 0).all()
    # The wall is flat, so the normals are close to +-z and the two stations disagree.
    assert (towards_other < 0).mean() > 0.9
    np.testing.assert_array_equal(np.sign(out.normals[:, 2]).astype(int), np.where(own, -1, 1))


def test_orient_sensor_without_a_recorded_sensor_is_a_clear_error(tmp_path, model_dir, cloud,
                                                                  capsys):
    np.savetxt(tmp_path / "c.xyz", cloud)
    assert _run(tmp_path / "c.xyz", "-o", tmp_path / "o.xyz", "--ckpt", model_dir,
                "--orient", "sensor") == 2
    err = capsys.readouterr().err
    assert str(tmp_path / "c.xyz") in err and "records no sensor" in err
    assert "Traceback" not in err and not (tmp_path / "o.xyz").exists()


def test_nan_and_zero_input_normals_are_replaced(tmp_path, model_dir, cloud):
    """PCL and Open3D exports hold NaN or (0, 0, 0) normals: the command replaces them."""
    rows = np.c_[cloud, cloud]
    rows[:15, 3:] = np.nan
    rows[15:20, 3:] = 0.0
    header = "x y z normal_x normal_y normal_z"
    np.savetxt(tmp_path / "c.txt", rows, fmt="%.6f", header=header, comments="")
    assert _run(tmp_path / "c.txt", "-o", tmp_path / "o.txt", "--ckpt", model_dir) == 0
    out = io.read_cloud(tmp_path / "o.txt")
    np.testing.assert_allclose(np.linalg.norm(out.normals, axis=1), 1, atol=1e-5)
    model = predict.resolve_model(model_dir)
    np.testing.assert_allclose(out.normals, _normals(
        model, io.read_cloud(tmp_path / "c.txt", normals="replace").points), atol=1e-5)


def test_a_folder_with_a_note_a_corrupt_file_and_two_clouds(tmp_path, model_dir, cloud,
                                                            capsys):
    """Both good clouds are written (a .pcd among them), the note is skipped (`-q` leaves
    out the line that names it) and the corrupt file fails, named: the status is non-zero."""
    pypcd4 = pytest.importorskip("pypcd4")
    folder = tmp_path / "scans"
    folder.mkdir()
    np.savetxt(folder / "n10.xyz", cloud, fmt="%.6f")
    (folder / "notes.txt").write_text("scanned on Tuesday, tripod 2\n")
    (folder / "broken.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vert")
    pypcd4.PointCloud.from_xyz_points(cloud).save(str(folder / "bunny.pcd"))
    code = cli.main(["predict", str(folder), "-o", str(tmp_path / "out"), "--ckpt", model_dir,
                     "-q"])
    assert code != 0
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["bunny.pcd", "n10.xyz"]
    err = capsys.readouterr().err
    assert str(folder / "notes.txt") not in err and str(folder / "broken.ply") in err
    assert "2 written, 1 skipped, 1 failed" in err and "Traceback" not in err
    back = io.read_cloud(tmp_path / "out" / "bunny.pcd")
    np.testing.assert_allclose(back.points, cloud, atol=1e-6)
    assert back.normals is not None and back.normals.shape == cloud.shape


def test_picture_of_the_result(tmp_path, model_dir, cloud):
    np.savetxt(tmp_path / "c.xyz", cloud, fmt="%.6f")
    assert _run(tmp_path / "c.xyz", "-o", tmp_path / "o.xyz", "--ckpt", model_dir,
                "--picture") == 0
    png = tmp_path / "o.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


def test_an_organized_pcd_is_predicted_where_it_has_points(tmp_path, model_dir, cloud, capsys):
    """The holes of an organized PCD are left out of the prediction and come back with NaN
    normals; the other points get the normals of the same cloud without the holes."""
    pypcd4 = pytest.importorskip("pypcd4")
    xyz = cloud.copy()
    holes = np.zeros(len(xyz), bool)
    holes[::7] = True
    xyz[holes] = np.nan
    pc = pypcd4.PointCloud.from_xyz_points(xyz)
    pc.metadata = pc.metadata.derive(width=30, height=20)
    pc.save(str(tmp_path / "org.pcd"))
    assert cli.main(["predict", str(tmp_path / "org.pcd"), "-o", str(tmp_path / "out.pcd"),
                     "--ckpt", model_dir]) == 0
    assert f"{holes.sum()} points without coordinates kept, with NaN normals" in \
        capsys.readouterr().out
    record = io.read_cloud(tmp_path / "out.pcd").layout.record
    normals = np.stack([record[f"normal_{c}"] for c in "xyz"], axis=1)
    assert np.isnan(normals[holes]).all()
    model = predict.resolve_model(model_dir)
    np.testing.assert_allclose(normals[~holes], _normals(model, cloud[~holes]), atol=1e-6)
