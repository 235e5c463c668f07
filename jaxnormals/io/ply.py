"""PLY clouds (ASCII or binary, through plyfile), read and written without loss.

Reading: the ``vertex`` element's x, y, z (their dtype kept: float64 stays float64) and
normals (``nx ny nz`` or ``normal_x ...``, any case); every other scalar vertex property
becomes a field. Writing a cloud read from a PLY gives the input back with the normals
set (replaced in place, or added as float ``nx ny nz``): every vertex property (lists
too), every other element (faces, edges, ...), the comments, obj_info, ASCII/binary and
byte order. Other clouds are written binary little-endian, x y z [fields] nx ny nz.
"""

from __future__ import annotations

import dataclasses
import io
import re
from pathlib import Path
from struct import error as struct_error

import numpy as np
import plyfile

from jaxnormals.errors import InputError
from jaxnormals.io.cloud import (
    DEFAULT_NORMAL_NAMES,
    Cloud,
    Columns,
    cloud_from_table,
    flat_fields,
    normal_triplet,
)

__all__ = ["PlyLayout", "ply_bytes", "read_ply"]

# numpy dtypes PLY can store, and what the others become.
_PLY_KINDS = {"i1", "u1", "i2", "u2", "i4", "u4", "f4", "f8"}
_COLOURS = {"red", "green", "blue", "alpha", "r", "g", "b", "a"}


@dataclasses.dataclass(frozen=True)
class PlyLayout:
    """The PLY file a cloud was read from (its vertex element gives the property order)."""

    ply: plyfile.PlyData


_HEADER_END = re.compile(rb"^end_header[ \t]*\r?\n", re.MULTILINE)
_LOOSE_HEADER = re.compile(rb"[ \t]+(?=\r?\n)")


def _source(path: Path) -> str | io.BytesIO:
    """What plyfile reads: the path, or the file with its header lines' trailing spaces and
    tabs removed (``ply `` with a trailing space, which plyfile refuses), the data untouched."""
    with open(path, "rb") as f:
        head = f.read(65536)
        end = _HEADER_END.search(head)
        if end is None or not _LOOSE_HEADER.search(head, 0, end.end()):
            return str(path)
        rest = f.read()
    clean = _LOOSE_HEADER.sub(b"", head[:end.end()])
    return io.BytesIO(clean + head[end.end():] + rest)


def read_ply(path: Path, *, normals: str = "keep") -> Cloud:
    """Reads a PLY cloud (see the module docstring).

    Args:
      path: the file.
      normals: ``"keep"`` (checked) or ``"replace"`` (read for the layout only; the cloud's
        normals are None), see `jaxnormals.io.cloud.NORMALS_MODES`.
    Returns:
      Cloud with points in the x/y/z dtype (float32 or float64; integer coordinates become
      float64), float32 unit normals or None, the other scalar vertex properties as fields.
    Raises:
      InputError: malformed file, no vertex element or no vertices, no x/y/z, NaN/inf
        coordinates (naming the 0-based point), NaN or zero-length normals to be kept.
    """
    try:
        ply = plyfile.PlyData.read(_source(path))
    except FileNotFoundError:
        raise InputError("file not found", path=path) from None
    except (plyfile.PlyParseError, plyfile.PlyHeaderParseError, ValueError, EOFError,
            struct_error, OSError) as exc:
        raise InputError(f"malformed PLY file ({exc})", path=path) from None
    if "vertex" not in ply:
        raise InputError("PLY file has no 'vertex' element", path=path)
    vertex = ply["vertex"]
    data = vertex.data
    scalars = [p.name for p in vertex.properties if not isinstance(p, plyfile.PlyListProperty)]
    if not {"x", "y", "z"} <= set(scalars):
        raise InputError(f"PLY vertex element lacks x/y/z properties (has "
                         f"{', '.join(p.name for p in vertex.properties)})", path=path)
    if len(data) == 0:
        raise InputError("PLY file has no vertices", path=path)
    found = normal_triplet(scalars)
    roles = ["x", "y", "z"] + ([] if found is None else [scalars[i] for i in found])
    values = np.stack([np.asarray(data[name], dtype=np.float64) for name in roles], axis=1)
    dtype = np.result_type(*(data.dtype[c] for c in ("x", "y", "z")), np.float32)
    columns = Columns(tuple(roles), (0, 1, 2), None if found is None else (3, 4, 5), True)
    cloud = cloud_from_table(path, values, None, columns, dtype=dtype, layout=PlyLayout(ply),
                             normals=normals)
    fields = {name: _native(data[name]) for name in scalars if name not in roles}
    return dataclasses.replace(cloud, fields=fields)


def _native(values: np.ndarray) -> np.ndarray:
    """A copy of a PLY column in native byte order, its dtype otherwise kept."""
    values = np.asarray(values)
    return values.astype(values.dtype.newbyteorder("="))


def _ply_dtype(name: str, values: np.ndarray) -> str:
    """The PLY property type of a new column: its own when PLY has it, else the nearest.

    Integer-valued colour columns in [0, 255] (e.g. from text) become uchar, as viewers
    expect; other integers too wide for PLY become int/uint or double.
    """
    values = np.asarray(values)
    code = values.dtype.str[1:]
    if code in _PLY_KINDS and not (values.dtype.kind == "f" and name.lower() in _COLOURS):
        return code
    if values.dtype == np.bool_:
        return "u1"
    if values.dtype.kind == "f":
        whole = values.size and bool(np.all(values == np.round(values)))
        if name.lower() in _COLOURS and whole and values.min() >= 0 and values.max() <= 255:
            return "u1"
        return "f4" if values.dtype.itemsize <= 4 else "f8"
    info = np.iinfo(np.int32 if values.dtype.kind == "i" else np.uint32)
    if values.size == 0 or (values.min() >= info.min and values.max() <= info.max):
        return "i4" if values.dtype.kind == "i" else "u4"
    return "f8"


def ply_bytes(cloud: Cloud) -> bytes:
    """The PLY file of `cloud`: its input with the normals set when read from a PLY of as
    many vertices (see the module docstring), else a new binary little-endian file."""
    pts = np.asarray(cloud.points)
    n = pts.shape[0]
    layout = cloud.layout if isinstance(cloud.layout, PlyLayout) else None
    if layout is not None and len(layout.ply["vertex"].data) != n:
        layout = None
    base = None if layout is None else layout.ply["vertex"]
    props = [] if base is None else list(base.properties)
    scalars = [p.name for p in props if not isinstance(p, plyfile.PlyListProperty)]
    normal_names = DEFAULT_NORMAL_NAMES
    if base is not None and (found := normal_triplet(scalars)) is not None:
        normal_names = tuple(scalars[i] for i in found)
    values = {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2], **flat_fields(cloud.fields)}
    if cloud.normals is not None:
        values.update(zip(normal_names, np.asarray(cloud.normals).T, strict=True))
    known = {p.name for p in props}
    dtype = [] if base is None else [(p.name, base.data.dtype[p.name]) for p in props]
    for name, column in values.items():
        if name not in known:
            kind = "f4" if name in normal_names else _ply_dtype(name, column)
            props.append(plyfile.PlyProperty(name, kind))
            dtype.append((name, "<" + kind))
    record = np.empty(n, dtype=dtype)
    for p in props:
        record[p.name] = values[p.name] if p.name in values else base.data[p.name]
    vertex = plyfile.PlyElement("vertex", props, n,
                                comments=[] if base is None else base.comments)
    vertex.data = record
    if layout is None:
        ply = plyfile.PlyData([vertex], text=False, byte_order="<")
    else:
        old = layout.ply
        elements = [vertex if e.name == "vertex" else e for e in old.elements]
        ply = plyfile.PlyData(elements, text=old.text, byte_order=old.byte_order,
                              comments=old.comments, obj_info=old.obj_info)
    buffer = io.BytesIO()
    try:
        ply.write(buffer)
    except (ValueError, TypeError) as exc:  # e.g. a field name PLY cannot hold
        raise InputError(f"cannot write PLY ({exc})") from None
    return buffer.getvalue()
