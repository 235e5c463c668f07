"""The in-memory cloud of a user file, and the rule that names the columns of a table.

A `Cloud` holds everything a file held: coordinates in their stored precision, normals,
every other per-point value (`fields`), and a format-specific `layout` (the PLY header
and other elements, the LAS header, the text delimiter and header line) that lets the
writer of the same format give back the input plus normals.

Column rule of text and ``.npy`` tables (`assign_columns`):
  * names from a header line or ``columns=[...]`` (``--columns``): ``x``, ``y``, ``z``
    (any case) are the coordinates; ``nx ny nz`` (also ``normal_x ...``, ``NormalX ...``)
    the normals; every other name is a field;
  * no names: the first three columns are x y z; with six or more columns the last three
    are normals when every row has unit length within `UNIT_TOLERANCE`, otherwise they
    are fields like the others (``col4``, ``col5``, ... by their 1-based position).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from jaxnormals.errors import InputError
from jaxnormals.io.checks import NOT_REPRESENTABLE, representable, unit

__all__ = ["NORMALS_MODES", "UNIT_TOLERANCE", "Cloud", "Columns", "assign_columns",
           "check_column_names", "check_normals_mode", "cloud_from_table", "component_name",
           "flat_fields", "normal_triplet", "ordered_columns", "where"]

# |length - 1| allowed for unnamed columns to count as normals (normals written with two
# decimals are this close; colours, intensities and most other triplets are not, row by row).
UNIT_TOLERANCE = 0.01

_COORDS = ("x", "y", "z")
_NORMAL_TRIPLETS = (("nx", "ny", "nz"), ("normal_x", "normal_y", "normal_z"),
                    ("normalx", "normaly", "normalz"))
DEFAULT_NORMAL_NAMES = ("nx", "ny", "nz")
# What a reader does with the normals a file holds: "keep" checks them (a NaN or zero-length
# normal is an error naming its column and row); "replace" reads them for the layout only (the
# caller puts new normals there), so any value is accepted and `Cloud.normals` is None.
NORMALS_MODES = ("keep", "replace")


@dataclasses.dataclass(frozen=True)
class Cloud:
    """A point cloud read from a user file (PLY, text, NPY, LAS/LAZ, E57), all of it.

    Attributes:
      name: the file stem.
      points: (N, 3) coordinates in the file's units and precision: float64 for text, LAS
        and E57 (a 1e6 offset keeps every digit), the stored dtype for PLY and NPY.
      normals: (N, 3) float32 unit normals, or None when the file has none.
      fields: every other per-point value, name -> (N,) array in its stored dtype, in file
        order (colours, intensity, classification, unnamed text columns ``col4`` ...), or
        (N, k) for a multi-element value (a LAS extra-bytes array, a PCD field of COUNT k);
        formats with scalar columns only write its components as ``name[0]`` ... (see
        `flat_fields`).
      layout: what the writer of the same format needs to give the file back (None for a
        cloud built in memory); not compared, not shown.
      sensors: (S, 3) float64 sensor positions in the cloud's own coordinates (E57 scan
        poses, a PCD VIEWPOINT), or None when the file records none.
      sensor_index: (N,) int32 index into `sensors` of each point's sensor, or None when
        every point belongs to ``sensors[0]``.
    """

    name: str
    points: np.ndarray
    normals: np.ndarray | None = None
    fields: Mapping[str, np.ndarray] = dataclasses.field(default_factory=dict)
    layout: Any = dataclasses.field(default=None, repr=False, compare=False)
    sensors: np.ndarray | None = None
    sensor_index: np.ndarray | None = None


@dataclasses.dataclass(frozen=True)
class Columns:
    """The meaning of each column of a table.

    Attributes:
      names: every column's name as written in the file (or made up: x, y, z, col4, ...).
      xyz: the indices of the x, y, z columns.
      normals: the indices of the normal columns, or None.
      named: the names came from a header line or from the caller (not made up).
    """

    names: tuple[str, ...]
    xyz: tuple[int, int, int]
    normals: tuple[int, int, int] | None
    named: bool


def where(lines: np.ndarray | None, row: int) -> dict[str, Any]:
    """InputError keywords locating table row `row`: its file line, or nothing (binary)."""
    return {} if lines is None else {"line": int(lines[row])}


def _row_note(lines: np.ndarray | None, row: int) -> str:
    return "" if lines is not None else f" (point {row}, 0-based)"


def _key(name: str) -> str:
    """Case-insensitive role key: ``//X`` (CloudCompare's header) and ``"x"`` become ``x``."""
    return name.strip().strip("\"'").removeprefix("//").strip().lower()


def normal_triplet(names: Sequence[str]) -> tuple[int, int, int] | None:
    """Indices of the first complete normal triplet among `names` (any case), or None."""
    keys = [_key(n) for n in names]
    for triplet in _NORMAL_TRIPLETS:
        if all(t in keys for t in triplet):
            return tuple(keys.index(t) for t in triplet)  # type: ignore[return-value]
    return None


def check_column_names(names: Sequence[str], *, path: Path | None = None,
                       source: str = "columns") -> tuple[str, ...]:
    """Validates column names: non-empty, distinct (any case), x, y and z among them."""
    names = tuple(str(n) for n in names)
    keys = [_key(n) for n in names]
    if any(not k for k in keys):
        raise InputError(f"{source}: empty column name in {', '.join(names)!r}", path=path)
    dupes = sorted({k for k in keys if keys.count(k) > 1})
    if dupes:
        raise InputError(f"{source}: column {dupes[0]!r} named twice", path=path)
    missing = [c for c in _COORDS if c not in keys]
    if missing:
        raise InputError(f"{source} name no {', '.join(missing)} column (got "
                         f"{', '.join(names)}); name the coordinates x, y, z", path=path)
    return names


def assign_columns(values: np.ndarray, names: Sequence[str] | None) -> Columns:
    """Applies the column rule (see the module docstring) to an (R, C) table, C >= 3.

    Args:
      values: (R, C) float values (used only to test unnamed trailing triplets).
      names: C checked names (see `check_column_names`), or None.
    """
    ncols = values.shape[1]
    if names is not None:
        keys = [_key(n) for n in names]
        xyz = tuple(keys.index(c) for c in _COORDS)
        return Columns(tuple(names), xyz, normal_triplet(names), True)  # type: ignore[arg-type]
    made_up = ["x", "y", "z"] + [f"col{c + 1}" for c in range(3, ncols)]
    normals = None
    if ncols >= 6:
        with np.errstate(invalid="ignore"):
            length = np.linalg.norm(values[:, -3:], axis=1)
        if bool(np.all(np.abs(length - 1.0) <= UNIT_TOLERANCE)):
            normals = (ncols - 3, ncols - 2, ncols - 1)
            made_up[-3:] = DEFAULT_NORMAL_NAMES
    return Columns(tuple(made_up), (0, 1, 2), normals, False)


def check_normals_mode(normals: str) -> str:
    """`normals` if it is one of `NORMALS_MODES`, else an InputError listing them."""
    if normals not in NORMALS_MODES:
        raise InputError(f"normals={normals!r}: expected one of {', '.join(NORMALS_MODES)}")
    return normals


def _check_normals(path: Path, nrm: np.ndarray, names: Sequence[str],
                   lines: np.ndarray | None) -> None:
    """Raises an InputError naming the column and row of the first NaN/inf or zero normal.

    Args:
      nrm: (N, 3) float64 normals as read; names: their three column names.
    """
    finite = np.abs(nrm) <= np.finfo(np.float64).max
    with np.errstate(invalid="ignore", over="ignore"):
        length = np.linalg.norm(np.where(finite, nrm, 0.0), axis=1)
    bad = np.flatnonzero(~(finite.all(axis=1) & (length > 1e-12)))
    if not bad.size:
        return
    row = int(bad[0])
    at = f"row {row} (0-based)" if lines is None else f"row {row} (0-based, line {lines[row]})"
    if not finite[row].all():
        c = int(np.flatnonzero(~finite[row])[0])
        problem = f"NaN or infinite normal: column {names[c]!r} is {nrm[row, c]} at {at}"
    else:
        problem = f"zero-length normal ({', '.join(names)}) at {at}"
    raise InputError(problem + "; normals read to be kept must be finite and non-zero "
                     "(a prediction replaces them and accepts any value)", path=path,
                     **where(lines, row))


def cloud_from_table(path: Path, values: np.ndarray, lines: np.ndarray | None,
                     columns: Columns, *, dtype: np.dtype, layout: Any,
                     normals: str = "keep") -> Cloud:
    """A Cloud from a table whose columns `columns` describes; errors name `path`.

    Args:
      path: the file, for the cloud's name and error messages.
      values: (N, C) float64 values.
      lines: (N,) 1-based file lines of the rows (text), or None (binary: errors name the
        0-based point).
      columns: the columns' meaning.
      dtype: the dtype of the returned points and fields.
      layout: the writer's layout.
      normals: ``"keep"``: the normal columns are checked and returned as unit float32;
        ``"replace"``: they are not checked and the cloud's normals are None (see
        `NORMALS_MODES`).
    Raises:
      InputError: a coordinate that is NaN/inf or beyond float32's range; with ``"keep"``, a
        normal that is NaN/inf or of zero length (naming its column and row).
    """
    pts = values[:, list(columns.xyz)]
    bad = np.flatnonzero(~representable(pts))
    if bad.size:
        raise InputError(NOT_REPRESENTABLE + _row_note(lines, int(bad[0])), path=path,
                         **where(lines, int(bad[0])))
    nrm_out = None
    if columns.normals is not None and check_normals_mode(normals) == "keep":
        nrm = values[:, list(columns.normals)]
        _check_normals(path, nrm, [columns.names[c] for c in columns.normals], lines)
        # Selecting columns gives Fortran order; C order keeps every later row gather cheap.
        nrm_out = np.ascontiguousarray(unit(nrm))
    used = set(columns.xyz) | set(columns.normals or ())
    fields = {columns.names[c]: values[:, c].astype(dtype) for c in range(values.shape[1])
              if c not in used}
    return Cloud(path.stem, pts.astype(dtype, order="C"), nrm_out, fields, layout)


def component_name(name: str, index: int) -> str:
    """The scalar column name of component `index` of a multi-element field: ``name[i]``."""
    return f"{name}[{index}]"


def flat_fields(fields: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The fields as (N,) columns: an (N, k) field becomes ``name[0]`` ... ``name[k-1]``."""
    out: dict[str, np.ndarray] = {}
    for name, values in fields.items():
        values = np.asarray(values)
        if values.ndim == 1:
            out[name] = values
        else:
            flat = values.reshape(values.shape[0], -1)
            out.update((component_name(name, i), flat[:, i]) for i in range(flat.shape[1]))
    return out


def ordered_columns(cloud: Cloud, columns: Columns | None) -> list[tuple[str, np.ndarray]]:
    """The (name, (N,) values) columns a table writer writes for `cloud`.

    With the `columns` of the file the cloud was read from: that file's order and names
    (normals replaced in place, or appended as ``nx ny nz``), then any new field. Without:
    x, y, z, the fields, nx, ny, nz.
    """
    pts = np.asarray(cloud.points)
    nrm = None if cloud.normals is None else np.asarray(cloud.normals)
    fields = flat_fields(cloud.fields)
    out: list[tuple[str, np.ndarray]] = []
    placed_normals = False
    if columns is not None:
        for c, name in enumerate(columns.names):
            if c in columns.xyz:
                out.append((name, pts[:, columns.xyz.index(c)]))
            elif columns.normals is not None and c in columns.normals:
                if nrm is not None:
                    out.append((name, nrm[:, columns.normals.index(c)]))
                    placed_normals = True
            elif name in fields:
                out.append((name, np.asarray(fields.pop(name))))
    else:
        out = [(c, pts[:, i]) for i, c in enumerate(_COORDS)]
    out += [(name, np.asarray(v)) for name, v in fields.items()]
    if nrm is not None and not placed_normals:
        out += [(name, nrm[:, i]) for i, name in enumerate(DEFAULT_NORMAL_NAMES)]
    return out
