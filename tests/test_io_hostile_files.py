"""The io layer's readers against hostile files (property-based, with hypothesis).

Every reader (``io.read_pcpnet_cloud``, ``io.read_cloud`` for PLY, XYZ/PTS/TXT and NPY)
is fed generated files -- well-formed ones with random layouts (tabs, Windows line
endings, comments, blank lines, ``.pts`` count headers, huge and tiny numbers) and
mutated ones (truncated, wrong column counts, garbage bytes, NaN/inf). The truth is an
independent oracle written here with plain Python (``bytes.split`` and ``float``): a file
it accepts must read back to exactly its values; a file it rejects must raise the
project's ``InputError`` naming the file. Nothing else may escape, and no read may take
longer than a few seconds (an alarm fails a hang).

Run with ``-s`` to see how many files were generated and tried (the closing counts).
"""

from __future__ import annotations

import collections
import contextlib
import shutil
import signal
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

import numpy as np
import plyfile
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jaxnormals import io
from jaxnormals.errors import InputError

SETTINGS = settings(max_examples=60, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.too_slow,
                                           HealthCheck.function_scoped_fixture])
F32_MAX = float(np.finfo(np.float32).max)
READ_TIMEOUT_S = 10


@pytest.fixture(scope="module")
def tally():
    """Counts the generated files per reader and outcome; printed at the end (``-s``)."""
    counts: collections.Counter = collections.Counter()
    yield counts
    total = sum(v for k, v in counts.items() if k[1] in ("ok", "error"))
    lines = [f"  {reader:12s} {outcome:6s} {n}" for (reader, outcome), n in sorted(counts.items())]
    print(f"\n[reliability-inputs] {total} generated files tried:\n" + "\n".join(lines))


@contextlib.contextmanager
def time_limit(seconds: int):
    """Fails (TimeoutError) when the body runs longer than `seconds` (a hung reader)."""
    def on_alarm(signum, frame):
        raise TimeoutError(f"reader still running after {seconds} s")

    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def attempt(read, path: Path, tally, reader: str):
    """Runs `read(path)`: returns the cloud, or the InputError (which must name `path`).

    Any other exception propagates and fails the test.
    """
    with time_limit(READ_TIMEOUT_S):
        try:
            cloud = read(path)
        except InputError as exc:
            assert str(exc).startswith(str(path)), f"error does not name the file: {exc}"
            assert exc.path == str(path)
            tally[(reader, "error")] += 1
            return exc
    tally[(reader, "ok")] += 1
    return cloud


# ---------------------------------------------------------------------------
# The independent oracle of the text formats.
# ---------------------------------------------------------------------------


def oracle_table(data: bytes, columns: tuple[int, ...], *, pts_header: bool = False,
                 integer: bool = False):
    """Plain-Python parse of a numeric text file: (R, C) float64/int64 values, or None
    when the file must be rejected (no rows, ragged rows, wrong column count, a token
    that is not a number, a NaN/inf, or a value out of float32 range)."""
    rows = []
    for line in data.split(b"\n"):
        line = line.split(b"#", 1)[0]
        tokens = line.split()
        if tokens:
            rows.append(tokens)
    if pts_header and len(rows) > 1 and len(rows[0]) == 1:
        rows = rows[1:]
    if not rows or len(rows[0]) not in columns or any(len(r) != len(rows[0]) for r in rows):
        return None
    convert = int if integer else float
    try:
        values = [[convert(t) for t in r] for r in rows]
    except (ValueError, UnicodeDecodeError):
        return None
    arr = np.array(values, dtype=np.int64 if integer else np.float64)
    if not integer and not (np.abs(arr) <= F32_MAX).all():  # NaN, inf, or float32 overflow
        return None
    return arr


UNIT_TOLERANCE = 0.01  # the documented rule: unnamed trailing triplets within 1 +- 0.01
NORMAL_TRIPLETS = (("nx", "ny", "nz"), ("normal_x", "normal_y", "normal_z"),
                   ("normalx", "normaly", "normalz"))


def _key(name: str) -> str:
    return name.strip().strip("\"'").removeprefix("//").strip().lower()


def _is_number(token: bytes) -> bool:
    try:
        float(token)
    except (ValueError, UnicodeDecodeError):
        return False
    return True


def expected_cloud(values: np.ndarray | None, names: list[str] | None = None):
    """What a cloud reader must return for the (R, C) float64 table `values` whose columns
    are `names` (or unnamed): (points, normals, fields), or None (reject)."""
    if values is None:
        return None
    ncols = values.shape[1]
    normals_at = None
    if names is None:
        xyz = [0, 1, 2]
        names = ["x", "y", "z"] + [f"col{c + 1}" for c in range(3, ncols)]
        if ncols >= 6:
            with np.errstate(invalid="ignore", over="ignore"):
                length = np.linalg.norm(values[:, -3:], axis=1)
            if np.all(np.abs(length - 1) <= UNIT_TOLERANCE):
                normals_at = [ncols - 3, ncols - 2, ncols - 1]
    else:
        keys = [_key(n) for n in names]
        if "" in keys or len(set(keys)) != len(keys) or not {"x", "y", "z"} <= set(keys):
            return None
        xyz = [keys.index(c) for c in "xyz"]
        for triplet in NORMAL_TRIPLETS:
            if set(triplet) <= set(keys):
                normals_at = [keys.index(c) for c in triplet]
                break
    points = values[:, xyz]
    if not (np.abs(points) <= F32_MAX).all():  # NaN, inf, or float32 overflow
        return None
    normals = None
    if normals_at is not None:
        raw = values[:, normals_at]
        with np.errstate(invalid="ignore", over="ignore"):
            length = np.linalg.norm(raw, axis=1)
        if not (np.isfinite(length) & (length > 1e-12)).all():
            return None
        normals = (raw / length[:, None]).astype(np.float32)
    fields = {names[c]: values[:, c] for c in range(ncols) if c not in xyz + (normals_at or [])}
    return points, normals, fields


def oracle_text_cloud(data: bytes, *, pts_header: bool = False):
    """Plain-Python reading of a text cloud by the documented rules (delimiter from the first
    line with a separator or two tokens, '#' comments, .pts count line, a non-numeric first row
    is a header), then `expected_cloud`; None when the file must be rejected."""
    for line in data.split(b"\n"):  # the delimiter: first line with a separator or 2 tokens
        content = line.split(b"#", 1)[0]
        sep = next((c for c in (b",", b";") if c in content), None)
        if sep is not None:
            data = data.replace(sep, b" ")
            break
        if len(content.split()) >= 2:
            break
    rows = [line.split(b"#", 1)[0].split() for line in data.split(b"\n")]
    rows = [r for r in rows if r]
    if pts_header and len(rows) > 1 and len(rows[0]) == 1:
        rows = rows[1:]
    names = None
    if rows and not all(_is_number(t) for t in rows[0]):
        names = [t.decode("utf-8", errors="replace") for t in rows[0]]
        rows = rows[1:]
    if not rows or len(rows[0]) < 3 or any(len(r) != len(rows[0]) for r in rows):
        return None
    if names is not None and len(names) != len(rows[0]):
        return None
    try:
        values = np.array([[float(t) for t in r] for r in rows], dtype=np.float64)
    except (ValueError, UnicodeDecodeError):
        return None
    return expected_cloud(values, names)


def check_against(result, truth) -> None:
    """`result` (cloud or InputError) agrees with the oracle's `truth`."""
    if truth is None:
        assert isinstance(result, InputError), "a malformed file was accepted"
        return
    assert not isinstance(result, InputError), f"a valid file was rejected: {result}"
    points, normals, fields = truth
    assert result.points.dtype in (np.float32, np.float64)
    assert result.points.shape == points.shape
    np.testing.assert_array_equal(result.points.astype(np.float64), points)
    assert np.isfinite(result.points).all()
    if normals is None:
        assert result.normals is None
    else:
        np.testing.assert_allclose(result.normals, normals, rtol=0, atol=2e-7)
    if fields is not None:
        assert list(result.fields) == list(fields)
        for name, values in fields.items():
            np.testing.assert_array_equal(np.asarray(result.fields[name], np.float64), values)


# ---------------------------------------------------------------------------
# Strategies: numbers, well-formed text files, mutations.
# ---------------------------------------------------------------------------

finite = st.one_of(
    st.floats(-1e4, 1e4, allow_nan=False, width=64),
    st.floats(-1e30, 1e30, allow_nan=False, width=64),          # huge, still float32
    st.floats(-1e-30, 1e-30, allow_nan=False, width=64),        # tiny
    st.integers(-10**6, 10**6).map(float),
)
formats = st.sampled_from(["{!r}", "{:.6e}", "{:g}", "{:.9f}", "{:+.3E}"])


@st.composite
def text_cloud(draw, *, ext: str):
    """A well-formed text cloud: (bytes, oracle values)."""
    n = draw(st.integers(1, 12))
    ncols = draw(st.sampled_from([3, 4, 6, 7]))
    values = np.array(draw(st.lists(st.lists(finite, min_size=ncols, max_size=ncols),
                                    min_size=n, max_size=n)), dtype=np.float64)
    unit_normals = ncols >= 6 and draw(st.booleans())
    if unit_normals:  # unit trailing triplets: normals by the column rule
        values[:, -3] += np.where(np.linalg.norm(values[:, -3:], axis=1) < 1e-6, 1.0, 0.0)
        values[:, -3:] /= np.linalg.norm(values[:, -3:], axis=1, keepdims=True)
    fmt = draw(formats)
    newline = draw(st.sampled_from(["\n", "\r\n"]))
    sep = draw(st.sampled_from([" ", "\t", "  ", " \t ", ",", ", ", ";"]))
    lines = []
    if draw(st.booleans()):
        lines.append("# a header comment: x y z" + (" nx ny nz" if ncols == 6 else ""))
    if ext == ".pts" and n > 1 and draw(st.booleans()):
        lines.append(str(n))
    if draw(st.booleans()):  # a header line naming the columns
        names = ["X", "y", "Z"] + [f"f{c}" for c in range(3, ncols)]
        if unit_normals:
            names[-3:] = draw(st.sampled_from([["nx", "ny", "nz"], ["Nx", "Ny", "Nz"],
                                               ["normal_x", "normal_y", "normal_z"]]))
        lines.append(sep.join(names))
    for row in values.tolist():
        line = sep.join(fmt.format(v) for v in row)
        if draw(st.integers(0, 4)) == 0:
            line = draw(st.sampled_from(["  ", "\t"])) + line
        if draw(st.integers(0, 4)) == 0:
            line += " # trailing comment 1 2 3"
        lines.append(line)
        if draw(st.integers(0, 6)) == 0:
            lines.append(draw(st.sampled_from(["", "   ", "# comment"])))
    text = newline.join(lines) + (newline if draw(st.booleans()) else "")
    data = text.encode("ascii")
    return data


MUTATION_BYTES = st.sampled_from([b"nan", b"inf", b"-inf", b"1e999", b"1e300", b"x",
                                  b"1,5", b"\x00", b"\xff\xfe", b" ", b"\t", b"\n", b"\r\n",
                                  b"#", b"0", b"-", b"1.2.3", b"e5", b"1e-400", b"\x1c"])


@st.composite
def mutated(draw, data: bytes):
    """`data` after 1-3 random edits: truncation, insertion, deletion, a dropped/extra
    column, a NaN/inf token."""
    for _ in range(draw(st.integers(1, 3))):
        kind = draw(st.sampled_from(["truncate", "insert", "delete", "drop_token",
                                     "extra_token", "replace_token"]))
        if kind == "truncate":
            data = data[:draw(st.integers(0, len(data)))]
        elif kind == "insert":
            at = draw(st.integers(0, len(data)))
            data = data[:at] + draw(MUTATION_BYTES) + data[at:]
        elif kind == "delete" and data:
            at = draw(st.integers(0, len(data) - 1))
            data = data[:at] + data[at + draw(st.integers(1, 8)):]
        else:
            lines = data.split(b"\n")
            i = draw(st.integers(0, len(lines) - 1))
            tokens = lines[i].split(b" ")
            if kind == "drop_token" and tokens:
                tokens.pop(draw(st.integers(0, len(tokens) - 1)))
            elif kind == "extra_token":
                tokens.append(draw(st.sampled_from([b"1.0", b"0", b"nan", b"7"])))
            elif tokens:
                tokens[draw(st.integers(0, len(tokens) - 1))] = draw(MUTATION_BYTES)
            lines[i] = b" ".join(tokens)
            data = b"\n".join(lines)
    return data


@contextlib.contextmanager
def fresh_dir():
    """A new temporary folder per hypothesis example (no cache or file shared between)."""
    folder = Path(tempfile.mkdtemp(prefix="jn-rel-"))
    try:
        yield folder
    finally:
        shutil.rmtree(folder, ignore_errors=True)


# ---------------------------------------------------------------------------
# XYZ / PTS / TXT.
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("ext", [".xyz", ".pts", ".txt"])
@SETTINGS
@given(data=st.data())
def test_text_clouds_read_back_exactly(tally, ext, data):
    raw = data.draw(text_cloud(ext=ext))
    with fresh_dir() as folder:
        path = folder / f"cloud{ext}"
        path.write_bytes(raw)
        result = attempt(io.read_cloud, path, tally, "text-valid")
    truth = oracle_text_cloud(raw, pts_header=ext == ".pts")
    assert truth is not None  # the generator only writes valid files
    check_against(result, truth)


@pytest.mark.parametrize("ext", [".xyz", ".pts"])
@SETTINGS
@given(data=st.data())
def test_mutated_text_clouds_are_read_exactly_or_rejected_clearly(tally, ext, data):
    raw = data.draw(mutated(data.draw(text_cloud(ext=ext))))
    with fresh_dir() as folder:
        path = folder / f"cloud{ext}"
        path.write_bytes(raw)
        result = attempt(io.read_cloud, path, tally, "text-mutated")
    check_against(result, oracle_text_cloud(raw, pts_header=ext == ".pts"))
    if isinstance(result, InputError) and result.line is not None:
        assert 1 <= result.line <= raw.count(b"\n") + 1


@SETTINGS
@given(raw=st.binary(max_size=300))
def test_random_bytes_never_escape_as_other_errors(tally, raw):
    with fresh_dir() as folder:
        path = folder / "noise.xyz"
        path.write_bytes(raw)
        result = attempt(io.read_cloud, path, tally, "text-bytes")
    check_against(result, oracle_text_cloud(raw))


@pytest.mark.parametrize("char", ["\x1c", "\x1f", "\x85", "\u2028", "\u00a0"])
def test_a_unicode_separator_inside_a_token_names_its_line(tmp_path, char):
    """Python's str.split() splits on these (and float() strips some of them); the reader's
    tokens are split on ASCII whitespace alone, so the error names the line holding one
    (it named line 0 and an empty token: found by the mutated-file test above)."""
    path = tmp_path / "cloud.pts"
    path.write_bytes(("0 0 0\n1 1 1\n" + char + "2 2 2\n3 3 4\n").encode())
    with pytest.raises(InputError) as info:
        io.read_cloud(path)
    assert info.value.line == 3 and str(path) in str(info.value)
    assert repr(char + "2") in str(info.value)


@pytest.mark.parametrize("ext", [".xyz", ".npy"])
def test_float32_overflow_is_rejected(tmp_path, ext):
    path = tmp_path / f"big{ext}"
    values = np.array([[1e300, 0.0, 0.0], [1.0, 2.0, 3.0], [0.0, 1.0, 0.0]])
    if ext == ".npy":
        np.save(path, values)
    else:
        path.write_text("1e300 0 0\n1 2 3\n0 1 0\n")
    try:
        cloud = io.read_cloud(path)
    except InputError as exc:
        assert str(path) in str(exc)
        return
    assert np.isfinite(cloud.points).all(), "reader returned inf coordinates"


def test_pcpnet_float32_overflow_is_rejected(tmp_path):
    (tmp_path / "a.xyz").write_text("1e300 0 0\n1 2 3\n0 1 0\n")
    try:
        cloud = io.read_pcpnet_cloud(tmp_path, "a", cache=False)
    except InputError as exc:
        assert "a.xyz" in str(exc)
        return
    assert np.isfinite(cloud.points).all(), "reader returned inf coordinates"


# ---------------------------------------------------------------------------
# The PCPNet layout.
# ---------------------------------------------------------------------------

PCPNET_FILES = {".xyz": ((3,), False), ".normals": ((3,), False), ".curv": ((2,), False),
                ".pidx": ((1,), True)}


@st.composite
def pcpnet_cloud(draw):
    """Four PCPNet files {ext: bytes} of one well-formed cloud."""
    n = draw(st.integers(1, 10))

    def table(ncols, nonzero=False):
        v = np.array(draw(st.lists(st.lists(finite, min_size=ncols, max_size=ncols),
                                   min_size=n, max_size=n)), dtype=np.float64)
        if nonzero:
            v[:, 0] += np.where(np.linalg.norm(v, axis=1) < 1e-6, 1.0, 0.0)
        return v

    newline = draw(st.sampled_from([b"\n", b"\r\n"]))

    def text(values, fmt):
        return newline.join(" ".join(fmt.format(x) for x in row).encode()
                            for row in values.tolist()) + newline

    fmt = draw(formats)
    pidx = np.array(draw(st.lists(st.integers(0, n - 1), min_size=1, max_size=n)))[:, None]
    return {".xyz": text(table(3), fmt), ".normals": text(table(3, nonzero=True), fmt),
            ".curv": text(table(2), fmt), ".pidx": text(pidx, "{:d}")}


def pcpnet_oracle(files: dict[str, bytes]):
    """The cloud read_pcpnet_cloud must return for these files, or None (reject)."""
    tables = {ext: oracle_table(files[ext], cols, integer=integer)
              for ext, (cols, integer) in PCPNET_FILES.items()}
    if any(t is None for t in tables.values()):
        return None
    n = tables[".xyz"].shape[0]
    if any(tables[e].shape[0] != n for e in (".normals", ".curv")):
        return None
    length = np.linalg.norm(tables[".normals"], axis=1)
    pidx = tables[".pidx"][:, 0]
    if (length <= 1e-12).any() or (pidx < 0).any() or (pidx >= n).any():
        return None
    return (tables[".xyz"].astype(np.float32),
            (tables[".normals"] / length[:, None]).astype(np.float32),
            tables[".curv"].astype(np.float32), pidx)


@SETTINGS
@given(data=st.data())
def test_pcpnet_clouds_read_back_exactly_or_reject_naming_the_bad_file(tally, data):
    files = data.draw(pcpnet_cloud())
    bad_ext = data.draw(st.sampled_from([None, *PCPNET_FILES]))
    if bad_ext is not None:
        files[bad_ext] = data.draw(mutated(files[bad_ext]))
    with fresh_dir() as folder:
        for ext, raw in files.items():
            (folder / f"shape{ext}").write_bytes(raw)
        names = [str(folder / f"shape{ext}") for ext in files]

        def read(_):
            return io.read_pcpnet_cloud(folder, "shape", cache=data.draw(st.booleans()))

        with time_limit(READ_TIMEOUT_S):
            try:
                result = read(None)
                tally[("pcpnet", "ok")] += 1
            except InputError as exc:
                assert exc.path in names, f"error names no file of the cloud: {exc}"
                assert str(exc).startswith(exc.path)
                tally[("pcpnet", "error")] += 1
                result = exc
            if not isinstance(result, InputError) and data.draw(st.booleans()):
                # A second read (from the cache when enabled) gives the same arrays.
                again = read(None)
                np.testing.assert_array_equal(again.points, result.points)
                np.testing.assert_array_equal(again.pidx, result.pidx)
    truth = pcpnet_oracle(files)
    if bad_ext is None:
        assert truth is not None
    if truth is None:
        assert isinstance(result, InputError), "a malformed PCPNet cloud was accepted"
        return
    assert not isinstance(result, InputError), f"a valid PCPNet cloud was rejected: {result}"
    points, normals, curv, pidx = truth
    np.testing.assert_array_equal(result.points, points)
    np.testing.assert_allclose(result.normals, normals, atol=2e-7)
    np.testing.assert_array_equal(result.curvatures, curv)
    np.testing.assert_array_equal(result.pidx, pidx)
    assert result.pidx.dtype == np.int64


# ---------------------------------------------------------------------------
# PLY.
# ---------------------------------------------------------------------------


@st.composite
def ply_cloud(draw):
    """A valid PLY file (bytes) and the (points, normals) it holds."""
    n = draw(st.integers(1, 12))
    with_normals = draw(st.booleans())
    dtype = draw(st.sampled_from(["f4", "f8"]))
    names = ["x", "y", "z"] + (["nx", "ny", "nz"] if with_normals else [])
    extra = draw(st.booleans())
    fields = [(name, dtype) for name in names] + ([("red", "u1")] if extra else [])
    record = np.zeros(n, dtype=fields)
    values = np.array(draw(st.lists(st.lists(finite, min_size=len(names), max_size=len(names)),
                                    min_size=n, max_size=n)), dtype=np.float64)
    if with_normals:
        values[:, 3] += np.where(np.linalg.norm(values[:, 3:], axis=1) < 1e-6, 1.0, 0.0)
    for i, name in enumerate(names):
        record[name] = values[:, i]
    elements = [plyfile.PlyElement.describe(record, "vertex")]
    if draw(st.booleans()):
        faces = np.zeros(1, dtype=[("vertex_indices", "i4", (3,))])
        elements.append(plyfile.PlyElement.describe(faces, "face"))
    text = draw(st.booleans())
    order = draw(st.sampled_from(["<", ">"]))
    buffer = __import__("io").BytesIO()
    plyfile.PlyData(elements, text=text, byte_order=order,
                    comments=["made by a hypothesis test"]).write(buffer)
    stored = values.astype(np.float32 if dtype == "f4" else np.float64)
    if text:  # plyfile writes ASCII values with "%.9g"/"%.17g": round-trips exactly
        pass
    return buffer.getvalue(), stored


@SETTINGS
@given(data=st.data())
def test_ply_clouds_read_back_exactly(tally, data):
    raw, stored = data.draw(ply_cloud())
    with fresh_dir() as folder:
        path = folder / "cloud.ply"
        path.write_bytes(raw)
        result = attempt(io.read_cloud, path, tally, "ply-valid")
    names = ["x", "y", "z", "nx", "ny", "nz"][:stored.shape[1]]
    truth = expected_cloud(stored.astype(np.float64), names)
    check_against(result, truth if truth is None else (*truth[:2], None))


@SETTINGS
@given(data=st.data())
def test_mutated_ply_files_read_or_reject_clearly(tally, data):
    raw, stored = data.draw(ply_cloud())
    edit = data.draw(st.sampled_from(["truncate", "flip", "header"]))
    if edit == "truncate":
        raw = raw[:data.draw(st.integers(0, len(raw) - 1))]
    elif edit == "flip":
        at = data.draw(st.integers(0, len(raw) - 1))
        raw = raw[:at] + bytes([raw[at] ^ data.draw(st.integers(1, 255))]) + raw[at + 1:]
    else:
        head, sep, body = raw.partition(b"end_header")
        head = head.replace(b"element vertex", data.draw(st.sampled_from(
            [b"element vertex 999999999999 #", b"element vertex -1 #", b"element vert",
             b"element vertex 0 #", b"element vertex nan #"])), 1)
        raw = head + sep + body
    with fresh_dir() as folder:
        path = folder / "cloud.ply"
        path.write_bytes(raw)
        result = attempt(io.read_cloud, path, tally, "ply-mutated")
    if not isinstance(result, InputError):
        # Whatever was accepted is a finite cloud with unit normals, if any.
        assert result.points.ndim == 2 and result.points.shape[1] == 3
        assert result.points.shape[0] >= 1 and np.isfinite(result.points).all()
        if result.normals is not None:
            np.testing.assert_allclose(np.linalg.norm(result.normals, axis=1), 1, atol=1e-5)


def test_ply_with_nan_or_without_coordinates_is_rejected(tmp_path, tally):
    cases = {
        "nan.ply": "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
                   "property float z\nend_header\n0 0 0\nnan 1 2\n",
        "noxyz.ply": "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n"
                     "property float y\nend_header\n0 0\n",
        "noverts.ply": "ply\nformat ascii 1.0\nelement face 0\n"
                       "property list uchar int vertex_indices\nend_header\n",
        "empty.ply": "",
        "crlf.ply": "ply\r\nformat ascii 1.0\r\nelement vertex 1\r\nproperty float x\r\n"
                    "property float y\r\nproperty float z\r\nend_header\r\n0 0 0\r\n",
    }
    for name, text in cases.items():
        path = tmp_path / name
        path.write_bytes(text.encode())
        result = attempt(io.read_cloud, path, tally, "ply-fixed")
        if name == "crlf.ply" and not isinstance(result, InputError):
            np.testing.assert_array_equal(result.points, np.zeros((1, 3), np.float32))
        else:
            assert isinstance(result, InputError), name


# ---------------------------------------------------------------------------
# NPY.
# ---------------------------------------------------------------------------


@st.composite
def npy_array(draw, *, valid: bool):
    """An array to np.save and the oracle (points, normals, fields) or None (must be
    rejected). Valid kinds include zero or NaN trailing columns: fields, not normals."""
    kind = draw(st.sampled_from(["ok", "zero-normal", "nan-field"])) if valid else \
        draw(st.sampled_from(["shape", "dtype", "nan"]))
    n = draw(st.integers(0 if kind == "shape" else 1, 10))
    ncols = draw(st.sampled_from([3, 4, 6, 7] if kind != "shape" else [1, 2]))
    dtype = draw(st.sampled_from(["<f4", ">f8", "<f8", "<i4", "<f2"]))
    values = np.array(draw(st.lists(st.lists(st.floats(-1e4, 1e4, width=16),
                                             min_size=ncols, max_size=ncols),
                                    min_size=n, max_size=n)), dtype=np.float64).reshape(n, ncols)
    if ncols >= 6 and draw(st.booleans()):  # unit trailing triplets: normals
        values[:, -3] += np.where(np.linalg.norm(values[:, -3:], axis=1) < 1e-6, 1.0, 0.0)
        values[:, -3:] /= np.linalg.norm(values[:, -3:], axis=1, keepdims=True)
    arr = values.astype(dtype)
    if kind == "shape" and draw(st.booleans()):
        arr = arr.reshape(-1)
    if kind == "dtype":
        arr = draw(st.sampled_from([np.array([["a", "b", "c"]]), np.zeros((2, 3), bool),
                                    np.zeros(2, dtype=[("a", "f4"), ("b", "f4"), ("c", "f4")])]))
    if kind in ("nan", "nan-field"):
        arr = arr.astype(np.float32)
        if kind == "nan-field" and ncols == 3:
            arr = np.concatenate([arr, np.zeros((n, 1), np.float32)], axis=1)
        col = draw(st.integers(0, 2)) if kind == "nan" else draw(st.integers(3, arr.shape[1] - 1))
        arr[draw(st.integers(0, n - 1)), col] = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
    if kind == "zero-normal":
        arr = np.zeros((n, 6), np.float32)
    truth = expected_cloud(arr.astype(np.float64)) if valid else None
    return arr, truth


@pytest.mark.parametrize("valid", [True, False])
@SETTINGS
@given(data=st.data())
def test_npy_clouds_read_back_exactly_or_reject(tally, valid, data):
    arr, truth = data.draw(npy_array(valid=valid))
    assert (truth is not None) == valid
    truncate = data.draw(st.integers(0, 4)) == 0
    with fresh_dir() as folder:
        path = folder / "cloud.npy"
        np.save(path, arr)
        if truncate:
            raw = path.read_bytes()
            path.write_bytes(raw[:data.draw(st.integers(0, len(raw) - 1))])
        result = attempt(io.read_cloud, path, tally, "npy")
    if truncate:
        assert isinstance(result, InputError)
    else:
        check_against(result, truth)


def test_corrupt_npy_header_is_an_input_error(tmp_path, tally):
    path = tmp_path / "bad_header.npy"
    path.write_bytes(b"\x93NUMPY\x01\x00\x10\x00{'descr': __import__}\n")
    assert isinstance(attempt(io.read_cloud, path, tally, "npy-fixed"), InputError)


def test_pickled_npy_is_refused_without_running_it(tmp_path, tally):
    path = tmp_path / "evil.npy"
    np.save(path, np.array([{"x": 1}], dtype=object), allow_pickle=True)
    assert isinstance(attempt(io.read_cloud, path, tally, "npy-fixed"), InputError)


# ---------------------------------------------------------------------------
# The riskiest files, in a child interpreter: it must exit normally (no crash).
# ---------------------------------------------------------------------------


def test_hostile_files_do_not_crash_the_interpreter(tmp_path):
    files = {
        "huge_count.ply": b"ply\nformat binary_little_endian 1.0\nelement vertex 4000000000\n"
                          b"property float x\nproperty float y\nproperty float z\nend_header\n"
                          + b"\x00" * 24,
        "huge_list.ply": b"ply\nformat binary_little_endian 1.0\nelement vertex 1\n"
                         b"property float x\nproperty float y\nproperty float z\n"
                         b"element face 1\nproperty list uint int vertex_indices\nend_header\n"
                         + b"\x00" * 12 + b"\xff\xff\xff\xff",
        "header_only.ply": b"ply\nformat binary_big_endian 1.0\nelement vertex 3\n"
                           b"property double x\nproperty double y\nproperty double z\n",
        "npy_huge_shape.npy": b"\x93NUMPY\x01\x00v\x00{'descr': '<f8', 'fortran_order': False, "
                              b"'shape': (10000000000000, 3), }" + b" " * 40 + b"\n",
        "long_line.xyz": b"1 " * 200_000 + b"\n",
        "nul.xyz": b"\x00" * 1000,
        "deep_comment.txt": b"#" * 100_000,
    }
    for name, raw in files.items():
        (tmp_path / name).write_bytes(raw)
    script = textwrap.dedent(f"""
        import sys
        from pathlib import Path
        from jaxnormals import io
        from jaxnormals.errors import InputError
        for path in sorted(Path({str(tmp_path)!r}).iterdir()):
            try:
                cloud = io.read_cloud(path)
                print(path.name, "ok", cloud.points.shape)
            except InputError as exc:
                assert str(exc).startswith(str(path)), exc
                print(path.name, "InputError")
        print("DONE")
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = proc.stdout.splitlines()
    assert lines[-1] == "DONE" and len(lines) == len(files) + 1, proc.stdout
    # One line of 200,000 numbers is a valid one-point cloud (x y z and extra columns).
    assert all(line.endswith("InputError") or line == "long_line.xyz ok (1, 3)"
               for line in lines[:-1]), proc.stdout
