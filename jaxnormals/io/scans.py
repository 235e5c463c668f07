"""Scanner formats, through optional packages: LAS/LAZ (laspy, lazrs) and E57 (pye57).

Install them with ``pip install 'jaxnormals[las]'``; without them these formats raise an
InputError saying so, before any work.

LAS/LAZ: coordinates are the scaled integers as float64 (exact); every other dimension
(intensity, classification, return numbers, GPS time, RGB, extra bytes) is a field. The
output of a LAS/LAZ input is that file with the normals as float32 extra-bytes dimensions
``NormalX NormalY NormalZ`` -- the names CloudCompare's LAS plugin writes and pre-selects
as normals when loading -- (or the input's own normal dimensions, overwritten); header,
VLRs, scales, offsets and every point record are kept. LAS/LAZ output needs a LAS/LAZ
input (the header, scales and offsets come from it).

E57: every scan, in the file's global frame (each scan's pose applied), float64, with
``intensity`` and ``red green blue`` when every scan has them. Read only: pye57 writes
neither normals nor double-precision coordinates, so an E57 input is written to another
format (``.ply`` by default).
"""

from __future__ import annotations

import copy
import dataclasses
import io
from pathlib import Path
from types import ModuleType

import numpy as np

from jaxnormals.errors import InputError
from jaxnormals.io.cloud import Cloud, Columns, cloud_from_table, normal_triplet

__all__ = ["E57_EXTENSIONS", "EXTRA", "LAS_EXTENSIONS", "LasLayout", "las_bytes", "read_e57",
           "read_las", "require"]

LAS_EXTENSIONS = (".las", ".laz")
E57_EXTENSIONS = (".e57",)
EXTRA = "pip install 'jaxnormals[las]'"
LAS_NORMAL_NAMES = ("NormalX", "NormalY", "NormalZ")


@dataclasses.dataclass(frozen=True)
class LasLayout:
    """The LAS data a cloud was read from (header and point records)."""

    las: object


def require(ext: str, path: Path | str | None = None) -> ModuleType:
    """The module that reads `ext` files (laspy or pye57), or an InputError naming the extra.

    Args:
      ext: ``.las``, ``.laz`` or ``.e57``.
      path: the file, for the message.
    """
    try:
        if ext in LAS_EXTENSIONS:
            import laspy

            if ext == ".laz" and not laspy.LazBackend.detect_available():
                raise InputError(f"{ext} files need a LAZ backend (lazrs): {EXTRA}", path=path)
            return laspy
        import pye57

        return pye57
    except ImportError:
        package = "laspy" if ext in LAS_EXTENSIONS else "pye57"
        raise InputError(f"{ext} files need the optional package {package}: {EXTRA}",
                         path=path) from None


def _finish(path: Path, points: np.ndarray, normals: np.ndarray | None,
            fields: dict[str, np.ndarray], layout: object) -> Cloud:
    """A Cloud from float64 points (N, 3), raw normals or None, and fields; checked."""
    if points.shape[0] == 0:
        raise InputError("the file holds no points", path=path)
    values = points if normals is None else np.concatenate([points, normals], axis=1)
    columns = Columns(("x", "y", "z", "nx", "ny", "nz")[:values.shape[1]], (0, 1, 2),
                      None if normals is None else (3, 4, 5), True)
    cloud = cloud_from_table(path, values, None, columns, dtype=np.dtype(np.float64),
                             layout=layout)
    return dataclasses.replace(cloud, fields=fields)


def read_las(path: Path) -> Cloud:
    """Reads a LAS or LAZ file (see the module docstring).

    Raises:
      InputError: laspy (or, for LAZ, lazrs) missing, a malformed file, no points, NaN/inf
        coordinates, NaN or zero-length normal dimensions.
    """
    laspy = require(path.suffix.lower(), path)
    try:
        las = laspy.read(path)
    except FileNotFoundError:
        raise InputError("file not found", path=path) from None
    except (laspy.errors.LaspyException, OSError, ValueError, EOFError) as exc:
        raise InputError(f"malformed LAS file ({exc})", path=path) from None
    names = [n for n in las.point_format.dimension_names if n not in ("X", "Y", "Z")]
    found = normal_triplet(names)
    normal_names = () if found is None else tuple(names[i] for i in found)
    points = np.stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)], axis=1)
    normals = None if found is None else \
        np.stack([np.asarray(las[n], dtype=np.float64) for n in normal_names], axis=1)
    fields = {n: np.array(las[n]) for n in names if n not in normal_names}
    return _finish(path, points.astype(np.float64), normals, fields, LasLayout(las))


def las_bytes(cloud: Cloud, ext: str) -> bytes:
    """The LAS/LAZ file of `cloud` (read from a LAS/LAZ of as many points): see the module
    docstring. Changed coordinates or fields are written too (coordinates re-quantised to
    the input's scales)."""
    laspy = require(ext)
    layout = cloud.layout
    n = len(cloud.points)
    if not isinstance(layout, LasLayout) or len(layout.las.points) != n:
        raise InputError("LAS/LAZ output needs a LAS/LAZ input of as many points (its header, "
                         "scales and offsets are reused); write .ply, .xyz or .npy instead")
    src = layout.las
    out = laspy.LasData(copy.deepcopy(src.header), points=src.points.copy())  # scale-aware
    pts = np.asarray(cloud.points, dtype=np.float64)
    for axis, name in enumerate("xyz"):  # the scaled coordinates are attributes, not keys
        if not np.array_equal(np.asarray(getattr(src, name)), pts[:, axis]):
            setattr(out, name, pts[:, axis])
    dims = list(src.point_format.dimension_names)
    for name, values in cloud.fields.items():
        if name in dims and not np.array_equal(np.asarray(src[name]), values):
            out[name] = values
    if cloud.normals is not None:
        names = [n for n in dims if n not in ("X", "Y", "Z")]
        found = normal_triplet(names)
        if found is None:
            normal_names = LAS_NORMAL_NAMES
            out.add_extra_dims([laspy.ExtraBytesParams(name, "f4", description=f"normal {c}")
                                for name, c in zip(normal_names, "xyz", strict=True)])
        else:
            normal_names = tuple(names[i] for i in found)
        for name, values in zip(normal_names, np.asarray(cloud.normals).T, strict=True):
            out[name] = values
    buffer = io.BytesIO()
    out.write(buffer, do_compress=ext == ".laz")
    return buffer.getvalue()


def read_e57(path: Path) -> Cloud:
    """Reads every scan of an E57 file (see the module docstring).

    Raises:
      InputError: pye57 missing, a malformed file, no points, NaN/inf coordinates.
    """
    pye57 = require(".e57", path)
    if not path.is_file():
        raise InputError("file not found", path=path)
    try:
        e57 = pye57.E57(str(path))
        scans = [e57.read_scan(i, intensity=True, colors=True, ignore_missing_fields=True)
                 for i in range(e57.scan_count)]
        e57.close()
    except Exception as exc:  # libE57's E57Exception and pye57's ValueErrors
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise InputError(f"malformed E57 file ({first})", path=path) from None
    if not scans:
        raise InputError("the E57 file holds no scans", path=path)
    points = np.concatenate([np.stack([s["cartesianX"], s["cartesianY"], s["cartesianZ"]],
                                      axis=1) for s in scans]).astype(np.float64)
    fields = {}
    for key, name in (("intensity", "intensity"), ("colorRed", "red"),
                      ("colorGreen", "green"), ("colorBlue", "blue")):
        if all(key in s for s in scans):
            fields[name] = np.concatenate([s[key] for s in scans])
    return _finish(path, points, None, fields, None)
