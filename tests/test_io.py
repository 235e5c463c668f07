"""Tests of jaxnormals.io: round trips of every format, every bad input, the parse cache."""

from __future__ import annotations

import os
import tempfile

import numpy as np
import plyfile
import pytest

from jaxnormals.errors import InputError
from jaxnormals.io import (
    PCPNetShape,
    pcpnet,
    read_cloud,
    read_pcpnet_cloud,
    read_shape_list,
    write_cloud,
    write_pcpnet_cloud,
    write_shape_list,
)


@pytest.fixture
def cloud() -> PCPNetShape:
    rng = np.random.default_rng(0)
    n = 200
    normals = rng.standard_normal((n, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return PCPNetShape("shape100k", rng.uniform(-1, 1, (n, 3)).astype(np.float32),
                      normals.astype(np.float32),
                      rng.standard_normal((n, 2)).astype(np.float32),
                      rng.choice(n, 50, replace=False).astype(np.int64))


def _write(path, text: str) -> None:
    path.write_bytes(text.encode())


def _write_pcpnet_text(folder, name, points, normals=None, pidx=None):
    _write(folder / f"{name}.xyz", "".join(f"{x} {y} {z}\n" for x, y, z in points))
    if normals is not None:
        _write(folder / f"{name}.normals", "".join(f"{x} {y} {z}\n" for x, y, z in normals))
    if pidx is not None:
        _write(folder / f"{name}.pidx", "".join(f"{i}\n" for i in pidx))


# --- PCPNet layout ---------------------------------------------------------------------------

def test_pcpnet_round_trip(tmp_path, cloud):
    write_pcpnet_cloud(tmp_path, cloud)
    assert sorted(os.listdir(tmp_path)) == [
        "shape100k.curv", "shape100k.normals", "shape100k.pidx", "shape100k.xyz"]
    got = read_pcpnet_cloud(tmp_path, "shape100k", cache=False)
    assert got.name == "shape100k"
    assert got.points.dtype == np.float32 and got.points.shape == (200, 3)
    np.testing.assert_allclose(got.points, cloud.points, atol=1e-6)
    np.testing.assert_allclose(got.normals, cloud.normals, atol=2e-6)
    np.testing.assert_allclose(got.curvatures, cloud.curvatures, atol=1e-6)
    np.testing.assert_array_equal(got.pidx, cloud.pidx)
    assert got.pidx.dtype == np.int64
    # The text is PCPNet's: three numbers per line, one index per line.
    lines = (tmp_path / "shape100k.xyz").read_text().splitlines()
    assert len(lines) == 200 and len(lines[0].split()) == 3
    assert (tmp_path / "shape100k.pidx").read_text().split() == [str(i) for i in cloud.pidx]


def test_pcpnet_optional_files_and_hand_written(tmp_path):
    # Windows line endings, trailing whitespace, blank trailing lines, non-unit normals.
    _write(tmp_path / "a.xyz", "0 0 0  \r\n1 2 3\t\r\n-1.5e-1 4 5\r\n\r\n")
    _write(tmp_path / "a.normals", "0 0 2\r\n3 0 4\r\n0 -0.5 0\r\n")
    got = read_pcpnet_cloud(tmp_path, "a")
    np.testing.assert_allclose(got.points, [[0, 0, 0], [1, 2, 3], [-0.15, 4, 5]])
    np.testing.assert_allclose(got.normals, [[0, 0, 1], [0.6, 0, 0.8], [0, -1, 0]], atol=1e-7)
    assert got.curvatures is None and got.pidx is None
    _write(tmp_path / "b.xyz", "0 0 0\n")
    b = read_pcpnet_cloud(tmp_path, "b")
    assert b.normals is None
    with pytest.raises(InputError, match=r"b\.normals"):
        read_pcpnet_cloud(tmp_path, "b", require_normals=True)


@pytest.mark.parametrize("ext, text, line, words", [
    (".xyz", "0 0 0\n1 1\n2 2 2\n", 2, "expected 3"),
    (".xyz", "0 0 0\n1 1 1 1\n", 2, "expected 3"),
    (".xyz", "0 0\n1 1\n", 1, "expected 3"),
    (".xyz", "0 0 0\n\n1 x 1\n", 3, "not a number"),
    (".xyz", "0 0 0\n1 nan 1\n", 2, "NaN"),
    (".xyz", "0 0 0\n1 1 inf\n", 2, "infinite"),
    (".xyz", "", None, "empty"),
    (".xyz", "\n  \n", None, "empty"),
    (".normals", "0 0 1\n0 0 0\n", 2, "zero-length"),
    (".normals", "0 0 1\nnan 0 1\n", 2, "NaN"),
    (".normals", "0 0 1\n0 1\n", 2, "expected 3"),
    (".pidx", "0\n5\n", 2, "out of range"),
    (".pidx", "0\n-1\n", 2, "out of range"),
    (".pidx", "0\n1.5\n", 2, "not an integer"),
    (".pidx", "0\n1 1\n", 2, "expected 1"),
    (".curv", "0 0\n0\n", 2, "expected 2"),
])
def test_pcpnet_bad_inputs_name_file_and_line(tmp_path, ext, text, line, words):
    files = {".xyz": "0 0 0\n1 1 1\n", ".normals": "0 0 1\n0 1 0\n"}
    files[ext] = text
    for e, t in files.items():
        _write(tmp_path / f"s{e}", t)
    with pytest.raises(InputError) as info:
        read_pcpnet_cloud(tmp_path, "s", cache=False)
    msg = str(info.value)
    where = str(tmp_path / f"s{ext}") + (f":{line}:" if line else ":")
    assert msg.startswith(where), msg
    assert words in msg
    assert info.value.line == line


def test_pcpnet_count_mismatch_names_both_files(tmp_path):
    _write(tmp_path / "s.xyz", "0 0 0\n1 1 1\n2 2 2\n")
    _write(tmp_path / "s.normals", "0 0 1\n0 1 0\n")
    with pytest.raises(InputError) as info:
        read_pcpnet_cloud(tmp_path, "s")
    assert "s.normals" in str(info.value) and "s.xyz" in str(info.value)
    assert "2" in str(info.value) and "3" in str(info.value)


def test_pcpnet_missing_xyz(tmp_path):
    with pytest.raises(InputError, match=r"nothere\.xyz: file not found"):
        read_pcpnet_cloud(tmp_path, "nothere")


def test_bad_token_line_found_after_many_lines(tmp_path):
    pts = np.arange(3000, dtype=float).reshape(1000, 3)
    text = "".join(f"{x} {y} {z}\n" for x, y, z in pts).replace("1500.0", "1,5", 1)
    _write(tmp_path / "s.xyz", text)
    with pytest.raises(InputError, match=r"s\.xyz:501: '1,5' is not a number"):
        read_pcpnet_cloud(tmp_path, "s")


# --- cache ----------------------------------------------------------------------------------

def test_cache_reused_and_invalidated(tmp_path, cloud, monkeypatch):
    write_pcpnet_cloud(tmp_path, cloud)
    calls = []
    real = pcpnet.parse_table
    monkeypatch.setattr(pcpnet, "parse_table", lambda path, *a, **k: calls.append(path.name)
                        or real(path, *a, **k))
    first = read_pcpnet_cloud(tmp_path, "shape100k")
    assert sorted(calls) == ["shape100k.curv", "shape100k.normals", "shape100k.pidx",
                             "shape100k.xyz"]
    assert (tmp_path / "shape100k.xyz.cache.npz").is_file()
    calls.clear()
    second = read_pcpnet_cloud(tmp_path, "shape100k")
    assert calls == []  # nothing re-parsed
    np.testing.assert_array_equal(first.points, second.points)
    np.testing.assert_array_equal(first.pidx, second.pidx)
    # Change the source (new content, new size): re-parsed, new values.
    _write(tmp_path / "shape100k.xyz", "9 9 9\n" * 200)
    third = read_pcpnet_cloud(tmp_path, "shape100k")
    assert calls == ["shape100k.xyz"]
    np.testing.assert_array_equal(third.points, np.full((200, 3), 9, np.float32))
    # Same size, only the mtime changes: re-parsed too.
    calls.clear()
    st = os.stat(tmp_path / "shape100k.xyz")
    _write(tmp_path / "shape100k.xyz", "8 8 8\n" * 200)
    os.utime(tmp_path / "shape100k.xyz", ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    fourth = read_pcpnet_cloud(tmp_path, "shape100k")
    assert calls == ["shape100k.xyz"]
    assert fourth.points[0, 0] == 8
    # cache=False neither reads nor writes caches.
    calls.clear()
    read_pcpnet_cloud(tmp_path, "shape100k", cache=False)
    assert len(calls) == 4


def test_cache_errors_still_reported_after_source_breaks(tmp_path, cloud):
    write_pcpnet_cloud(tmp_path, cloud)
    read_pcpnet_cloud(tmp_path, "shape100k")
    _write(tmp_path / "shape100k.normals", "0 0 0\n" * 200)
    with pytest.raises(InputError, match=r"shape100k\.normals:1: zero-length"):
        read_pcpnet_cloud(tmp_path, "shape100k")


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="root ignores permissions")
def test_read_only_folder_skips_cache(tmp_path, cloud):
    write_pcpnet_cloud(tmp_path, cloud)
    os.chmod(tmp_path, 0o555)
    try:
        got = read_pcpnet_cloud(tmp_path, "shape100k")
    finally:
        os.chmod(tmp_path, 0o755)
    assert got.points.shape == (200, 3)
    assert not (tmp_path / "shape100k.xyz.cache.npz").exists()


def test_unwritable_cache_is_silently_skipped(tmp_path, cloud, monkeypatch):
    write_pcpnet_cloud(tmp_path, cloud)

    def refuse(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(tempfile, "mkstemp", refuse)
    got = read_pcpnet_cloud(tmp_path, "shape100k")
    assert got.points.shape == (200, 3)
    assert not any(f.endswith(".npz") for f in os.listdir(tmp_path))


# --- list files -----------------------------------------------------------------------------

def test_shape_list_round_trip_and_whitespace(tmp_path):
    for n in ("a", "b"):
        _write(tmp_path / f"{n}.xyz", "0 0 0\n")
    write_shape_list(tmp_path / "list.txt", ["a", "b"])
    assert (tmp_path / "list.txt").read_text() == "a\nb\n"
    assert read_shape_list(tmp_path / "list.txt") == ["a", "b"]
    _write(tmp_path / "list2.txt", "  a  \r\n\r\n\tb\n\n")
    assert read_shape_list(tmp_path / "list2.txt") == ["a", "b"]


def test_shape_list_errors(tmp_path):
    _write(tmp_path / "a.xyz", "0 0 0\n")
    _write(tmp_path / "list.txt", "a\n\nghost\n")
    with pytest.raises(InputError, match=r"list\.txt:3: shape 'ghost'"):
        read_shape_list(tmp_path / "list.txt")
    assert read_shape_list(tmp_path / "list.txt", check_exists=False) == ["a", "ghost"]
    _write(tmp_path / "empty.txt", "\n \n")
    with pytest.raises(InputError, match=r"empty\.txt: empty list"):
        read_shape_list(tmp_path / "empty.txt")
    assert read_shape_list(tmp_path / "empty.txt", allow_empty=True) == []
    with pytest.raises(InputError, match=r"missing\.txt: file not found"):
        read_shape_list(tmp_path / "missing.txt")


# --- general clouds -------------------------------------------------------------------------

@pytest.mark.parametrize("ext", [".ply", ".xyz", ".pts", ".txt", ".npy"])
@pytest.mark.parametrize("with_normals", [True, False])
def test_cloud_round_trip(tmp_path, cloud, ext, with_normals):
    path = tmp_path / f"c{ext}"
    write_cloud(path, cloud.points, cloud.normals if with_normals else None)
    got = read_cloud(path)
    assert got.name == "c"
    np.testing.assert_allclose(got.points, cloud.points, atol=1e-6)
    if with_normals:
        np.testing.assert_allclose(got.normals, cloud.normals, atol=2e-6)
    else:
        assert got.normals is None
    assert [f for f in os.listdir(tmp_path)] == [path.name]  # no temp file left


def test_binary_ply_layout(tmp_path, cloud):
    write_cloud(tmp_path / "c.ply", cloud.points, cloud.normals)
    ply = plyfile.PlyData.read(str(tmp_path / "c.ply"))
    assert not ply.text and ply.byte_order == "<"
    assert ply["vertex"].data.dtype.names == ("x", "y", "z", "nx", "ny", "nz")
    assert all(ply["vertex"].data.dtype[i] == np.dtype("<f4") for i in range(6))


def test_ascii_ply_read(tmp_path):
    vertex = np.array([(0.0, 1.0, 2.0, 0.0, 0.0, 3.0, 7), (1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 8)],
                      dtype=[("x", "f8"), ("y", "f8"), ("z", "f8"), ("nx", "f4"), ("ny", "f4"),
                             ("nz", "f4"), ("red", "u1")])
    plyfile.PlyData([plyfile.PlyElement.describe(vertex, "vertex")], text=True).write(
        str(tmp_path / "a.ply"))
    got = read_cloud(tmp_path / "a.ply")
    np.testing.assert_allclose(got.points, [[0, 1, 2], [1, 1, 1]])
    np.testing.assert_allclose(got.normals, [[0, 0, 1], [1, 0, 0]])


def test_text_comments_and_pts_header(tmp_path):
    _write(tmp_path / "a.xyz", "# exported\n0 0 0 0 0 1\n1 1 1 0 1 0 # trailing\n")
    got = read_cloud(tmp_path / "a.xyz")
    np.testing.assert_allclose(got.points, [[0, 0, 0], [1, 1, 1]])
    np.testing.assert_allclose(got.normals, [[0, 0, 1], [0, 1, 0]])
    _write(tmp_path / "b.pts", "2\n0 0 0\n1 2 3\n")
    np.testing.assert_allclose(read_cloud(tmp_path / "b.pts").points, [[0, 0, 0], [1, 2, 3]])


def test_general_cloud_errors(tmp_path):
    with pytest.raises(InputError, match=r"\.obj'.*\.ply, \.xyz, \.pts, \.txt, \.csv, \.npy, "
                                         r"\.pcd, \.las, \.laz, \.e57"):
        read_cloud(tmp_path / "a.obj")
    vertex = np.array([(0.0, 1.0)], dtype=[("u", "f4"), ("v", "f4")])
    plyfile.PlyData([plyfile.PlyElement.describe(vertex, "vertex")]).write(
        str(tmp_path / "uv.ply"))
    with pytest.raises(InputError, match=r"uv\.ply: .*x/y/z"):
        read_cloud(tmp_path / "uv.ply")
    _write(tmp_path / "junk.ply", "this is no ply\n")
    with pytest.raises(InputError, match=r"junk\.ply: malformed PLY"):
        read_cloud(tmp_path / "junk.ply")
    _write(tmp_path / "two.txt", "0 0\n")
    with pytest.raises(InputError, match=r"two\.txt:1: expected at least 3"):
        read_cloud(tmp_path / "two.txt")
    _write(tmp_path / "nan.xyz", "0 0 0\nnan 0 0\n")
    with pytest.raises(InputError, match=r"nan\.xyz:2: NaN"):
        read_cloud(tmp_path / "nan.xyz")
    _write(tmp_path / "zero.xyz", "x y z nx ny nz\n0 0 0 0 0 1\n0 0 0 0 0 0\n")
    with pytest.raises(InputError, match=r"zero\.xyz:3: zero-length"):
        read_cloud(tmp_path / "zero.xyz")
    np.save(tmp_path / "bad.npy", np.zeros((4, 2)))
    with pytest.raises(InputError, match=r"bad\.npy: expected an \(N, C\) array"):
        read_cloud(tmp_path / "bad.npy")
    with pytest.raises(InputError, match=r"gone\.ply: file not found"):
        read_cloud(tmp_path / "gone.ply")
    with pytest.raises(InputError, match=r"gone\.npy: file not found"):
        read_cloud(tmp_path / "gone.npy")


@pytest.mark.parametrize("ext", [".ply", ".npy"])
@pytest.mark.parametrize("bad_value", [np.nan, np.inf, -np.inf])
def test_binary_nan_rows_name_the_point(tmp_path, ext, bad_value):
    # No text lines in binary input: the error names the 0-based row instead.
    values = np.arange(15, dtype=np.float32).reshape(5, 3)
    values[3, 1] = bad_value
    values[4, 0] = np.nan  # a later bad row: the first one is reported
    path = tmp_path / f"holes{ext}"
    if ext == ".npy":
        np.save(path, values)
    else:
        vertex = np.rec.fromarrays(values.T, names="x,y,z", formats="f4,f4,f4")
        plyfile.PlyData([plyfile.PlyElement.describe(vertex, "vertex")]).write(str(path))
    with pytest.raises(InputError) as info:
        read_cloud(path)
    assert str(info.value) == (f"{path}: NaN or infinite value (or beyond float32's range, "
                                f"|v| > 3.4e38) (point 3, 0-based)")


def test_write_errors(tmp_path):
    with pytest.raises(InputError, match=r"no_such_dir.*cannot write"):
        write_cloud(tmp_path / "no_such_dir" / "a.ply", np.zeros((2, 3)))
    with pytest.raises(InputError, match="unsupported output extension"):
        write_cloud(tmp_path / "a.obj", np.zeros((2, 3)))
    with pytest.raises(InputError, match=r"points: expected shape \(N, 3\)"):
        write_cloud(tmp_path / "a.xyz", np.zeros((2, 2)))
    with pytest.raises(InputError, match="normals: 1 rows but there are 2 points"):
        write_cloud(tmp_path / "a.xyz", np.zeros((2, 3)), np.ones((1, 3)))
    assert os.listdir(tmp_path) == []


def test_written_files_get_the_permissions_of_a_plain_open(tmp_path):
    """A new output is 0o666 less the umask (mkstemp alone would leave it owner-only); an
    existing file keeps its own mode when it is replaced."""
    from jaxnormals.io import atomic_write

    old = os.umask(0o022)
    try:
        atomic_write(tmp_path / "new.xyz", b"0 0 0\n")
        assert (tmp_path / "new.xyz").stat().st_mode & 0o777 == 0o644
        os.umask(0o027)
        atomic_write(tmp_path / "other.xyz", b"0 0 0\n")
        assert (tmp_path / "other.xyz").stat().st_mode & 0o777 == 0o640
        (tmp_path / "new.xyz").chmod(0o664)
        atomic_write(tmp_path / "new.xyz", b"1 1 1\n")
        assert (tmp_path / "new.xyz").stat().st_mode & 0o777 == 0o664
        assert (tmp_path / "new.xyz").read_bytes() == b"1 1 1\n"
    finally:
        os.umask(old)
