"""User cloud formats: the output is the input plus normals, in the input's precision.

Round trips on generated files: PLY (properties, faces, comments, ASCII and binary, float64
at a 1e6 offset), text (colours, black points, headers, commas, the column rule, digits),
NPY, LAS/LAZ (laspy) and E57 (pye57), and the message when the optional extra is missing.
"""

from __future__ import annotations

import dataclasses
import sys

import numpy as np
import plyfile
import pytest

from jaxnormals import io
from jaxnormals.errors import InputError

N = 40


def _unit_rows(rng, n):
    v = rng.normal(size=(n, 3))
    return (v / np.linalg.norm(v, axis=1, keepdims=True)).astype(np.float32)


def _ply_with_everything(path, *, text: bool, offset: float = 0.0, n: int = N):
    """A PLY with float64 x y z, uchar colours, a float 'quality', faces and comments."""
    rng = np.random.default_rng(1)
    vertex = np.zeros(n, dtype=[("x", "f8"), ("y", "f8"), ("z", "f8"), ("red", "u1"),
                                ("green", "u1"), ("blue", "u1"), ("quality", "f4")])
    xyz = rng.normal(size=(n, 3)) + offset
    for i, c in enumerate("xyz"):
        vertex[c] = xyz[:, i]
    for c in ("red", "green", "blue"):
        vertex[c] = rng.integers(0, 256, n)
    vertex["quality"] = rng.random(n)
    faces = np.zeros(3, dtype=[("vertex_indices", "i4", (3,)), ("material", "u1")])
    faces["vertex_indices"] = [[0, 1, 2], [2, 3, 4], [4, 5, 0]]
    faces["material"] = [1, 2, 3]
    plyfile.PlyData([plyfile.PlyElement.describe(vertex, "vertex"),
                     plyfile.PlyElement.describe(faces, "face")], text=text,
                    comments=["scanned by a test"], obj_info=["units: m"]).write(str(path))
    return vertex, faces


# --- PLY ------------------------------------------------------------------------------------

@pytest.mark.parametrize("text", [False, True], ids=["binary", "ascii"])
def test_ply_keeps_every_property_element_and_comment(tmp_path, text):
    vertex, faces = _ply_with_everything(tmp_path / "in.ply", text=text)
    cloud = io.read_cloud(tmp_path / "in.ply")
    assert cloud.points.dtype == np.float64 and cloud.normals is None
    assert list(cloud.fields) == ["red", "green", "blue", "quality"]
    normals = _unit_rows(np.random.default_rng(2), N)
    io.save_cloud(tmp_path / "out.ply", io.with_normals(cloud, normals))
    out = plyfile.PlyData.read(str(tmp_path / "out.ply"))
    assert out.text == text and out.comments == ["scanned by a test"]
    assert out.obj_info == ["units: m"]
    assert [e.name for e in out.elements] == ["vertex", "face"]
    got = out["vertex"].data
    assert got.dtype.names == (*vertex.dtype.names, "nx", "ny", "nz")
    for name in vertex.dtype.names:
        assert got.dtype[name] == vertex.dtype[name]
        np.testing.assert_array_equal(got[name], vertex[name])
    np.testing.assert_array_equal(np.stack([got["nx"], got["ny"], got["nz"]], axis=1), normals)
    np.testing.assert_array_equal(np.stack(out["face"].data["vertex_indices"]),
                                  faces["vertex_indices"])
    np.testing.assert_array_equal(out["face"].data["material"], faces["material"])


def test_ply_normals_are_replaced_in_place(tmp_path):
    vertex = np.zeros(3, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("nx", "f8"),
                                ("ny", "f8"), ("nz", "f8"), ("s", "i2")])
    vertex["x"], vertex["nz"], vertex["s"] = [0, 1, 2], 1.0, [7, 8, 9]
    plyfile.PlyData([plyfile.PlyElement.describe(vertex, "vertex")]).write(str(tmp_path / "a.ply"))
    cloud = io.read_cloud(tmp_path / "a.ply")
    assert cloud.points.dtype == np.float32 and list(cloud.fields) == ["s"]
    io.save_cloud(tmp_path / "b.ply", io.with_normals(cloud, np.tile([1.0, 0, 0], (3, 1))))
    got = plyfile.PlyData.read(str(tmp_path / "b.ply"))["vertex"].data
    assert got.dtype.names == vertex.dtype.names and got.dtype["nx"] == np.dtype("<f8")
    np.testing.assert_array_equal(got["nx"], [1, 1, 1])
    np.testing.assert_array_equal(got["s"], [7, 8, 9])


def test_float64_ply_at_a_1e6_offset_comes_back_bit_identical(tmp_path):
    vertex, _ = _ply_with_everything(tmp_path / "geo.ply", text=False, offset=1e6)
    cloud = io.read_cloud(tmp_path / "geo.ply")
    np.testing.assert_array_equal(cloud.points[:, 0], vertex["x"])  # not rounded to float32
    for ext in (".ply", ".xyz", ".npy"):
        io.save_cloud(tmp_path / f"out{ext}", io.with_normals(cloud, _unit_rows(
            np.random.default_rng(0), N)))
        back = io.read_cloud(tmp_path / f"out{ext}")
        assert back.points.dtype == np.float64
        for i, c in enumerate("xyz"):
            assert back.points[:, i].tobytes() == vertex[c].tobytes(), (ext, c)


# --- text -----------------------------------------------------------------------------------

def test_xyzrgb_text_keeps_its_colours_even_at_a_black_point(tmp_path):
    text = "0 0 0 0 0 0\n1 0 0 255 128 7\n0 1 0 10 20 30\n0 0 1 1 0 0\n"
    (tmp_path / "rgb.xyz").write_text(text)
    cloud = io.read_cloud(tmp_path / "rgb.xyz")
    assert cloud.normals is None  # colours, not normals, although one row is (1, 0, 0)
    assert list(cloud.fields) == ["col4", "col5", "col6"]
    normals = np.tile(np.float32([0, 0, 1]), (4, 1))
    io.save_cloud(tmp_path / "out.xyz", io.with_normals(cloud, normals))
    lines = (tmp_path / "out.xyz").read_text().splitlines()
    assert lines == [row + " 0 0 1" for row in text.splitlines()]
    back = io.read_cloud(tmp_path / "out.xyz")  # nine columns, the last three unit: normals
    np.testing.assert_array_equal(back.fields["col5"], [0, 128, 20, 0])
    np.testing.assert_array_equal(back.normals, normals)


def test_six_unit_columns_are_normals_and_tolerance(tmp_path):
    (tmp_path / "n.xyz").write_text("0 0 0 0 0 1\n1 0 0 0.577 0.577 0.577\n")
    assert io.read_cloud(tmp_path / "n.xyz").normals is not None  # 3 decimals: |n| = 0.9994
    (tmp_path / "f.xyz").write_text("0 0 0 0 0 1\n1 0 0 0.5 0.5 0.5\n")
    got = io.read_cloud(tmp_path / "f.xyz")
    assert got.normals is None and list(got.fields) == ["col4", "col5", "col6"]


def test_header_comma_delimiter_and_cloudcompare_style(tmp_path):
    (tmp_path / "a.csv").write_text("# exported by a test\n//X,Y,Z,Intensity,Nx,Ny,Nz\n"
                                    "0.5,1,2,17,0,0,2\n3,4,5,18,0,3,0\n")
    cloud = io.read_cloud(tmp_path / "a.csv")
    np.testing.assert_array_equal(cloud.points, [[0.5, 1, 2], [3, 4, 5]])
    np.testing.assert_array_equal(cloud.fields["Intensity"], [17, 18])
    np.testing.assert_array_equal(cloud.normals, [[0, 0, 1], [0, 1, 0]])  # named: normalised
    io.save_cloud(tmp_path / "b.csv", io.with_normals(cloud, np.float32([[1, 0, 0], [0, 0, 1]])))
    assert (tmp_path / "b.csv").read_text() == ("# exported by a test\n"
                                                "//X,Y,Z,Intensity,Nx,Ny,Nz\n"
                                                "0.5,1,2,17,1,0,0\n3,4,5,18,0,0,1\n")
    (tmp_path / "s.txt").write_text("x;y;z\n1;2;3\n4;5;6\n")
    np.testing.assert_array_equal(io.read_cloud(tmp_path / "s.txt").points, [[1, 2, 3], [4, 5, 6]])


def test_explicit_columns_override_the_rule(tmp_path):
    (tmp_path / "a.txt").write_text("1 2 3 0 0 1\n4 5 6 0 1 0\n")
    named = io.read_cloud(tmp_path / "a.txt", columns=["r", "g", "b", "x", "y", "z"])
    np.testing.assert_array_equal(named.points, [[0, 0, 1], [0, 1, 0]])
    np.testing.assert_array_equal(named.fields["g"], [2, 5])
    assert named.normals is None
    with pytest.raises(InputError, match=r"a\.txt:1: columns names 4 columns but the data has 6"):
        io.read_cloud(tmp_path / "a.txt", columns=["x", "y", "z", "i"])
    with pytest.raises(InputError, match=r"name no z column"):
        io.read_cloud(tmp_path / "a.txt", columns=["x", "y", "a", "b", "c", "d"])
    (tmp_path / "h.txt").write_text("east north up\n1 2 3\n")
    with pytest.raises(InputError, match=r"h\.txt: header line 1 name no x, y, z column"):
        io.read_cloud(tmp_path / "h.txt")
    with pytest.raises(InputError, match=r"column names apply to"):
        io.read_cloud(tmp_path / "nothere.ply", columns=["x", "y", "z"])


def test_text_output_keeps_millimetre_digits(tmp_path):
    # 1000 points 0.1 mm apart: '%.6f' kept them, but '%.6f' of a 1e-7 m cloud had one
    # value; every value must come back with its bits, in float64 and in float32.
    pts = np.stack([np.arange(1000) * 1e-7, np.arange(1000) * 3e-8, np.full(1000, 1e6 + 1e-7)],
                   axis=1)
    for dtype in (np.float64, np.float32):
        io.write_cloud(tmp_path / "t.xyz", pts.astype(dtype))
        back = io.read_cloud(tmp_path / "t.xyz").points
        np.testing.assert_array_equal(back.astype(dtype), pts.astype(dtype))
        assert len(np.unique(back[:, 0])) == 1000


# --- NPY ------------------------------------------------------------------------------------

def test_npy_keeps_its_dtype_and_extra_columns(tmp_path):
    arr = np.array([[0, 0, 0, 5], [1, 0, 0, 6], [0, 1, 0, 7]], dtype=np.float64) + [1e6, 0, 0, 0]
    np.save(tmp_path / "a.npy", arr)
    cloud = io.read_cloud(tmp_path / "a.npy")
    assert cloud.points.dtype == np.float64 and list(cloud.fields) == ["col4"]
    io.save_cloud(tmp_path / "b.npy", io.with_normals(cloud, np.tile([0, 0, 1.0], (3, 1))))
    back = np.load(tmp_path / "b.npy")
    assert back.dtype == np.float64 and back.shape == (3, 7)
    np.testing.assert_array_equal(back[:, :4], arr)


@pytest.mark.parametrize("suffix", [".npy", ".xyz", ".ply"])
def test_read_clouds_are_c_ordered(tmp_path, suffix):
    # Column selection gives Fortran order, which costs a whole-cloud copy per gather.
    pts = np.random.default_rng(0).normal(size=(40, 3))
    io.write_cloud(tmp_path / f"c{suffix}", pts, np.tile([0, 0, 1.0], (40, 1)))
    cloud = io.read_cloud(tmp_path / f"c{suffix}")
    assert cloud.points.flags.c_contiguous and cloud.normals.flags.c_contiguous
    np.testing.assert_allclose(cloud.points, pts, rtol=1e-6)


def test_conversion_between_formats_keeps_fields(tmp_path):
    _ply_with_everything(tmp_path / "in.ply", text=False)
    cloud = io.with_normals(io.read_cloud(tmp_path / "in.ply"),
                            _unit_rows(np.random.default_rng(3), N))
    io.save_cloud(tmp_path / "out.txt", cloud)
    head = (tmp_path / "out.txt").read_text().splitlines()[0]
    assert head == "x y z red green blue quality nx ny nz"
    text = io.read_cloud(tmp_path / "out.txt")
    for name in ("red", "quality"):
        np.testing.assert_array_equal(text.fields[name].astype(cloud.fields[name].dtype),
                                      cloud.fields[name])
    io.save_cloud(tmp_path / "back.ply", text)  # text -> PLY: colours as uchar
    got = plyfile.PlyData.read(str(tmp_path / "back.ply"))["vertex"].data
    assert got.dtype["red"] == np.dtype("u1") and got.dtype["x"] == np.dtype("<f8")


# --- LAS / LAZ / E57 ------------------------------------------------------------------------

def _laz(path, n=N):
    laspy = pytest.importorskip("laspy")
    rng = np.random.default_rng(4)
    header = laspy.LasHeader(point_format=3, version="1.2")
    header.offsets, header.scales = [500_000.0, 4_000_000.0, 0.0], [0.001, 0.001, 0.001]
    las = laspy.LasData(header)
    las.x = 500_000 + rng.random(n) * 20
    las.y = 4_000_000 + rng.random(n) * 20
    las.z = rng.random(n)
    las.classification = rng.integers(0, 10, n)
    las.intensity = rng.integers(0, 60_000, n)
    las.red = rng.integers(0, 65_536, n)
    las.write(path)
    return laspy.read(path)


@pytest.mark.parametrize("ext", [".laz", ".las"])
def test_laz_comes_back_with_points_classification_intensity_and_normals(tmp_path, ext):
    laspy = pytest.importorskip("laspy")
    src = _laz(tmp_path / f"in{ext}")
    cloud = io.read_cloud(tmp_path / f"in{ext}")
    assert cloud.points.dtype == np.float64
    np.testing.assert_array_equal(cloud.points[:, 0], np.asarray(src.x))
    normals = _unit_rows(np.random.default_rng(5), N)
    io.save_cloud(tmp_path / f"out{ext}", io.with_normals(cloud, normals))
    out = laspy.read(tmp_path / f"out{ext}")
    assert out.header.point_format.id == 3 and out.header.point_count == N
    for dim in ("X", "Y", "Z", "classification", "intensity", "red", "gps_time"):
        np.testing.assert_array_equal(out[dim], src[dim])
    np.testing.assert_array_equal(out.header.offsets, src.header.offsets)
    assert list(out.point_format.extra_dimension_names) == ["NormalX", "NormalY", "NormalZ"]
    np.testing.assert_array_equal(np.stack([out.NormalX, out.NormalY, out.NormalZ], axis=1),
                                  normals)
    again = io.read_cloud(tmp_path / f"out{ext}")  # its normals are read back, and replaced
    np.testing.assert_allclose(again.normals, normals, atol=1e-7)
    io.save_cloud(tmp_path / f"twice{ext}", io.with_normals(again, -normals))
    twice = laspy.read(tmp_path / f"twice{ext}")
    assert list(twice.point_format.extra_dimension_names) == ["NormalX", "NormalY", "NormalZ"]
    np.testing.assert_array_equal(twice.NormalZ, -normals[:, 2])


def test_las_writes_changed_coordinates_and_fields(tmp_path):
    laspy = pytest.importorskip("laspy")
    src = _laz(tmp_path / "in.laz")
    cloud = io.read_cloud(tmp_path / "in.laz")
    moved = dataclasses.replace(cloud, points=cloud.points + [0.5, 0.0, 0.0], fields={
        **cloud.fields, "classification": np.full(N, 2, np.uint8)})
    io.save_cloud(tmp_path / "moved.laz", moved)
    out = laspy.read(tmp_path / "moved.laz")
    np.testing.assert_allclose(np.asarray(out.x), np.asarray(src.x) + 0.5, atol=1e-9)
    np.testing.assert_array_equal(out.Y, src.Y)
    np.testing.assert_array_equal(out.classification, 2)
    np.testing.assert_array_equal(out.intensity, src.intensity)


def test_las_output_needs_a_las_input(tmp_path):
    pytest.importorskip("laspy")
    io.write_cloud(tmp_path / "a.ply", np.eye(3))
    with pytest.raises(InputError, match=r"o\.las: LAS/LAZ output needs a LAS/LAZ input"):
        io.save_cloud(tmp_path / "o.las", io.read_cloud(tmp_path / "a.ply"))


def test_e57_scans_are_read_in_the_global_frame(tmp_path):
    pye57 = pytest.importorskip("pye57")
    rng = np.random.default_rng(6)
    scan = {"cartesianX": rng.random(N), "cartesianY": rng.random(N),
            "cartesianZ": rng.random(N), "intensity": rng.random(N).astype(np.float32),
            "colorRed": rng.integers(0, 256, N).astype(np.uint8),
            "colorGreen": rng.integers(0, 256, N).astype(np.uint8),
            "colorBlue": rng.integers(0, 256, N).astype(np.uint8)}
    e57 = pye57.E57(str(tmp_path / "s.e57"), mode="w")
    e57.write_scan_raw(scan)
    e57.write_scan_raw(scan, translation=np.array([10.0, 0.0, 0.0]))
    e57.close()
    cloud = io.read_cloud(tmp_path / "s.e57")
    assert cloud.points.shape == (2 * N, 3) and cloud.points.dtype == np.float64
    np.testing.assert_allclose(cloud.points[N:, 0] - cloud.points[:N, 0], 10.0, atol=1e-5)
    np.testing.assert_array_equal(cloud.fields["red"], np.tile(scan["colorRed"], 2))
    assert list(cloud.fields) == ["intensity", "red", "green", "blue"]
    (tmp_path / "bad.e57").write_bytes(b"not an e57 file" * 10)
    with pytest.raises(InputError, match=r"bad\.e57: malformed E57 file"):
        io.read_cloud(tmp_path / "bad.e57")
    with pytest.raises(InputError, match=r"writing \.e57 is not supported"):
        io.write_cloud(tmp_path / "o.e57", np.eye(3))


@pytest.mark.parametrize("ext, package", [(".laz", "laspy"), (".las", "laspy"),
                                          (".e57", "pye57")])
def test_missing_extra_names_the_pip_command(tmp_path, monkeypatch, ext, package):
    monkeypatch.setitem(sys.modules, package, None)  # `import package` now fails
    (tmp_path / f"a{ext}").write_bytes(b"\0" * 64)
    with pytest.raises(InputError, match=rf"a\{ext}: {ext} files need the optional package "
                                         rf"{package}: pip install 'laspy\[lazrs\]' pye57 "
                                         rf"\(from a checkout: pip install -e '\.\[las\]'\)"):
        io.read_cloud(tmp_path / f"a{ext}")


@pytest.mark.parametrize(("name", "text", "cloud"), [
    ("a.xyz", "0 0 0\n1 0 0\n", True),
    ("a.pts", "2\n0 0 0\n1 0 0\n", True),
    ("a.csv", "x;y;z\n0;0;0\n", True),
    ("a.txt", "//X,Y,Z,R,G,B\n", True),  # a header without rows: an empty cloud, an error
    ("a.txt", "# scanner output\n# 1 2 3\n0 0 x\n1,2,3\n", True),  # a bad row: an error
    ("a.txt", "Scanned 2026-12-20, 3 stations; 12 targets.\nNo GPS.\n", False),
    ("testset_all.txt", "armadillo100k\nfandisk100k\n", False),  # PCPNet's list files
    ("labels.txt", "1\n2\n3\n", False),
    ("uv.csv", "0.5,0.25\n1,2\n", False),
    ("empty.txt", "", False),
    ("notes.md", "1 2 3\n", False),
])
def test_not_a_cloud_reads_the_extension_and_a_text_files_rows(tmp_path, name, text, cloud):
    """A folder's text file is a cloud to read (and maybe reject) when a line holds three
    numbers or an x y z header; a note or a list of names is skipped like other files."""
    path = tmp_path / name
    path.write_text(text)
    why = io.not_a_cloud(path)
    assert (why is None) == cloud, why
    if not cloud:
        assert why.startswith("not a point cloud file")


def test_not_a_cloud_reads_only_the_head_of_a_large_text_file(tmp_path, monkeypatch):
    from jaxnormals.io import text as text_module

    monkeypatch.setattr(text_module, "SNIFF_BYTES", 64)
    path = tmp_path / "log.txt"
    path.write_text("a line of prose that is long\n" * 3 + "0 0 0\n")  # rows after the head
    assert io.not_a_cloud(path) is not None
    path.write_text("a line of prose\n0 0 0\n" + "1 1 1\n" * 100)
    assert io.not_a_cloud(path) is None
