"""Text clouds (``.xyz .pts .txt .csv``): one point per line, any number of columns.

Reading: values separated by whitespace, or by commas or semicolons when the first line
holds one (the whole file then uses it); ``#`` starts a comment; a first line that is
not all numbers is a header naming the columns (``x y z red green blue``, CloudCompare's
``//X,Y,Z,R,G,B``); a ``.pts`` file may start with its point count. The columns' meaning
follows `jaxnormals.io.cloud.assign_columns`. Coordinates and fields are float64.

Writing: the columns of the input in its order, delimiter, header and leading comments,
normals replaced in place or appended; every value with the digits that give back its
bits (``%r`` for float64, ``%.9g`` for float32, ``%d`` for integer-valued columns). A
cloud from another format gets ``x y z [fields] nx ny nz``, with a header line naming
them when it has fields.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from jaxnormals.errors import InputError
from jaxnormals.io.atomic import read_bytes
from jaxnormals.io.cloud import (
    Cloud,
    Columns,
    assign_columns,
    check_column_names,
    cloud_from_table,
    ordered_columns,
)
from jaxnormals.io.table import column_formats, format_rows, table_from_tokens, tokenise

__all__ = ["TEXT_EXTENSIONS", "TextLayout", "read_text", "text_bytes"]

TEXT_EXTENSIONS = (".xyz", ".pts", ".txt", ".csv")
_SEPARATORS = (",", ";")
_WHAT = "numbers (x y z, then any other columns)"


@dataclasses.dataclass(frozen=True)
class TextLayout:
    """How a text cloud was written: what its writer needs to write it the same way.

    Attributes:
      columns: the meaning of each column.
      delimiter: " ", "\\t", "," or ";".
      header: the file had a header line (the names in `columns`).
      count_line: the file (a ``.pts``) started with its point count.
      comments: the comment lines before the data, without their newline.
    """

    columns: Columns
    delimiter: str
    header: bool
    count_line: bool
    comments: tuple[str, ...]


def _is_number(token: bytes) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _line(data: bytes, row: int) -> bytes:
    """Line `row` (0-based) of `data`, without its newline."""
    parts = data.split(b"\n", row + 1)
    return parts[row] if row < len(parts) else b""


def _blank(data: bytes, counts: np.ndarray, row: int) -> tuple[bytes, np.ndarray]:
    """`data` and `counts` with line `row` emptied (a header or count line)."""
    parts = data.split(b"\n", row + 1)
    parts[row] = b""
    counts = counts.copy()
    counts[row] = 0
    return b"\n".join(parts), counts


def _layout_of(raw: bytes) -> tuple[str, tuple[str, ...]]:
    """The delimiter, from the first line with a separator or two tokens outside comments
    (a ``.pts`` count line has neither), and the comment lines before the data."""
    comments: list[str] = []
    data_seen = False
    for line in raw.split(b"\n"):
        content = line.split(b"#", 1)[0]
        for sep in _SEPARATORS:
            if sep.encode() in content:
                return sep, tuple(comments)
        tokens = content.split()
        if len(tokens) >= 2:
            return ("\t" if b"\t" in content.strip() else " "), tuple(comments)
        data_seen = data_seen or bool(tokens)
        if not data_seen and line.strip():
            comments.append(line.rstrip(b"\r").decode("utf-8", errors="replace"))
    return " ", tuple(comments)


def read_text(path: Path, ext: str, *, columns: Sequence[str] | None = None) -> Cloud:
    """Reads a text cloud (see the module docstring).

    Args:
      path: the file.
      ext: its lower-case extension (``.pts`` allows a count line).
      columns: the name of every column (overrides a header line), or None.
    Returns:
      Cloud with float64 points and fields, float32 unit normals or None, a TextLayout.
    Raises:
      InputError: naming the file and line: empty file, ragged rows, a token that is not a
        number, fewer than 3 columns, a header or `columns` that names no x/y/z or names a
        different number of columns, NaN/inf coordinates, NaN or zero-length named normals.
    """
    raw = read_bytes(path)
    delimiter, comments = _layout_of(raw)
    data = raw.replace(delimiter.encode(), b" ") if delimiter in _SEPARATORS else raw
    data, counts = tokenise(data)
    rows = np.flatnonzero(counts)
    count_line = False
    if ext == ".pts" and rows.size > 1 and counts[rows[0]] == 1:
        data, counts = _blank(data, counts, int(rows[0]))  # the point count
        rows, count_line = rows[1:], True
    names = None if columns is None else check_column_names(columns, path=path)
    header = False
    if rows.size:
        first = int(rows[0])
        tokens = _line(data, first).split()
        if not all(_is_number(t) for t in tokens):
            header = True
            found = tuple(t.decode("utf-8", errors="replace") for t in tokens)
            if names is None:
                names = check_column_names(found, path=path, source=f"header line {first + 1}")
            data, counts = _blank(data, counts, first)
            rows = rows[1:]
    if names is not None and rows.size and counts[rows[0]] != len(names):
        source = "the header line" if columns is None else "columns"
        raise InputError(f"{source} names {len(names)} columns but the data has "
                         f"{int(counts[rows[0]])}", path=path, line=int(rows[0]) + 1)
    table = table_from_tokens(path, data, counts, None, min_columns=3, what=_WHAT)
    meaning = assign_columns(table.values, names)
    layout = TextLayout(meaning, delimiter, header, count_line, comments)
    return cloud_from_table(path, table.values, table.lines, meaning,
                            dtype=np.dtype(np.float64), layout=layout)


def text_bytes(cloud: Cloud, ext: str) -> bytes:
    """The text file of `cloud`: in its input's layout when it was read from text."""
    layout = cloud.layout if isinstance(cloud.layout, TextLayout) else None
    columns = ordered_columns(cloud, None if layout is None else layout.columns)
    names = [name for name, _ in columns]
    values = [v for _, v in columns]
    delimiter = " " if layout is None else layout.delimiter
    head = [] if layout is None else list(layout.comments)
    if layout is not None and layout.count_line and ext == ".pts":
        head.append(str(len(cloud.points)))
    if layout.header if layout is not None else bool(cloud.fields):
        head.append(delimiter.join(names))
    text = "".join(line + "\n" for line in head).encode("utf-8")
    return text + format_rows(values, column_formats(values), delimiter)
