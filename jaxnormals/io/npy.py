"""NPY clouds: an (N, C) numeric array, C >= 3, columns named by the text column rule."""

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
    ordered_columns,
)

__all__ = ["NpyLayout", "npy_bytes", "read_npy"]


@dataclasses.dataclass(frozen=True)
class NpyLayout:
    """The columns and float dtype of the array a cloud was read from."""

    columns: Columns
    dtype: np.dtype


def read_npy(path: Path, *, columns: Sequence[str] | None = None) -> Cloud:
    """Reads an (N, C) array, C >= 3 (see `jaxnormals.io.cloud.assign_columns`).

    Args:
      path: the file (never unpickled).
      columns: the name of every column, or None.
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
                            layout=NpyLayout(meaning, dtype))


def npy_bytes(cloud: Cloud) -> bytes:
    """The ``.npy`` file of `cloud`: an (N, C) array in its input's column order and dtype
    when read from a ``.npy``; else x y z [fields] nx ny nz in the points' float dtype."""
    layout = cloud.layout if isinstance(cloud.layout, NpyLayout) else None
    columns = ordered_columns(cloud, None if layout is None else layout.columns)
    dtype = layout.dtype if layout is not None else \
        np.result_type(np.asarray(cloud.points).dtype, np.float32)
    array = np.stack([np.asarray(v, dtype=dtype) for _, v in columns], axis=1)
    buffer = io.BytesIO()
    np.save(buffer, array)
    return buffer.getvalue()
