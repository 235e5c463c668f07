"""Real scanners' files (issue 30): every field kept, bit for bit, and every character of text.

Each file is generated here the way the scanner software or library writes it: LAS/LAZ
with multi-element extra bytes and a hand-made header (laspy), PCD in its three encodings
(pypcd4, and PCL's ASCII style by hand), PDAL-style structured ``.npy``, PLY headers with
trailing spaces, text exports with a stray first line and quoted CSV headers, normals that
PCL and Open3D leave NaN or zero, and an E57 with two stations (pye57).
"""

from __future__ import annotations

import struct

import numpy as np
import plyfile
import pytest

from jaxnormals import io
from jaxnormals.errors import InputError

N = 30


def _unit_rows(n: int, seed: int = 3) -> np.ndarray:
    v = np.random.default_rng(seed).normal(size=(n, 3))
    return (v / np.linalg.norm(v, axis=1, keepdims=True)).astype(np.float32)


# --- the rename (issue 29) ----------------------------------------------------------------

def test_pcpnet_shape_type_is_named_apart_from_cloud():
    assert io.PCPNetShape.__name__ == "PCPNetShape"
    assert not hasattr(io, "PointCloud")


# --- LAS / LAZ ------------------------------------------------------------------------------

def _las_with_extra_bytes(path, laspy):
    """A LAS 1.4 point format 3 file like laspy's extrabytes.las: (3,) u2 colours, (7,) u1
    undocumented bytes, a scaled (3,) i4 vector and a scalar f8."""
    header = laspy.LasHeader(point_format=3, version="1.4")
    header.offsets = [636000.0, 849000.0, 400.0]
    header.scales = [0.01, 0.01, 0.01]
    header.add_extra_dims([
        laspy.ExtraBytesParams("Colors", "3u2", description="rgb"),
        laspy.ExtraBytesParams("Reserved", "7u1"),
        laspy.ExtraBytesParams("Vector", "3i4", scales=np.full(3, 0.001),
                               offsets=np.full(3, 10.0)),
        laspy.ExtraBytesParams("Time", "f8"),
    ])
    las = laspy.LasData(header)
    rng = np.random.default_rng(0)
    las.x = 636000 + rng.integers(0, 10_000, N) * 0.01
    las.y = 849000 + rng.integers(0, 10_000, N) * 0.01
    las.z = 400 + rng.integers(0, 1000, N) * 0.01
    las.intensity = rng.integers(0, 65535, N)
    las["Colors"] = rng.integers(0, 65535, (N, 3))
    las["Reserved"] = rng.integers(0, 255, (N, 7))
    las["Vector"] = rng.integers(-5000, 5000, (N, 3)) * 0.001 + 10.0
    las["Time"] = rng.random(N) * 1e5
    las.write(str(path))
    return laspy.read(str(path))


@pytest.mark.parametrize("ext", [".las", ".laz"])
def test_las_multi_element_extra_bytes_round_trip_bit_identical(tmp_path, ext):
    laspy = pytest.importorskip("laspy")
    src = _las_with_extra_bytes(tmp_path / f"in{ext}", laspy)
    cloud = io.read_cloud(tmp_path / f"in{ext}")
    assert cloud.fields["Colors"].shape == (N, 3) and cloud.fields["Reserved"].shape == (N, 7)
    normals = _unit_rows(N)
    io.save_cloud(tmp_path / f"out{ext}", io.with_normals(cloud, normals))
    out = laspy.read(str(tmp_path / f"out{ext}"))
    for name in src.points.array.dtype.names:  # the stored integers, every dimension
        assert out.points.array[name].tobytes() == src.points.array[name].tobytes(), name
    np.testing.assert_array_equal(np.stack([out.NormalX, out.NormalY, out.NormalZ], 1), normals)
    # To PLY: one scalar property per element, the values bit for bit.
    io.save_cloud(tmp_path / "out.ply", io.with_normals(cloud, normals))
    vertex = plyfile.PlyData.read(str(tmp_path / "out.ply"))["vertex"]
    for name in ("Colors", "Reserved", "Vector"):
        values = np.asarray(src[name])
        for i in range(values.shape[1]):
            column = vertex[f"{name}[{i}]"]
            assert column.dtype.kind == values.dtype.kind
            assert column.astype(values.dtype).tobytes() == values[:, i].tobytes()
    back = io.read_cloud(tmp_path / "out.ply")
    np.testing.assert_array_equal(back.points, cloud.points)


def _patch_header(path, *, mins_maxs, day_year):
    """Writes bounds and a creation day/year into a LAS header, as another program would."""
    raw = bytearray(path.read_bytes())
    (xmax, xmin), (ymax, ymin), (zmax, zmin) = mins_maxs
    struct.pack_into("<6d", raw, 179, xmax, xmin, ymax, ymin, zmax, zmin)
    struct.pack_into("<2H", raw, 90, *day_year)
    path.write_bytes(bytes(raw))


@pytest.mark.parametrize("ext, date", [(".las", (0, 0)), (".laz", (0, 0)), (".las", (53, 2018))],
                         ids=["las-no-date", "laz-no-date", "las-dated"])
def test_las_header_fields_are_written_as_read(tmp_path, ext, date):
    laspy = pytest.importorskip("laspy")
    header = laspy.LasHeader(point_format=1, version="1.2")
    header.offsets = [321000.5, 4600000.25, -12.0]
    header.scales = [0.001, 0.0025, 0.01]
    header.system_identifier = "FooScanner S1"
    header.generating_software = "FooScan 2.3.1"
    header.uuid = __import__("uuid").UUID("12345678-1234-5678-9abc-def012345678")
    header.file_source_id = 77
    header.vlrs.append(laspy.VLR(user_id="FooCorp", record_id=4242, description="calib",
                                 record_data=b"\x01\x02calibration\x00"))
    las = laspy.LasData(header)
    rng = np.random.default_rng(1)
    las.x = 321000.5 + rng.random(N) * 10
    las.y = 4600000.25 + rng.random(N) * 10
    las.z = 67.86 + rng.random(N)
    src = tmp_path / f"in{ext}"
    las.write(str(src))
    # Bounds as a scanner wrote them: a float32 z min (67.8600006), a margin on the others.
    _patch_header(src, mins_maxs=((las.x.max() + 1, las.x.min() - 1),
                                  (las.y.max() + 1, las.y.min() - 1),
                                  (float(las.z.max()), float(np.float32(67.86)))),
                  day_year=date)
    before = src.read_bytes()[:227]
    cloud = io.read_cloud(src)
    io.save_cloud(tmp_path / f"out{ext}", io.with_normals(cloud, _unit_rows(N)))
    after = (tmp_path / f"out{ext}").read_bytes()[:227]
    for start, stop, what in [(4, 24, "source id, encoding, GUID"),
                              (26, 58, "system identifier"), (58, 90, "software"),
                              (90, 94, "creation date"), (107, 131, "point counts"),
                              (131, 179, "scales, offsets"), (179, 227, "bounds")]:
        assert after[start:stop] == before[start:stop], what
    read = laspy.read(str(src))
    out = laspy.read(str(tmp_path / f"out{ext}"))
    assert out.header.creation_date == read.header.creation_date
    assert (out.header.creation_date is None) == (date == (0, 0))
    assert out.header.mins[2] == np.float64(np.float32(67.86))
    mine = [v for v in out.header.vlrs if v.user_id == "FooCorp"]
    assert len(mine) == 1 and mine[0].record_id == 4242
    assert mine[0].record_data == b"\x01\x02calibration\x00"


def test_las_bounds_follow_changed_coordinates(tmp_path):
    laspy = pytest.importorskip("laspy")
    header = laspy.LasHeader(point_format=0, version="1.2")
    las = laspy.LasData(header)
    las.x, las.y, las.z = np.arange(5.0), np.arange(5.0), np.arange(5.0)
    las.write(str(tmp_path / "in.las"))
    cloud = io.read_cloud(tmp_path / "in.las")
    moved = np.asarray(cloud.points) + 100.0
    import dataclasses
    io.save_cloud(tmp_path / "out.las", dataclasses.replace(cloud, points=moved))
    assert laspy.read(str(tmp_path / "out.las")).header.mins[0] == 100.0


# --- text -----------------------------------------------------------------------------------

def test_text_output_keeps_every_character_and_a_stray_first_line(tmp_path):
    src = ("Exported by FooScanner 4.2 (units: m)\r\n"
           "636083.30\t849100.10\t401.000\t17 # first\r\n"
           "636083.35 849100.20  401.250 18\r\n"
           "\r\n"
           "636084.00\t849100.00\t401.500\t19\r\n")
    (tmp_path / "scan.txt").write_bytes(src.encode())
    cloud = io.read_cloud(tmp_path / "scan.txt", columns=["x", "y", "z", "intensity"])
    normals = np.float32([[0, 0, 1], [0.6, 0.8, 0], [1, 0, 0]])
    io.save_cloud(tmp_path / "out.txt", io.with_normals(cloud, normals))
    assert (tmp_path / "out.txt").read_bytes().decode() == (
        "Exported by FooScanner 4.2 (units: m)\r\n"
        "636083.30\t849100.10\t401.000\t17\t0\t0\t1 # first\r\n"
        "636083.35 849100.20  401.250 18 0.600000024 0.800000012 0\r\n"
        "\r\n"
        "636084.00\t849100.00\t401.500\t19\t1\t0\t0\r\n")


def test_quoted_csv_header_gets_quoted_normal_names(tmp_path):
    (tmp_path / "a.csv").write_text('"X","Y","Z","Intensity"\n1.50,2.0,3,4\n5.25,6.0,7,8\n')
    cloud = io.read_cloud(tmp_path / "a.csv")
    io.save_cloud(tmp_path / "b.csv", io.with_normals(cloud, np.float32([[0, 0, 1], [0, 1, 0]])))
    assert (tmp_path / "b.csv").read_text() == ('"X","Y","Z","Intensity","nx","ny","nz"\n'
                                                "1.50,2.0,3,4,0,0,1\n5.25,6.0,7,8,0,1,0\n")


def test_text_normals_replaced_in_place_keep_the_rest_of_the_line(tmp_path):
    (tmp_path / "pcl.txt").write_text("x y z normal_x normal_y normal_z curvature\n"
                                      "1.0  2.0 3.0 nan nan nan 0.5 # edge\n"
                                      "4.0  5.0 6.0 0 0 0 0.25\n")
    cloud = io.read_cloud(tmp_path / "pcl.txt", normals="replace")
    assert cloud.normals is None
    io.save_cloud(tmp_path / "o.txt", io.with_normals(cloud, np.float32([[0, 0, 1], [1, 0, 0]])))
    assert (tmp_path / "o.txt").read_text() == ("x y z normal_x normal_y normal_z curvature\n"
                                                "1.0  2.0 3.0 0 0 1 0.5 # edge\n"
                                                "4.0  5.0 6.0 1 0 0 0.25\n")


def test_csv_with_empty_normal_cells(tmp_path):
    (tmp_path / "o3d.csv").write_text("x,y,z,nx,ny,nz\n1,2,3,,,\n4,5,6,0,0,1\n")
    with pytest.raises(InputError, match=r"o3d\.csv:2: NaN or infinite normal: column 'nx' "
                                         r"is nan at row 0"):
        io.read_cloud(tmp_path / "o3d.csv")
    cloud = io.read_cloud(tmp_path / "o3d.csv", normals="replace")
    io.save_cloud(tmp_path / "out.csv", io.with_normals(cloud, np.float32([[1, 0, 0]] * 2)))
    assert (tmp_path / "out.csv").read_text() == "x,y,z,nx,ny,nz\n1,2,3,1,0,0\n4,5,6,1,0,0\n"
    (tmp_path / "closing.csv").write_text("1,2,3,\n4,5,6,\n")  # a closing delimiter
    assert list(io.read_cloud(tmp_path / "closing.csv").fields) == []


# --- input normals that will be replaced ------------------------------------------------------

def _ply_with_normals(path, normals):
    vertex = np.zeros(len(normals), dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"),
                                           ("nx", "f4"), ("ny", "f4"), ("nz", "f4")])
    vertex["x"] = np.arange(len(normals))
    for i, c in enumerate(("nx", "ny", "nz")):
        vertex[c] = normals[:, i]
    plyfile.PlyData([plyfile.PlyElement.describe(vertex, "vertex")]).write(str(path))


def test_nan_and_zero_input_normals_are_replaced_or_named(tmp_path):
    normals = np.float32([[0, 0, 1], [np.nan, 0, 1], [0, 0, 0], [0, 1, 0]])
    _ply_with_normals(tmp_path / "in.ply", normals)
    with pytest.raises(InputError, match=r"in\.ply: NaN or infinite normal: column 'nx' is "
                                         r"nan at row 1 \(0-based\)"):
        io.read_cloud(tmp_path / "in.ply")
    _ply_with_normals(tmp_path / "zero.ply", normals[[0, 2]])
    with pytest.raises(InputError, match=r"zero-length normal \(nx, ny, nz\) at row 1"):
        io.read_cloud(tmp_path / "zero.ply")
    cloud = io.read_cloud(tmp_path / "in.ply", normals="replace")
    assert cloud.normals is None
    new = _unit_rows(4)
    io.save_cloud(tmp_path / "out.ply", io.with_normals(cloud, new))
    vertex = plyfile.PlyData.read(str(tmp_path / "out.ply"))["vertex"]
    assert [p.name for p in vertex.properties] == ["x", "y", "z", "nx", "ny", "nz"]
    np.testing.assert_array_equal(np.stack([vertex["nx"], vertex["ny"], vertex["nz"]], 1), new)
    with pytest.raises(InputError, match="normals='guess': expected one of keep, replace"):
        io.read_cloud(tmp_path / "in.ply", normals="guess")


# --- PCD --------------------------------------------------------------------------------------

def _packed_rgb(n: int) -> np.ndarray:
    """PCL's packed colour: 0xAARRGGBB bits in a float32; alpha 255 makes every value a NaN
    bit pattern, which must come back bit for bit."""
    rng = np.random.default_rng(5)
    bits = (np.uint32(255) << 24) | rng.integers(0, 2**24, n, dtype=np.uint32)
    bits[0] = 0x00102030  # a denormal
    return bits.view(np.float32)


def _pcd_cloud(pypcd4, n: int = N):
    rng = np.random.default_rng(4)
    xyz = (rng.integers(0, 4, (n, 3)) * 0.25).astype(np.float32)  # LZF shrinks a grid
    rgb = _packed_rgb(n)
    intensity = rng.integers(0, 4000, n).astype(np.uint16)
    arrays = [xyz[:, 0], xyz[:, 1], xyz[:, 2], rgb, intensity]
    pc = pypcd4.PointCloud.from_points(arrays, ("x", "y", "z", "rgb", "intensity"),
                                       (np.float32, np.float32, np.float32, np.float32,
                                        np.uint16))
    pc.metadata = pc.metadata.derive(viewpoint=(1.5, -2.0, 3.25, 1.0, 0.0, 0.0, 0.0))
    return pc, xyz, rgb, intensity


def _pcl_ascii(path, xyz, rgb, intensity):
    """An ASCII PCD as PCL writes it: the packed rgb as the integer of its bits."""
    head = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
            "FIELDS x y z rgb intensity\nSIZE 4 4 4 4 2\nTYPE F F F F U\nCOUNT 1 1 1 1 1\n"
            f"WIDTH {len(xyz)}\nHEIGHT 1\nVIEWPOINT 1.5 -2 3.25 1 0 0 0\nPOINTS {len(xyz)}\n"
            "DATA ascii\n")
    rows = "".join(f"{a!r} {b!r} {c!r} {int(v)} {int(i)}\n" for (a, b, c), v, i in
                   zip(xyz.tolist(), rgb.view(np.uint32), intensity, strict=True))
    path.write_text(head + rows)


@pytest.mark.parametrize("encoding", ["ascii", "binary", "binary_compressed"])
def test_pcd_round_trip_keeps_every_field_and_packed_rgb(tmp_path, encoding):
    pypcd4 = pytest.importorskip("pypcd4")
    pc, xyz, rgb, intensity = _pcd_cloud(pypcd4)
    src = tmp_path / "scan.pcd"
    if encoding == "ascii":
        _pcl_ascii(src, xyz, rgb, intensity)
    else:
        pc.save(str(src), encoding=pypcd4.Encoding(encoding))
    assert f"DATA {encoding}\n".encode() in src.read_bytes()
    cloud = io.read_cloud(src)
    assert cloud.points.dtype == np.float32 and cloud.normals is None
    np.testing.assert_array_equal(cloud.points, xyz)
    assert cloud.fields["rgb"].view(np.uint32).tolist() == rgb.view(np.uint32).tolist()
    np.testing.assert_array_equal(cloud.sensors, [[1.5, -2.0, 3.25]])
    assert cloud.sensor_index is None
    normals = _unit_rows(N)
    io.save_cloud(tmp_path / "out.pcd", io.with_normals(cloud, normals))
    text = (tmp_path / "out.pcd").read_bytes()
    viewpoint = [line for line in src.read_bytes().split(b"\n") if line.startswith(b"VIEW")]
    assert f"DATA {encoding}\n".encode() in text and viewpoint[0] + b"\n" in text
    out = pypcd4.PointCloud.from_path(str(tmp_path / "out.pcd")) if encoding != "ascii" \
        else None
    back = io.read_cloud(tmp_path / "out.pcd")
    assert list(back.fields) == ["rgb", "intensity"]
    assert back.fields["rgb"].view(np.uint32).tolist() == rgb.view(np.uint32).tolist()
    np.testing.assert_array_equal(back.fields["intensity"], intensity)
    np.testing.assert_array_equal(back.points, xyz)
    np.testing.assert_allclose(back.normals, normals, atol=1e-7)  # read back: normalised
    if out is not None:
        assert out.fields == ("x", "y", "z", "rgb", "intensity", "normal_x", "normal_y",
                              "normal_z")
        assert out.pc_data["rgb"].tobytes() == rgb.tobytes()


def test_pcd_normals_replaced_in_place_and_registered(tmp_path):
    pypcd4 = pytest.importorskip("pypcd4")
    xyz = np.random.default_rng(6).random((N, 3)).astype(np.float32)
    nan = np.full(N, np.nan, np.float32)
    arrays = [*xyz.T, nan, nan, nan, np.zeros(N, np.float32)]
    names = ("x", "y", "z", "normal_x", "normal_y", "normal_z", "curvature")
    pypcd4.PointCloud.from_points(arrays, names, [np.float32] * 7).save(str(tmp_path / "p.pcd"))
    with pytest.raises(InputError, match=r"p\.pcd: NaN or infinite normal: column 'normal_x'"):
        io.read_cloud(tmp_path / "p.pcd")
    cloud = io.read_cloud(tmp_path / "p.pcd", normals="replace")
    normals = _unit_rows(N)
    pairs = io.plan_outputs([tmp_path / "p.pcd"], tmp_path / "q.pcd")
    assert ".pcd" in io.CLOUD_EXTENSIONS and ".pcd" in io.OUTPUT_EXTENSIONS
    io.save_cloud(pairs[0][1], io.with_normals(cloud, normals))
    out = pypcd4.PointCloud.from_path(str(tmp_path / "q.pcd"))
    assert out.fields == names
    np.testing.assert_array_equal(out.numpy(("normal_x", "normal_y", "normal_z")), normals)
    assert out.pc_data["curvature"].tolist() == [0.0] * N
    # A cloud from memory into a new PCD: x y z, the fields, normals; its sensor's VIEWPOINT.
    io.save_cloud(tmp_path / "n.pcd", io.Cloud("n", xyz, normals, {"i": np.arange(N)},
                                               sensors=np.array([[1.0, 2.0, 3.0]])))
    back = io.read_cloud(tmp_path / "n.pcd")
    np.testing.assert_allclose(back.normals, normals, atol=1e-7)
    np.testing.assert_array_equal(back.fields["i"], np.arange(N))
    np.testing.assert_array_equal(back.sensors, [[1.0, 2.0, 3.0]])
    io.write_cloud(tmp_path / "m.pcd", xyz)  # no sensor: no VIEWPOINT made up
    assert b"VIEWPOINT" not in (tmp_path / "m.pcd").read_bytes()
    assert io.read_cloud(tmp_path / "m.pcd").sensors is None


@pytest.mark.parametrize("encoding", ["ascii", "binary", "binary_compressed"])
def test_an_organized_pcd_comes_back_with_its_holes(tmp_path, encoding):
    """A depth camera's organized cloud (WIDTH x HEIGHT, NaN where nothing returned): the
    cloud is its points with coordinates, and the file comes back as read, with normals at
    those points and NaN normals at the holes (PCL's convention)."""
    pypcd4 = pytest.importorskip("pypcd4")
    width, height = 6, 5
    rng = np.random.default_rng(7)
    xyz = rng.random((width * height, 3)).astype(np.float32)
    holes = np.zeros(width * height, bool)
    holes[[0, 3, 17, 29]] = True
    xyz[holes] = np.nan
    xyz[17, 2] = np.inf  # one infinite coordinate is a hole too
    intensity = rng.integers(0, 4000, width * height).astype(np.uint16)
    pc = pypcd4.PointCloud.from_points([*xyz.T, intensity], ("x", "y", "z", "intensity"),
                                       (np.float32, np.float32, np.float32, np.uint16))
    pc.metadata = pc.metadata.derive(width=width, height=height)
    pc.save(str(tmp_path / "org.pcd"), encoding=pypcd4.Encoding(encoding))
    cloud = io.read_cloud(tmp_path / "org.pcd")
    np.testing.assert_array_equal(cloud.points, xyz[~holes])
    np.testing.assert_array_equal(cloud.fields["intensity"], intensity[~holes])
    assert io.holes(cloud) == 4
    normals = np.tile(np.float32([0, 0, 1]), (len(cloud.points), 1))
    io.save_cloud(tmp_path / "out.pcd", io.with_normals(cloud, normals))
    head = (tmp_path / "out.pcd").read_bytes().split(b"DATA")[0].decode()
    assert f"WIDTH {width}\n" in head and f"HEIGHT {height}\n" in head
    assert f"POINTS {width * height}\n" in head
    back = io.read_cloud(tmp_path / "out.pcd")
    np.testing.assert_array_equal(back.points, cloud.points)
    np.testing.assert_array_equal(back.normals, normals)
    np.testing.assert_array_equal(back.fields["intensity"], intensity[~holes])
    record = back.layout.record
    np.testing.assert_array_equal(record["x"], xyz[:, 0])  # the holes as read
    np.testing.assert_array_equal(record["z"], xyz[:, 2])
    assert np.isnan(record["normal_x"][holes]).all() and (record["normal_z"][~holes] == 1).all()
    np.testing.assert_array_equal(record["intensity"], intensity)
    # Another format holds the points with coordinates only.
    io.save_cloud(tmp_path / "out.ply", io.with_normals(cloud, normals))
    assert len(io.read_cloud(tmp_path / "out.ply").points) == width * height - 4


def test_a_pcd_of_holes_only_is_a_clear_error(tmp_path):
    pypcd4 = pytest.importorskip("pypcd4")
    pypcd4.PointCloud.from_xyz_points(np.full((N, 3), np.nan, np.float32)).save(
        str(tmp_path / "dark.pcd"))
    with pytest.raises(InputError, match=r"dark\.pcd: every one of its 30 points has NaN"):
        io.read_cloud(tmp_path / "dark.pcd")


# --- structured NPY -------------------------------------------------------------------------

def test_structured_npy_keeps_every_named_field(tmp_path):
    dtype = [("X", "<f8"), ("Y", "<f8"), ("Z", "<f8"), ("Intensity", "<u2"),
             ("ReturnNumber", "u1"), ("Classification", "u1"), ("GpsTime", ">f8"),
             ("Offsets", "<f4", (2,))]
    rng = np.random.default_rng(8)
    record = np.zeros(N, dtype)
    for name in ("X", "Y", "Z"):
        record[name] = 4.6e6 + rng.random(N)
    record["Intensity"] = rng.integers(0, 65535, N)
    record["ReturnNumber"] = rng.integers(1, 4, N)
    record["Classification"] = rng.integers(0, 20, N)
    record["GpsTime"] = rng.random(N) * 1e6
    record["Offsets"] = rng.random((N, 2))
    np.save(tmp_path / "pdal.npy", record)
    cloud = io.read_cloud(tmp_path / "pdal.npy")
    assert cloud.points.dtype == np.float64
    assert list(cloud.fields) == ["Intensity", "ReturnNumber", "Classification", "GpsTime",
                                  "Offsets"]
    normals = _unit_rows(N)
    io.save_cloud(tmp_path / "out.npy", io.with_normals(cloud, normals))
    out = np.load(tmp_path / "out.npy")
    assert out.dtype.names == (*record.dtype.names, "NormalX", "NormalY", "NormalZ")
    for name in record.dtype.names:
        assert out.dtype[name] == record.dtype[name]
        assert out[name].tobytes() == record[name].tobytes(), name
    np.testing.assert_array_equal(np.stack([out["NormalX"], out["NormalY"], out["NormalZ"]], 1),
                                  normals)
    np.save(tmp_path / "nox.npy", np.zeros(3, [("a", "f4"), ("b", "f4"), ("c", "f4")]))
    with pytest.raises(InputError, match=r"nox\.npy: expected a structured .* fields x, y, z"):
        io.read_cloud(tmp_path / "nox.npy")


# --- PLY headers ------------------------------------------------------------------------------

@pytest.mark.parametrize("fmt", ["ascii 1.0", "binary_little_endian 1.0"])
def test_ply_header_with_trailing_spaces(tmp_path, fmt):
    head = (f"ply \nformat {fmt}  \ncomment made by FooScanner \nelement vertex 3\t\n"
            "property float x \nproperty float y\nproperty float z \nend_header \n")
    pts = np.float32([[0, 0, 0], [1, 0, 0], [0, 1, 0]])
    body = b"".join(f"{a} {b} {c}\n".encode() for a, b, c in pts) if fmt.startswith("ascii") \
        else pts.astype("<f4").tobytes()
    (tmp_path / "t.ply").write_bytes(head.encode() + body)
    cloud = io.read_cloud(tmp_path / "t.ply")
    np.testing.assert_array_equal(cloud.points, pts)
    io.save_cloud(tmp_path / "o.ply", io.with_normals(cloud, _unit_rows(3)))
    assert plyfile.PlyData.read(str(tmp_path / "o.ply")).comments == ["made by FooScanner"]


# --- sensors ----------------------------------------------------------------------------------

def test_e57_two_stations_give_sensors_and_sensor_index(tmp_path):
    pye57 = pytest.importorskip("pye57")
    rng = np.random.default_rng(9)
    stations = np.array([[10.0, 0.0, 1.5], [-4.0, 25.0, 2.0]])
    rotations = [np.array([1.0, 0.0, 0.0, 0.0]),  # w x y z: a quarter turn about z
                 np.array([np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)])]
    counts = (7, 11)
    e57 = pye57.E57(str(tmp_path / "two.e57"), mode="w")
    local = []
    for count, rot, t in zip(counts, rotations, stations, strict=True):
        xyz = rng.normal(size=(count, 3)) * 3
        local.append(xyz)
        e57.write_scan_raw({"cartesianX": xyz[:, 0], "cartesianY": xyz[:, 1],
                            "cartesianZ": xyz[:, 2]}, rotation=rot, translation=t)
    e57.close()
    cloud = io.read_cloud(tmp_path / "two.e57")
    np.testing.assert_array_equal(cloud.sensors, stations)
    assert cloud.sensors.dtype == np.float64
    assert cloud.sensor_index.dtype == np.int32
    np.testing.assert_array_equal(cloud.sensor_index, [0] * 7 + [1] * 11)
    # Each point lies where its own station saw it: the local distance is kept.
    dist = np.linalg.norm(cloud.points - cloud.sensors[cloud.sensor_index], axis=1)
    np.testing.assert_allclose(dist, np.linalg.norm(np.concatenate(local), axis=1), atol=1e-9)
    with_n = io.with_normals(cloud, _unit_rows(18))
    assert with_n.sensors is cloud.sensors and with_n.sensor_index is cloud.sensor_index
    io.save_cloud(tmp_path / "two.ply", with_n)
    bad = __import__("dataclasses").replace(with_n, sensor_index=np.full(18, 2, np.int32))
    with pytest.raises(InputError, match=r"sensor_index: expected \(18,\) integers in \[0, 2\)"):
        io.save_cloud(tmp_path / "bad.ply", bad)


def test_formats_without_a_sensor_record_none(tmp_path):
    io.write_cloud(tmp_path / "a.ply", np.eye(3))
    cloud = io.read_cloud(tmp_path / "a.ply")
    assert cloud.sensors is None and cloud.sensor_index is None


@pytest.mark.parametrize("seed", range(40))
def test_text_round_trip_keeps_the_input_lines_on_random_layouts(tmp_path, seed):
    rng = np.random.default_rng(seed)
    sep = str(rng.choice([" ", "\t", ",", ";", "  "]))
    eol = str(rng.choice(["\n", "\r\n"]))
    ncols = int(rng.integers(3, 6))
    header = bool(rng.integers(2))
    lines = ["# exported by a test"] if rng.integers(2) else []
    if header:
        quote = str(rng.choice(["", '"']))
        lines.append(sep.join(quote + n + quote for n in ["x", "y", "z", "a", "b"][:ncols]))
    rows = rng.normal(size=(8, ncols)) * 10 ** rng.integers(0, 6)
    for i, row in enumerate(rows):
        cells = [f"{v:.{int(rng.integers(1, 5))}f}" for v in row]
        line = sep.join(cells)
        if i == 3 and rng.integers(2):
            line += " # note"
        lines.append(line)
        if i == 5:
            lines.append("")
    text = eol.join(lines) + (eol if rng.integers(2) else "")
    (tmp_path / "in.txt").write_bytes(text.encode())
    cloud = io.read_cloud(tmp_path / "in.txt")
    normals = _unit_rows(8, seed)
    io.save_cloud(tmp_path / "out.txt", io.with_normals(cloud, normals))
    out = (tmp_path / "out.txt").read_bytes().decode()
    back = io.read_cloud(tmp_path / "out.txt")
    np.testing.assert_array_equal(back.points, cloud.points)
    np.testing.assert_allclose(back.normals, normals, atol=1e-7)
    assert len(out.split("\n")) == len(text.split("\n"))
    for before, after in zip(text.split("\n"), out.split("\n"), strict=True):
        body = before.split("#")[0].rstrip()
        if not body or before.startswith("#"):
            assert after == before
        else:  # the line's own characters, then the normal cells, then its comment / \r
            assert after.startswith(body) and after.endswith(before[len(body):])
