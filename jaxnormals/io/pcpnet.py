"""The PCPNet dataset layout: ``.xyz .normals .curv .pidx`` text files, list files, caches."""

from __future__ import annotations

import contextlib
import dataclasses
import io
import os
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

from jaxnormals.errors import InputError
from jaxnormals.io.atomic import atomic_write, read_bytes
from jaxnormals.io.checks import NOT_REPRESENTABLE, check_array, representable, unit
from jaxnormals.io.table import Table, format_rows, parse_table

__all__ = ["PCPNetShape", "read_pcpnet_cloud", "read_shape_list", "write_pcpnet_cloud",
           "write_shape_list"]

_CACHE_SUFFIX = ".cache.npz"
_CACHE_VERSION = 1


@dataclasses.dataclass(frozen=True)
class PCPNetShape:
    """One point cloud, as read from disk.

    Attributes:
      name: shape name (the file stem, e.g. ``bunny100k_noise_white_1.00e-02``).
      points: (N, 3) float32 coordinates, in the file's units.
      normals: (N, 3) float32 unit normals, or None when the file has none.
      curvatures: (N, 2) float32 principal curvatures, or None.
      pidx: (M,) int64 indices of the evaluated points (0-based), or None.
    """

    name: str
    points: np.ndarray
    normals: np.ndarray | None = None
    curvatures: np.ndarray | None = None
    pidx: np.ndarray | None = None


def _cache_path(path: Path) -> Path:
    return path.with_name(path.name + _CACHE_SUFFIX)


def _load_cached(path: Path, stat: os.stat_result) -> Table | None:
    """Returns the cached table of `path` when the cache matches its mtime and size."""
    cache = _cache_path(path)
    try:
        with np.load(cache, allow_pickle=False) as npz:
            meta = npz["meta"]
            if (int(meta[0]) != _CACHE_VERSION or int(meta[1]) != stat.st_mtime_ns
                    or int(meta[2]) != stat.st_size):
                return None
            return Table(npz["values"], npz["lines"])
    except (OSError, KeyError, ValueError, IndexError):
        return None


def _store_cache(path: Path, stat: os.stat_result, table: Table) -> None:
    """Writes the cache beside `path` atomically; silently skipped if the folder is read-only."""
    meta = np.array([_CACHE_VERSION, stat.st_mtime_ns, stat.st_size], dtype=np.int64)
    buffer = io.BytesIO()
    np.savez(buffer, meta=meta, values=table.values, lines=table.lines)
    with contextlib.suppress(InputError):
        atomic_write(_cache_path(path), buffer.getvalue())


def _validated_table(path: Path, columns: tuple[int, ...], *, dtype: type, what: str,
                     check: Callable[[Path, Table], None] | None, cache: bool) -> Table:
    """Parses (or loads from cache) and validates one numeric file; caches only valid tables."""
    if cache:
        try:
            stat = path.stat()
        except FileNotFoundError:
            raise InputError("file not found", path=path) from None
        except OSError as exc:
            raise InputError(f"cannot read file ({exc.strerror})", path=path) from None
        table = _load_cached(path, stat)
        if table is not None and table.values.shape[1:] and table.values.shape[1] in columns:
            return table
    table = parse_table(path, columns, dtype=dtype, what=what)
    if check is not None:
        check(path, table)
    if cache:
        _store_cache(path, stat, table)
    return table


def _check_finite(path: Path, table: Table) -> None:
    """Raises InputError at the first row holding NaN, inf or a value float32 cannot hold."""
    bad = np.flatnonzero(~representable(table.values))
    if bad.size:
        raise InputError(NOT_REPRESENTABLE, path=path, line=int(table.lines[bad[0]]))


def _check_normals(path: Path, table: Table) -> None:
    """Raises InputError at the first non-finite or zero-length normal."""
    _check_finite(path, table)
    length = np.linalg.norm(table.values[:, :3], axis=1)
    bad = np.flatnonzero(length <= 1e-12)
    if bad.size:
        raise InputError("zero-length normal", path=path, line=int(table.lines[bad[0]]))


def read_pcpnet_cloud(folder: str | os.PathLike, name: str, *, cache: bool = True,
                      require_normals: bool = False) -> PCPNetShape:
    """Reads one cloud in the PCPNet text layout.

    Files: ``<folder>/<name>.xyz`` (N rows "x y z", required), ``<name>.normals`` (N rows),
    ``<name>.curv`` (N rows of 2 principal curvatures), ``<name>.pidx`` (M rows, one 0-based
    point index each); all but the ``.xyz`` are optional.

    Args:
      folder: the dataset folder.
      name: the shape name without extension, e.g. ``fandisk100k_noise_white_1.00e-02``.
      cache: reuse/write parsed arrays in ``<file>.cache.npz`` beside each source file; a cache
        is used only while the source's mtime and size are unchanged. Skipped silently if the
        folder is read-only.
      require_normals: raise if ``<name>.normals`` is missing.

    Returns:
      PCPNetShape with points (N, 3) float32, normals (N, 3) float32 unit or None,
      curvatures (N, 2) float32 or None, pidx (M,) int64 or None.

    Raises:
      InputError: naming the file (and line) for a missing/empty/malformed file, NaN/inf,
        count mismatch, zero-length normal, or a ``.pidx`` index that is not an integer in [0, N).
    """
    base = Path(folder) / name
    xyz = base.with_name(name + ".xyz")
    points = _validated_table(xyz, (3,), dtype=np.float64, what="coordinates",
                              check=_check_finite, cache=cache).values.astype(np.float32)
    n = points.shape[0]

    def matched(path: Path, table: Table, what: str) -> np.ndarray:
        if table.values.shape[0] != n:
            raise InputError(f"{table.values.shape[0]} {what} rows but {xyz} has {n} points",
                             path=path)
        return table.values

    normals = curvatures = pidx = None
    normals_path = base.with_name(name + ".normals")
    if normals_path.exists():
        table = _validated_table(normals_path, (3,), dtype=np.float64, what="normal components",
                                 check=_check_normals, cache=cache)
        normals = unit(matched(normals_path, table, "normal"))
    elif require_normals:
        raise InputError(f"file not found (ground-truth normals of {xyz.name} are required)",
                         path=normals_path)
    curv_path = base.with_name(name + ".curv")
    if curv_path.exists():
        table = _validated_table(curv_path, (2,), dtype=np.float64, what="curvatures",
                                 check=_check_finite, cache=cache)
        curvatures = matched(curv_path, table, "curvature").astype(np.float32)
    pidx_path = base.with_name(name + ".pidx")
    if pidx_path.exists():
        table = _validated_table(pidx_path, (1,), dtype=np.int64, what="indices",
                                 check=None, cache=cache)
        pidx = table.values[:, 0].astype(np.int64)
        bad = np.flatnonzero((pidx < 0) | (pidx >= n))
        if bad.size:
            raise InputError(f"index {int(pidx[bad[0]])} out of range [0, {n}) "
                             f"({xyz.name} has {n} points)", path=pidx_path,
                             line=int(table.lines[bad[0]]))
    return PCPNetShape(name=name, points=points, normals=normals, curvatures=curvatures,
                      pidx=pidx)


def write_pcpnet_cloud(folder: str | os.PathLike, cloud: PCPNetShape) -> None:
    """Writes a cloud in the PCPNet text layout (``.xyz``, and ``.normals``/``.curv``/``.pidx``
    when present) into `folder` (created if needed), each file atomically, '%.6f' precision.

    Args:
      folder: destination folder.
      cloud: PCPNetShape; points (N, 3), normals (N, 3) or None, curvatures (N, 2) or None,
        pidx (M,) integers in [0, N) or None.

    Raises:
      InputError: bad shapes/values in `cloud`, or an unwritable folder.
    """
    folder = Path(folder)
    points = check_array(cloud.points, (3,), "points")
    n = points.shape[0]
    normals = check_array(cloud.normals, (3,), "normals", n)
    curvatures = check_array(cloud.curvatures, (2,), "curvatures", n)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create folder ({exc.strerror})", path=folder) from None
    files = [(".xyz", points, "%.6f"), (".normals", normals, "%.6f"),
             (".curv", curvatures, "%.6f")]
    if cloud.pidx is not None:
        pidx = np.asarray(cloud.pidx)
        if pidx.ndim != 1 or not np.issubdtype(pidx.dtype, np.integer):
            raise InputError(f"pidx: expected a 1-D integer array, got {pidx.dtype} {pidx.shape}")
        if pidx.size and (pidx.min() < 0 or pidx.max() >= n):
            raise InputError(f"pidx: indices must lie in [0, {n})")
        files.append((".pidx", pidx.astype(np.int64), "%d"))
    for ext, values, fmt in files:
        if values is None:
            continue
        path = folder / (cloud.name + ext)
        columns = [values] if values.ndim == 1 else list(values.T)
        atomic_write(path, format_rows(columns, [fmt] * len(columns)))
        with contextlib.suppress(OSError):
            _cache_path(path).unlink()


def read_shape_list(path: str | os.PathLike, *, check_exists: bool = True,
                    allow_empty: bool = False) -> list[str]:
    """Reads a PCPNet list file: one shape name (no extension) per line.

    Blank lines and surrounding whitespace are ignored.

    Args:
      path: the list file; shapes are looked up relative to its folder.
      check_exists: raise if a listed shape has no ``<name>.xyz`` beside the list.
      allow_empty: return [] for a list with no names instead of raising.

    Returns:
      The shape names, in file order.

    Raises:
      InputError: missing or empty list, or (with check_exists) a listed shape that is absent,
        naming the list file and line.
    """
    path = Path(path)
    text = read_bytes(path).decode("utf-8", errors="replace")
    names, lines = [], []
    for number, line in enumerate(text.splitlines(), start=1):
        if line.strip():
            names.append(line.strip())
            lines.append(number)
    if not names and not allow_empty:
        raise InputError("empty list file (no shape names)", path=path)
    if check_exists:
        for name, number in zip(names, lines, strict=True):
            if not (path.parent / (name + ".xyz")).is_file():
                raise InputError(f"shape {name!r} is listed but {name}.xyz is not in "
                                 f"{path.parent}", path=path, line=number)
    return names


def write_shape_list(path: str | os.PathLike, names: Iterable[str]) -> None:
    """Writes a PCPNet list file (one name per line, atomically).

    Args:
      path: the list file.
      names: shape names without extension; must be non-empty strings without whitespace.

    Raises:
      InputError: a bad name or an unwritable destination.
    """
    path = Path(path)
    names = list(names)
    for name in names:
        if not isinstance(name, str) or not name or name != name.strip() or "\n" in name:
            raise InputError(f"bad shape name {name!r}", path=path)
    atomic_write(path, "".join(n + "\n" for n in names).encode("utf-8"))


