"""Scanner formats, through optional packages: LAS/LAZ (laspy, lazrs) and E57 (pye57).

Install them with ``pip install 'laspy[lazrs]' pye57`` (from a checkout: ``pip install -e
'.[las]'``); without them these formats raise an InputError saying so, before any work.

LAS/LAZ: coordinates are the scaled integers as float64 (exact); every other dimension
(intensity, classification, return numbers, GPS time, RGB, extra bytes) is a field, (N, k)
for a multi-element extra-bytes dimension. The output of a LAS/LAZ input is that file with
the normals as float32 extra-bytes dimensions ``NormalX NormalY NormalZ`` -- the names
CloudCompare's LAS plugin writes and pre-selects as normals when loading -- (or the input's
own normal dimensions, overwritten); VLRs, scales, offsets and every point record are kept,
and the header fields a prediction does not change are written as read: file source ID,
global encoding, GUID, system identifier, generating software, creation date (a missing
one stays missing), legacy point counts, scales, offsets and, while the coordinates are
unchanged, the bounds.
LAS/LAZ output needs a LAS/LAZ input (the header, scales and offsets come from it).

E57: every scan, in the file's global frame (each scan's pose applied), float64, with
``intensity`` and ``red green blue`` when every scan has them; `Cloud.sensors` holds each
scan's pose translation (its station), `Cloud.sensor_index` the scan of each point. Read
only: pye57 writes neither normals nor double-precision coordinates, so an E57 input is
written to another format (``.ply`` by default).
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
EXTRA = "pip install 'laspy[lazrs]' pye57 (from a checkout: pip install -e '.[las]')"
LAS_NORMAL_NAMES = ("NormalX", "NormalY", "NormalZ")


# Byte ranges of the public header (LAS 1.0-1.4) written as read: file source ID, global
# encoding and GUID; system identifier, generating software and creation day/year; the
# legacy point counts (total and by return: the points are the input's); scales and
# offsets. The bounds follow them while the coordinates are unchanged.
_KEPT_HEADER = ((4, 24), (26, 94), (107, 179))
_BOUNDS = (179, 227)


@dataclasses.dataclass(frozen=True)
class LasLayout:
    """The LAS data a cloud was read from (header and point records), and the first bytes
    of its file (the public header, as written)."""

    las: object
    header: bytes = b""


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
            fields: dict[str, np.ndarray], layout: object, *,
            normals_mode: str = "keep") -> Cloud:
    """A Cloud from float64 points (N, 3), raw normals or None, and fields; checked."""
    if points.shape[0] == 0:
        raise InputError("the file holds no points", path=path)
    values = points if normals is None else np.concatenate([points, normals], axis=1)
    columns = Columns(("x", "y", "z", "nx", "ny", "nz")[:values.shape[1]], (0, 1, 2),
                      None if normals is None else (3, 4, 5), True)
    cloud = cloud_from_table(path, values, None, columns, dtype=np.dtype(np.float64),
                             layout=layout, normals=normals_mode)
    return dataclasses.replace(cloud, fields=fields)


def read_las(path: Path, *, normals: str = "keep") -> Cloud:
    """Reads a LAS or LAZ file (see the module docstring).

    Args:
      path: the file.
      normals: ``"keep"`` (checked) or ``"replace"`` (read for the layout only; the cloud's
        normals are None), see `jaxnormals.io.cloud.NORMALS_MODES`.
    Raises:
      InputError: laspy (or, for LAZ, lazrs) missing, a malformed file, no points, NaN/inf
        coordinates, NaN or zero-length normal dimensions to be kept.
    """
    laspy = require(path.suffix.lower(), path)
    try:
        las = laspy.read(path)
        with open(path, "rb") as f:
            header = f.read(_BOUNDS[1])
    except FileNotFoundError:
        raise InputError("file not found", path=path) from None
    except (laspy.errors.LaspyException, OSError, ValueError, EOFError) as exc:
        raise InputError(f"malformed LAS file ({exc})", path=path) from None
    names = [n for n in las.point_format.dimension_names if n not in ("X", "Y", "Z")]
    found = normal_triplet(names)
    normal_names = () if found is None else tuple(names[i] for i in found)
    points = np.stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)], axis=1)
    nrm = None if found is None else \
        np.stack([np.asarray(las[n], dtype=np.float64) for n in normal_names], axis=1)
    fields = {n: np.array(las[n]) for n in names if n not in normal_names}
    return _finish(path, points.astype(np.float64), nrm, fields,
                   LasLayout(las, header), normals_mode=normals)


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
    moved = False
    for axis, name in enumerate("xyz"):  # the scaled coordinates are attributes, not keys
        if not np.array_equal(np.asarray(getattr(src, name)), pts[:, axis]):
            setattr(out, name, pts[:, axis])
            moved = True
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
    return _kept_header(buffer.getvalue(), layout.header, bounds=not moved)


def _kept_header(data: bytes, header: bytes, *, bounds: bool) -> bytes:
    """`data` (a LAS/LAZ file laspy wrote) with the header fields of `header` (the input's
    first bytes) that laspy rewrites put back: see `_KEPT_HEADER`; the bounds with `bounds`."""
    if len(header) < _BOUNDS[1] or len(data) < _BOUNDS[1]:
        return data
    out = bytearray(data)
    for start, stop in _KEPT_HEADER + ((_BOUNDS,) if bounds else ()):
        out[start:stop] = header[start:stop]
    return bytes(out)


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
        stations = [np.asarray(e57.get_header(i).translation, dtype=np.float64).reshape(3)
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
    cloud = _finish(path, points, None, fields, None)
    counts = [len(s["cartesianX"]) for s in scans]
    index = None if len(scans) == 1 else \
        np.repeat(np.arange(len(scans), dtype=np.int32), counts)
    return dataclasses.replace(cloud, sensors=np.stack(stations), sensor_index=index)
