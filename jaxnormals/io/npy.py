"""NPY clouds: an (N, C) numeric array, C >= 3, columns named by the text column rule; or a
structured array with named fields (PDAL's ``X Y Z Intensity ...``), every field kept."""

from __future__ import annotations

import dataclasses
import io
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from jaxnormals.errors import InputError
from jaxnormals.io.cloud import (
    Cloud,
    Columns,
    assign_columns,
    check_column_names,
    cloud_from_table,
    normal_triplet,
    ordered_columns,
)

__all__ = ["NpyLayout", "StructuredLayout", "npy_bytes", "read_npy"]

_PDAL_NORMAL_NAMES = ("NormalX", "NormalY", "NormalZ")


@dataclasses.dataclass(frozen=True)
class NpyLayout:
    """The columns and float dtype of the array a cloud was read from."""

    columns: Columns
    dtype: np.dtype


@dataclasses.dataclass(frozen=True)
class StructuredLayout:
    """The structured array a cloud was read from, and the names of its roles.

    Attributes:
      record: (N,) the array as read (every field, its dtype and order).
      xyz: the names of the coordinate fields.
      normals: the names of the normal fields, or None.
    """

    record: np.ndarray
    xyz: tuple[str, str, str]
    normals: tuple[str, str, str] | None


def _read_structured(path: Path, record: np.ndarray, normals: str) -> Cloud:
    """A Cloud from an (N,) structured array: x y z (any case) and normals by name, every
    other field (sub-arrays too) in its stored dtype."""
    names = list(record.dtype.names)
    keys = [n.lower() for n in names]
    missing = [c for c in "xyz" if c not in keys]
    if missing or record.ndim != 1 or record.shape[0] == 0:
        raise InputError(f"expected a structured (N,) array with N >= 1 points and fields "
                         f"x, y, z (any case); got shape {record.shape}, fields "
                         f"{', '.join(names)}", path=path)
    xyz = tuple(names[keys.index(c)] for c in "xyz")
    scalar = [n for n in names if n not in xyz and record.dtype[n].shape == ()
              and record.dtype[n].kind in "iuf"]
    found = normal_triplet(scalar)
    nrm = None if found is None else tuple(scalar[i] for i in found)
    roles = [*xyz, *(nrm or ())]
    bad = [n for n in roles if record.dtype[n].kind not in "iuf"]
    if bad:
        raise InputError(f"field {bad[0]!r} is {record.dtype[bad[0]]}, expected numbers",
                         path=path)
    values = np.stack([record[n].astype(np.float64) for n in roles], axis=1)
    columns = Columns(tuple(roles), (0, 1, 2), None if nrm is None else (3, 4, 5), True)
    kinds = [record.dtype[n] for n in xyz]
    dtype = np.result_type(*kinds, np.float32) if all(k.kind == "f" for k in kinds) \
        else np.dtype(np.float64)
    cloud = cloud_from_table(path, values, None, columns, dtype=dtype,
                             layout=StructuredLayout(record, xyz, nrm), normals=normals)
    fields = {n: record[n].astype(record.dtype[n].base.newbyteorder("="))
              for n in names if n not in roles}
    return dataclasses.replace(cloud, fields=fields)


def _structured_record(cloud: Cloud, layout: StructuredLayout) -> np.ndarray:
    """The structured array of `cloud` read from one: every field as read, the coordinates
    and fields set where changed, normals put in place or added as float32 fields."""
    src = layout.record
    pts = np.asarray(cloud.points)
    values = dict(zip(layout.xyz, pts.T, strict=True))
    values.update(cloud.fields)
    names = layout.normals
    if cloud.normals is not None:
        if names is None:
            names = _PDAL_NORMAL_NAMES if layout.xyz == ("X", "Y", "Z") else ("nx", "ny", "nz")
        values.update(zip(names, np.asarray(cloud.normals).T, strict=True))
    descr = [(n, src.dtype[n]) for n in src.dtype.names]
    for name, column in values.items():
        if name not in src.dtype.names:
            column = np.asarray(column)
            descr.append((name, column.dtype.str, column.shape[1:]))
    out = np.empty(len(src), dtype=descr)
    for name in out.dtype.names:
        if name in src.dtype.names:
            out[name] = src[name]
        if name in values and not (name in src.dtype.names
                                   and np.array_equal(src[name], values[name], equal_nan=True)):
            out[name] = values[name]
    return out


def read_npy(path: Path, *, columns: Sequence[str] | None = None,
             normals: str = "keep") -> Cloud:
    """Reads an (N, C) array, C >= 3 (see `jaxnormals.io.cloud.assign_columns`), or an (N,)
    structured array with fields x, y, z (any case; every other field is kept).

    Args:
      path: the file (never unpickled).
      columns: the name of every column, or None.
      normals: ``"keep"`` (checked) or ``"replace"`` (read for the layout only; the cloud's
        normals are None), see `jaxnormals.io.cloud.NORMALS_MODES`.
    Returns:
      Cloud with points and fields in the array's float dtype (float32 or float64; float16
      becomes float32, integers float64), float32 unit normals or None.
    Raises:
      InputError: malformed or pickled file, not a 2-D numeric array with >= 3 columns and
        a row, `columns` of another length, NaN/inf coordinates, NaN/zero named normals.
    """
    try:
        values = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise InputError("file not found", path=path) from None
    except Exception as exc:  # numpy's header parser can raise SyntaxError/TokenError too
        raise InputError(f"malformed .npy file ({type(exc).__name__}: {exc})",
                         path=path) from None
    if values.dtype.names is not None:
        if columns is not None:
            raise InputError("a structured array names its own fields; leave out the column "
                             "names", path=path)
        return _read_structured(path, values, normals)
    if values.ndim != 2 or values.shape[1] < 3 or values.shape[0] == 0:
        raise InputError(f"expected an (N, C) array with N >= 1 points and C >= 3 columns "
                         f"(x y z ...), got shape {values.shape}", path=path)
    if not (np.issubdtype(values.dtype, np.number) and values.dtype.kind in "iuf"):
        raise InputError(f"expected a numeric array, got dtype {values.dtype}", path=path)
    names = None
    if columns is not None:
        names = check_column_names(columns, path=path)
        if len(names) != values.shape[1]:
            raise InputError(f"columns names {len(names)} columns but the array has "
                             f"{values.shape[1]}", path=path)
    dtype = np.result_type(values.dtype, np.float32) if values.dtype.kind == "f" \
        else np.dtype(np.float64)
    wide = values.astype(np.float64)
    meaning = assign_columns(wide, names)
    return cloud_from_table(path, wide, None, meaning, dtype=dtype,
                            layout=NpyLayout(meaning, dtype), normals=normals)


def npy_bytes(cloud: Cloud) -> bytes:
    """The ``.npy`` file of `cloud`: the input's structured array with the normals set when
    read from one; an (N, C) array in its input's column order and dtype when read from an
    (N, C) ``.npy``; else x y z [fields] nx ny nz in the points' float dtype."""
    if isinstance(cloud.layout, StructuredLayout) and \
            len(cloud.layout.record) == len(cloud.points):
        buffer = io.BytesIO()
        np.save(buffer, _structured_record(cloud, cloud.layout))
        return buffer.getvalue()
    layout = cloud.layout if isinstance(cloud.layout, NpyLayout) else None
    columns = ordered_columns(cloud, None if layout is None else layout.columns)
    dtype = layout.dtype if layout is not None else \
        np.result_type(np.asarray(cloud.points).dtype, np.float32)
    array = np.stack([np.asarray(v, dtype=dtype) for _, v in columns], axis=1)
    buffer = io.BytesIO()
    np.save(buffer, array)
    return buffer.getvalue()
