"""Reading and writing user clouds by extension: PLY, text, NPY, PCD, LAS/LAZ, E57.

    cloud = read_cloud("scan.laz")                           # everything the file holds
    save_cloud("out.laz", dataclasses.replace(cloud, normals=normals))   # input + normals
    write_cloud("out.ply", points, normals)                  # arrays only
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from jaxnormals.errors import InputError
from jaxnormals.io.atomic import atomic_write
from jaxnormals.io.checks import check_array
from jaxnormals.io.cloud import Cloud, check_normals_mode
from jaxnormals.io.npy import npy_bytes, read_npy
from jaxnormals.io.pcd import PCD_EXTENSIONS, PcdLayout, pcd_bytes, read_pcd
from jaxnormals.io.ply import ply_bytes, read_ply
from jaxnormals.io.scans import (
    E57_EXTENSIONS,
    LAS_EXTENSIONS,
    las_bytes,
    read_e57,
    read_las,
    require,
)
from jaxnormals.io.text import TEXT_EXTENSIONS, may_be_cloud, read_text, text_bytes

__all__ = ["CLOUD_EXTENSIONS", "COLUMN_EXTENSIONS", "OUTPUT_EXTENSIONS", "check_extension",
           "holes", "not_a_cloud", "read_cloud", "save_cloud", "with_normals", "write_cloud"]

CLOUD_EXTENSIONS = (".ply", *TEXT_EXTENSIONS, ".npy", *PCD_EXTENSIONS, *LAS_EXTENSIONS,
                    *E57_EXTENSIONS)
OUTPUT_EXTENSIONS = (".ply", *TEXT_EXTENSIONS, ".npy", *PCD_EXTENSIONS, *LAS_EXTENSIONS)
# The formats whose columns `columns=` / --columns names.
COLUMN_EXTENSIONS = (*TEXT_EXTENSIONS, ".npy")


def check_extension(path: Path, *, output: bool = False) -> str:
    """The lower-case extension of `path` if it is a cloud format (one that can be written,
    with `output`); else an InputError listing the supported ones. Checks that the optional
    package a LAS/LAZ/E57 file needs is installed."""
    ext = path.suffix.lower()
    known = OUTPUT_EXTENSIONS if output else CLOUD_EXTENSIONS
    if ext not in known:
        if output and ext in E57_EXTENSIONS:
            raise InputError("writing .e57 is not supported (pye57 writes neither normals nor "
                             "double-precision coordinates); write .ply, .las or .xyz",
                             path=path)
        kind = "output " if output else ""
        raise InputError(f"unsupported {kind}extension {path.suffix!r}; supported: "
                         f"{', '.join(known)}", path=path)
    if ext in LAS_EXTENSIONS + E57_EXTENSIONS:
        require(ext, path)
    return ext


def holes(cloud: Cloud) -> int:
    """How many records of the file `cloud` was read from have no coordinates (a PCD's NaN
    points: left out of ``cloud.points``; a PCD output writes them back as read, with NaN
    normals, other formats hold ``cloud.points`` only); 0 for every other cloud."""
    layout = cloud.layout
    if isinstance(layout, PcdLayout) and layout.valid is not None:
        return int(np.count_nonzero(~layout.valid))
    return 0


def not_a_cloud(path: Path) -> str | None:
    """Why a file met in a folder is not a point cloud (its extension; or a text file none
    of whose lines holds three numbers or an x y z header: a note, a list of names), or
    None where it may be one (reading it then says whether it is a valid one)."""
    ext = path.suffix.lower()
    if ext not in CLOUD_EXTENSIONS:
        return f"not a point cloud file (extension '{path.suffix or '(none)'}')"
    if ext in TEXT_EXTENSIONS and not may_be_cloud(path):
        return "not a point cloud file (text with no line of three numbers nor an x y z header)"
    return None


def read_cloud(path: str | os.PathLike, *, columns: Sequence[str] | None = None,
               normals: str = "keep") -> Cloud:
    """Reads a point cloud file, everything it holds (see `Cloud`).

    Formats by extension: ``.ply`` (ASCII or binary), ``.xyz .pts .txt .csv`` (one point per
    line, whitespace, comma or semicolon separated, optional header line, '#' comments),
    ``.npy`` ((N, C) array, or a structured array with named fields), ``.pcd`` (PCL: ASCII,
    binary, binary_compressed), ``.las .laz`` and ``.e57`` (with ``pip install -e
    '.[las]'``). The columns of text and ``.npy`` files follow
    `jaxnormals.io.cloud.assign_columns`.

    Args:
      path: the file.
      columns: text and ``.npy`` only: the name of every column (``x``, ``y``, ``z``
        required; ``nx ny nz`` mark normals; other names are fields), overriding a header.
      normals: what the file's normals are read for: ``"keep"`` (they are checked: a NaN,
        infinite or zero-length normal is an error naming its column and row) or
        ``"replace"`` (the caller replaces them, e.g. with predicted ones: any value is
        accepted, the cloud's normals are None and a writer of the same format puts the new
        normals in their columns).
    Returns:
      Cloud named by the file stem: points (N, 3) float64 (float32 from a float32
      PLY/NPY/PCD), normals (N, 3) float32 unit or None, fields, sensors (E57 scan poses, a
      PCD VIEWPOINT) and the layout `save_cloud` reuses.
    Raises:
      InputError: unknown extension (listing the supported ones), missing optional package,
        missing/malformed file, NaN/inf coordinates, NaN or zero-length normals to be kept,
        `columns` for another format or of the wrong length, an unknown `normals`.
    """
    path = Path(path)
    check_normals_mode(normals)
    ext = check_extension(path)
    if columns is not None and ext not in COLUMN_EXTENSIONS:
        raise InputError(f"column names apply to {', '.join(COLUMN_EXTENSIONS)} files, "
                         f"not {ext}", path=path)
    if ext == ".ply":
        return read_ply(path, normals=normals)
    if ext == ".npy":
        return read_npy(path, columns=columns, normals=normals)
    if ext in PCD_EXTENSIONS:
        return read_pcd(path, normals=normals)
    if ext in LAS_EXTENSIONS:
        return read_las(path, normals=normals)
    if ext in E57_EXTENSIONS:
        return read_e57(path)
    return read_text(path, ext, columns=columns, normals=normals)


def save_cloud(path: str | os.PathLike, cloud: Cloud, *, make_parents: bool = False) -> None:
    """Writes a cloud atomically (temporary file in the same folder, then os.replace).

    A cloud read from a file of the same format (and as many points) is written as that
    file plus its normals: every PLY property, element and comment; every text line's
    characters (the normal columns appended or replaced; with changed points or fields,
    every column in its order with the input's delimiter and header); every field of a
    structured ``.npy`` or a PCD; every LAS dimension, VLR and the header fields a
    prediction does not change. Numbers keep their dtype and every digit (new text:
    ``%r`` for float64, ``%.9g`` for float32). Otherwise the format's plain layout: x y z
    [fields] nx ny nz, an (N, k) field as ``name[0]`` ... where the format has scalar
    columns only.

    Args:
      path: destination; its extension picks the format (its folder must exist).
      cloud: the cloud; points (N, 3) finite, normals (N, 3) or None, fields (N,) or (N, k)
        each, sensors (S, 3) and sensor_index (N,) or None.
      make_parents: create the missing folders of `path`.
    Raises:
      InputError: unknown extension, bad array shapes/values, LAS/LAZ output of a cloud
        not read from LAS/LAZ, or an unwritable destination.
    """
    path = Path(path)
    ext = check_extension(path, output=True)
    points = check_array(cloud.points, (3,), "points")
    check_array(cloud.normals, (3,), "normals", points.shape[0])
    for name, values in cloud.fields.items():
        values = np.asarray(values)
        if values.ndim not in (1, 2) or values.shape[0] != points.shape[0]:
            raise InputError(f"field {name!r}: expected shape ({points.shape[0]},) or "
                             f"({points.shape[0]}, k), got {values.shape}", path=path)
    _check_sensors(cloud, path)
    try:
        if ext == ".ply":
            data = ply_bytes(cloud)
        elif ext == ".npy":
            data = npy_bytes(cloud)
        elif ext in PCD_EXTENSIONS:
            data = pcd_bytes(cloud)
        elif ext in LAS_EXTENSIONS:
            data = las_bytes(cloud, ext)
        else:
            data = text_bytes(cloud, ext)
    except InputError as exc:
        raise InputError(exc.problem, path=path) from None
    atomic_write(path, data, make_parents=make_parents)


def write_cloud(path: str | os.PathLike, points: np.ndarray,
                normals: np.ndarray | None = None) -> None:
    """Writes arrays as a cloud file (see `save_cloud`): x y z [nx ny nz].

    Args:
      path: destination; its extension picks the format.
      points: (N, 3) coordinates (their float dtype is kept).
      normals: (N, 3) normals or None.
    """
    save_cloud(path, Cloud(Path(path).stem, np.asarray(points),
                           None if normals is None else np.asarray(normals)))


def with_normals(cloud: Cloud, normals: np.ndarray) -> Cloud:
    """`cloud` with its normals replaced by `normals` ((N, 3), stored as float32); every
    other attribute (fields, layout, sensors, sensor_index) carried along."""
    return dataclasses.replace(cloud, normals=np.asarray(normals, dtype=np.float32))


def _check_sensors(cloud: Cloud, path: Path) -> None:
    """Raises an InputError unless sensors are (S, 3) finite and sensor_index (N,) in
    [0, S), or None."""
    if cloud.sensors is None:
        if cloud.sensor_index is not None:
            raise InputError("sensor_index without sensors", path=path)
        return
    sensors = np.asarray(cloud.sensors)
    if sensors.ndim != 2 or sensors.shape[1] != 3 or not len(sensors) \
            or not np.isfinite(sensors).all():
        raise InputError(f"sensors: expected finite (S, 3) positions, got shape "
                         f"{sensors.shape}", path=path)
    if cloud.sensor_index is not None:
        index = np.asarray(cloud.sensor_index)
        if index.shape != (len(cloud.points),) or index.dtype.kind not in "iu" \
                or (index.size and (index.min() < 0 or index.max() >= len(sensors))):
            raise InputError(f"sensor_index: expected ({len(cloud.points)},) integers in "
                             f"[0, {len(sensors)})", path=path)
