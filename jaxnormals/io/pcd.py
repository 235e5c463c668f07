"""PCL's ``.pcd`` clouds (ASCII, binary, binary_compressed), through pypcd4, without loss.

Reading: ``x y z`` (their float dtype kept) and ``normal_x normal_y normal_z`` (any of the
normal names of `jaxnormals.io.cloud.normal_triplet`); every other field is a field in its
stored dtype, (N, k) for a field of COUNT k; a packed ``rgb``/``rgba`` float is kept bit
for bit (ASCII files hold it as PCL writes it, the integer of its bits). Padding fields
(``_``) are kept for the writer but are not fields. A ``VIEWPOINT`` line becomes
`Cloud.sensors` (its translation, one row). Points with NaN or infinite coordinates (the
holes of an organized or non-dense cloud: no return there) are left out of the cloud and
kept in its layout; a file of holes only is an error.

Writing a cloud read from a PCD gives that file back with the normals set (replaced in
place, or added as float ``normal_x normal_y normal_z``): every field, padding, WIDTH and
HEIGHT, VIEWPOINT, the header comments and the encoding; its holes come back as they were
read, with NaN normals (as PCL's NormalEstimation writes them). Other clouds are written binary:
x y z [fields] normal_x normal_y normal_z, with a VIEWPOINT only at a single sensor.
"""

from __future__ import annotations

import dataclasses
import io
import re
import struct
from pathlib import Path

import numpy as np

from jaxnormals.errors import InputError
from jaxnormals.io.atomic import read_bytes
from jaxnormals.io.cloud import Cloud, Columns, cloud_from_table, normal_triplet
from jaxnormals.io.table import column_formats, format_rows, table_from_tokens, tokenise

__all__ = ["PCD_EXTENSIONS", "PcdLayout", "pcd_bytes", "read_pcd"]

PCD_EXTENSIONS = (".pcd",)
PCD_NORMAL_NAMES = ("normal_x", "normal_y", "normal_z")
_PACKED = ("rgb", "rgba")
_PAD = "#$%&~~"  # the name prefix pypcd4 gives padding fields ("_")
_HEADER_LINES = 64  # a PCD header has 10 keyword lines; comments may come between


@dataclasses.dataclass(frozen=True)
class PcdLayout:
    """The PCD file a cloud was read from.

    Attributes:
      metadata: pypcd4's MetaData of the header (fields, sizes, types, counts, width,
        height, viewpoint).
      record: (N,) the points as read, one numpy field per PCD value (pypcd4's names:
        ``name__0000`` ... for a field of COUNT > 1).
      encoding: ``ascii``, ``binary`` or ``binary_compressed``.
      comments: the header's comment lines, without their newline.
      xyz: the coordinate fields; normals: the normal fields or None.
      version: the VERSION as written (``.5``, ``0.7``: pypcd4 validates only 0.7 headers,
        whose layout older ones share).
      viewpoint: the header's VIEWPOINT line as written, or None (before version 0.7).
      valid: (N,) bool, the records with finite coordinates (the cloud's points, in order),
        or None when every record has them.
    """

    metadata: object
    record: np.ndarray = dataclasses.field(repr=False)
    encoding: str
    comments: tuple[str, ...]
    xyz: tuple[str, str, str]
    normals: tuple[str, str, str] | None
    version: str = "0.7"
    viewpoint: str | None = None
    valid: np.ndarray | None = dataclasses.field(default=None, repr=False)


def _pypcd4():
    try:
        import pypcd4
    except ImportError:  # a base dependency; only a broken install lacks it
        raise InputError(".pcd files need the package pypcd4: pip install 'pypcd4>=1.5,<2'") \
            from None
    return pypcd4


def _header(raw: bytes, path: Path) -> tuple[list[str], list[str], int]:
    """The header's keyword lines, its comment lines, and the offset of the data."""
    lines: list[str] = []
    comments: list[str] = []
    offset = 0
    for line in raw.split(b"\n", _HEADER_LINES)[:_HEADER_LINES]:
        offset += len(line) + 1
        text = line.decode("utf-8", errors="replace").strip()
        if text.startswith("#"):
            comments.append(line.rstrip(b"\r").decode("utf-8", errors="replace"))
        elif text:
            lines.append(text)
            if text.split()[0].upper() == "DATA":
                return lines, comments, min(offset, len(raw))
    raise InputError("malformed PCD file (no DATA line in its header)", path=path)


def _ascii_record(raw: bytes, offset: int, dtype: np.dtype, path: Path) -> np.ndarray:
    """The (N,) record of ASCII data; errors name the file line."""
    data = re.sub(rb"[^\n]", b" ", raw[:offset]) + raw[offset:]  # file lines kept
    data, counts = tokenise(data)
    if not counts.any():
        return np.empty(0, dtype)
    table = table_from_tokens(path, data, counts, (len(dtype.names),),
                              what="values (the header's COUNT total)")
    record = np.empty(len(table.values), dtype)
    for c, name in enumerate(dtype.names):
        column = table.values[:, c]
        kind = dtype[name]
        if name.split("__")[0].lower() in _PACKED and kind == np.float32 and \
                bool(np.all((column >= 0) & (column < 2.0**32) & (column == np.round(column)))):
            record[name] = column.astype(np.uint32).view(np.float32)  # PCL's packed colour
        else:
            record[name] = column.astype(kind)
    return record


def read_pcd(path: Path, *, normals: str = "keep") -> Cloud:
    """Reads a PCD cloud (see the module docstring).

    Args:
      path: the file.
      normals: ``"keep"`` (checked) or ``"replace"`` (read for the layout only; the cloud's
        normals are None), see `jaxnormals.io.cloud.NORMALS_MODES`.
    Returns:
      Cloud with points in the x/y/z float dtype, float32 unit normals or None, fields,
      sensors (1, 3) from a VIEWPOINT line (else None), a PcdLayout.
    Raises:
      InputError: a malformed header or data, no x/y/z field, no points, NaN coordinates
        at every point, NaN or zero-length normals to be kept (at points with coordinates).
    """
    pypcd4 = _pypcd4()
    raw = read_bytes(path)
    lines, comments, offset = _header(raw, path)
    keyword_lines = {line.split()[0].upper(): line for line in lines}
    version = (keyword_lines.get("VERSION", "").split()[1:] or ["0.7"])[0]
    lines = ["VERSION 0.7" if line.split()[0].upper() == "VERSION" else line for line in lines]
    try:
        metadata = pypcd4.MetaData.parse_header(lines)
        dtype = metadata.build_dtype()
    except Exception as exc:  # pydantic's ValidationError, a KeyError for an odd type
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise InputError(f"malformed PCD header ({first})", path=path) from None
    encoding = metadata.data.value.replace("binaryscompressed", "binary_compressed")
    if encoding == "ascii":
        record = _ascii_record(raw, offset, dtype, path)
    else:
        try:
            record = pypcd4.PointCloud.from_fileobj(io.BytesIO(raw)).pc_data
        except Exception as exc:  # short data: numpy's ValueError; lzf's errors
            raise InputError(f"malformed PCD {encoding} data ({exc})", path=path) from None
    if len(record) != metadata.points:
        raise InputError(f"the header says POINTS {metadata.points} but the data holds "
                         f"{len(record)}", path=path)
    if len(record) == 0:
        raise InputError("the file holds no points", path=path)
    names = list(metadata.fields)
    keys = [n.lower() for n in names]
    if not {"x", "y", "z"} <= set(keys):
        raise InputError(f"PCD fields lack x/y/z (has {' '.join(names)})", path=path)
    xyz = tuple(names[keys.index(c)] for c in "xyz")
    scalar = [n for i, n in enumerate(names) if metadata.count[i] == 1]
    found = normal_triplet([n for n in scalar if n not in xyz])
    nrm = None if found is None else tuple([n for n in scalar if n not in xyz][i]
                                           for i in found)
    roles = [*xyz, *(nrm or ())]
    values = np.stack([record[n].astype(np.float64) for n in roles], axis=1)
    finite = np.isfinite(values[:, :3]).all(axis=1)
    if not finite.any():
        raise InputError(f"every one of its {len(values)} points has NaN or infinite "
                         f"coordinates", path=path)
    valid = None if finite.all() else finite
    points_record = record if valid is None else record[valid]
    if valid is not None:
        values = values[valid]
    kinds = [record.dtype[n] for n in xyz]
    point_dtype = np.result_type(*kinds, np.float32) if all(k.kind == "f" for k in kinds) \
        else np.dtype(np.float64)
    columns = Columns(tuple(roles), (0, 1, 2), None if nrm is None else (3, 4, 5), True)
    viewpoint = keyword_lines.get("VIEWPOINT")
    layout = PcdLayout(metadata, record, encoding, tuple(comments), xyz, nrm, version, viewpoint,
                       valid)
    cloud = cloud_from_table(path, values, None, columns, dtype=point_dtype, layout=layout,
                             normals=normals)
    fields = {}
    for i, name in enumerate(names):
        if name in roles or name.startswith(_PAD):
            continue
        if metadata.count[i] == 1:
            fields[name] = np.array(points_record[name])
        else:
            fields[name] = np.stack([points_record[f"{name}__{j:04d}"]
                                     for j in range(metadata.count[i])], axis=1)
    sensors = None if viewpoint is None else \
        np.asarray(metadata.viewpoint[:3], np.float64)[None]
    return dataclasses.replace(cloud, fields=fields, sensors=sensors)


def _pcd_type(name: str, values: np.ndarray) -> tuple[str, int]:
    """The PCD TYPE and SIZE of a new field's values; an InputError for other dtypes."""
    dtype = np.asarray(values).dtype
    if dtype == np.bool_:
        return "U", 1
    if dtype.kind in "iuf" and dtype.itemsize in ((4, 8) if dtype.kind == "f" else (1, 2, 4, 8)):
        return {"i": "I", "u": "U", "f": "F"}[dtype.kind], dtype.itemsize
    if dtype.kind == "f":  # float16
        return "F", 4
    raise InputError(f"field {name!r}: PCD holds no {dtype} values")


def _columns(name: str, values: np.ndarray) -> list[tuple[str, np.ndarray]]:
    """pypcd4's record columns of a field: ``name``, or ``name__0000`` ... for (N, k)."""
    values = np.asarray(values)
    if values.ndim == 1:
        return [(name, values)]
    flat = values.reshape(values.shape[0], -1)
    return [(f"{name}__{j:04d}", flat[:, j]) for j in range(flat.shape[1])]


def pcd_bytes(cloud: Cloud) -> bytes:
    """The PCD file of `cloud`: its input with the normals set when read from a PCD of as
    many points (see the module docstring), else a new binary file."""
    pypcd4 = _pypcd4()
    pts = np.asarray(cloud.points)
    fields, normals = dict(cloud.fields), cloud.normals
    n = pts.shape[0]
    layout = cloud.layout if isinstance(cloud.layout, PcdLayout) else None
    if layout is not None and layout.valid is not None and \
            np.count_nonzero(layout.valid) == n:
        pts, fields, normals = _with_holes(layout, pts, fields, normals)
        n = pts.shape[0]
    if layout is not None and len(layout.record) != n:
        layout = None
    if layout is None:
        meta = {"fields": [], "size": [], "type": [], "count": []}
        xyz, nrm_names, base = ("x", "y", "z"), PCD_NORMAL_NAMES, None
        viewpoint = (0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)
        if cloud.sensors is not None and len(cloud.sensors) == 1:
            viewpoint = (*map(float, np.asarray(cloud.sensors)[0]), 1.0, 0.0, 0.0, 0.0)
        width, height, encoding, comments = n, 1, "binary", ("# .PCD v0.7 - Point Cloud Data "
                                                           "file format",)
        version = "0.7"
        viewpoint_line = "" if cloud.sensors is not None and len(cloud.sensors) == 1 else None
    else:
        old = layout.metadata
        meta = {"fields": list(old.fields), "size": list(old.size), "type": list(old.type),
                "count": list(old.count)}
        xyz, base = layout.xyz, layout.record
        nrm_names = layout.normals or PCD_NORMAL_NAMES
        viewpoint, width, height = old.viewpoint, old.width, old.height
        encoding, comments = layout.encoding, layout.comments
        version, viewpoint_line = layout.version, layout.viewpoint
    values: dict[str, np.ndarray] = dict(zip(xyz, pts.T, strict=True))
    values.update(fields)
    if normals is not None:
        values.update(zip(nrm_names, np.asarray(normals, np.float32).T, strict=True))
    for name, column in values.items():
        if name not in meta["fields"]:
            column = np.asarray(column)
            kind, size = ("F", 4) if name in nrm_names else _pcd_type(name, column)
            if name in xyz:
                kind, size = "F", (8 if column.dtype == np.float64 else 4)
            meta["fields"].append(name)
            meta["type"].append(kind)
            meta["size"].append(size)
            meta["count"].append(1 if column.ndim == 1 else int(np.prod(column.shape[1:])))
    try:
        metadata = pypcd4.MetaData(**meta, points=n, width=width, height=height,
                                   viewpoint=viewpoint, data=encoding)
        dtype = metadata.build_dtype()
    except Exception as exc:  # pydantic's ValidationError
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise InputError(f"cannot write PCD ({first})") from None
    record = np.empty(n, dtype)
    if base is not None:
        for name in base.dtype.names:
            record[name] = base[name]
    for name, column in values.items():
        for key, part in _columns(name, column):
            if base is None or key not in base.dtype.names or \
                    not np.array_equal(base[key], part, equal_nan=True):
                record[key] = part
    buffer = io.BytesIO()
    if encoding == "ascii":
        buffer.write(metadata.compose_header().encode() + _ascii_data(record))
    else:
        pypcd4.PointCloud(metadata, record).save(buffer, encoding=pypcd4.Encoding(encoding))
    header, data = buffer.getvalue().split(b"\nDATA ", 1)
    if encoding == "binary_compressed" and not data.startswith(b"binary_compressed"):
        data = b"binary_compressed\n" + _compressed(record)  # pypcd4 fell back to binary
    lines = [line for line in header.decode().split("\n")
             if viewpoint_line is not None or not line.startswith("VIEWPOINT")]
    lines = [f"VERSION {version}" if line.startswith("VERSION")
             else viewpoint_line if line.startswith("VIEWPOINT") and viewpoint_line else line
             for line in lines]
    head = "".join(line + "\n" for line in [*comments, *lines])
    return head.encode("utf-8") + b"DATA " + data


def _with_holes(layout: PcdLayout, pts: np.ndarray, fields: dict[str, np.ndarray],
                normals: np.ndarray | None
                ) -> tuple[np.ndarray, dict[str, np.ndarray], np.ndarray | None]:
    """A cloud's points, fields and normals put back among the holes of the file it was read
    from: the holes' records as read (a field new to the file NaN or 0 there), NaN normals."""
    valid, record = layout.valid, layout.record

    def spread(column: np.ndarray, read: np.ndarray | None) -> np.ndarray:
        column = np.asarray(column)
        if read is None:
            fill = np.nan if column.dtype.kind == "f" else 0
            read = np.full((len(valid), *column.shape[1:]), fill, column.dtype)
        full = np.array(read, dtype=np.result_type(read.dtype, column.dtype))
        full[valid] = column
        return full

    def read_values(name: str) -> np.ndarray | None:
        if name in record.dtype.names:
            return record[name]
        parts = [key for key in record.dtype.names if key.startswith(f"{name}__")]
        return np.stack([record[key] for key in sorted(parts)], axis=1) if parts else None

    full_pts = np.stack([spread(pts[:, i], read_values(c))
                         for i, c in enumerate(layout.xyz)], axis=1).astype(pts.dtype)
    full_fields = {name: spread(column, read_values(name))
                   for name, column in fields.items()}
    full_normals = None if normals is None else spread(
        np.asarray(normals, np.float32), np.full((len(valid), 3), np.nan, np.float32))
    return full_pts, full_fields, full_normals


def _compressed(record: np.ndarray) -> bytes:
    """binary_compressed data that LZF cannot shrink (pypcd4 then writes binary instead):
    the sizes, then the field-by-field bytes in LZF's format, a little longer than them."""
    import lzf

    raw = b"".join(np.ascontiguousarray(record[name]).tobytes() for name in record.dtype.names)
    packed = lzf.compress(raw, len(raw) + len(raw) // 16 + 64)
    return struct.pack("II", len(packed), len(raw)) + packed


def _ascii_data(record: np.ndarray) -> bytes:
    """ASCII PCD rows of `record`: every value with the digits that give back its bits, a
    packed ``rgb``/``rgba`` float as the integer of its bits (as PCL writes it)."""
    columns = []
    for name in record.dtype.names:
        column = record[name]
        if name.split("__")[0].lower() in _PACKED and column.dtype == np.float32:
            column = column.view(np.uint32)
        columns.append(column)
    formats = column_formats(columns)
    for c, column in enumerate(columns):
        if formats[c] == "%.9g":
            formats[c] = _shortest_float32(column)
    return format_rows(columns, formats, " ")


def _shortest_float32(column: np.ndarray) -> str:
    """The shortest ``%.Pg`` (P = 6 ... 9) that gives back every float32 of `column`."""
    wide = column.astype(np.float64)
    for digits in (6, 7, 8):
        back = np.char.mod(f"%.{digits}g", wide).astype(np.float32)
        if np.array_equal(back, column, equal_nan=True):
            return f"%.{digits}g"
    return "%.9g"
