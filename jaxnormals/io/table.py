"""Numeric text tables: vectorised parsing with file:line errors, and round-trip formatting."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from jaxnormals.errors import InputError
from jaxnormals.io.atomic import read_bytes

__all__ = ["Table", "column_formats", "format_rows", "parse_table", "table_from_tokens",
           "tokenise"]

_WS_TABLE = np.zeros(256, dtype=bool)  # the bytes bytes.split() splits on
_WS_TABLE[[ord(c) for c in " \t\r\n\v\f"]] = True


@dataclasses.dataclass(frozen=True)
class Table:
    """A parsed numeric text file: values (R, C) and the 1-based file line of each row (R,)."""

    values: np.ndarray
    lines: np.ndarray


def tokenise(data: bytes) -> tuple[bytes, np.ndarray]:
    """Blanks out '#' comments and counts whitespace-separated tokens on each line.

    Vectorised per token, not per byte: a token's line is found by binary search in the
    newline positions (several times faster on large files: bench/README.md, "Figures
    behind constants").

    Returns:
      clean: the bytes with every comment (from '#' to the end of its line) replaced by spaces.
      counts: (L,) int64 number of tokens on each of the file's L lines.
    """
    raw = np.frombuffer(data, dtype=np.uint8)
    if raw.size == 0:
        return data, np.zeros(0, dtype=np.int64)
    newlines = np.flatnonzero(raw == ord("\n"))  # a newline belongs to the line it ends
    num_lines = newlines.size + (0 if raw[-1] == ord("\n") else 1)
    hashes = np.flatnonzero(raw == ord("#"))
    if hashes.size:
        lines, first = np.unique(np.searchsorted(newlines, hashes), return_index=True)
        ends = np.append(newlines, raw.size)[lines]
        edges = np.zeros(raw.size + 1, dtype=np.int8)
        edges[hashes[first]] = 1
        edges[ends] -= 1
        raw = raw.copy()
        raw[np.cumsum(edges[:-1], dtype=np.int8) > 0] = ord(" ")
        data = raw.tobytes()
    is_ws = _WS_TABLE[raw]
    starts = ~is_ws
    starts[1:] &= is_ws[:-1]
    counts = np.bincount(np.searchsorted(newlines, np.flatnonzero(starts)),
                         minlength=num_lines)
    return data, counts.astype(np.int64)


def _locate_bad_token(data: bytes, dtype: type) -> tuple[int, str]:
    """Slow path, errors only: finds the first line (1-based) with a token that is not a number."""
    convert = int if dtype is np.int64 else float
    # Tokens as the fast parser cuts them: bytes.split() splits on _WS_TABLE's ASCII
    # whitespace alone (str.split() also splits on \x1c-\x1f), and a number is ASCII
    # (float() would strip a token's Unicode spaces, such as U+0085, and accept it).
    for number, line in enumerate(data.split(b"\n"), start=1):
        for token in line.split():
            text = token.decode("utf-8", errors="replace")
            if not token.isascii():
                return number, text
            try:
                convert(text)
            except ValueError:
                return number, text
    return 0, ""  # unreachable when the fast parser failed


def table_from_tokens(path: Path, data: bytes, counts: np.ndarray,
                      columns: tuple[int, ...] | None, *, min_columns: int = 1,
                      dtype: type = np.float64, what: str = "numbers") -> Table:
    """Parses tokenised text (see tokenise) with a fixed column count into a Table.

    Args:
      path: the source file, for error messages.
      data: the file's bytes with comments blanked out.
      counts: (L,) tokens per line.
      columns: the accepted column counts, or None for any count >= `min_columns`; every
        non-blank row must have the first row's count.
      min_columns: the fewest columns accepted when `columns` is None.
      dtype: np.float64 or np.int64.
      what: how to name the values in error messages.

    Returns:
      Table with values (R, C) of `dtype` and the 1-based file line of each row.

    Raises:
      InputError: empty file, wrong column count, a token that is not a number.
    """
    rows = np.flatnonzero(counts)
    if rows.size == 0:
        raise InputError("empty file (no data rows)", path=path)
    ncols = int(counts[rows[0]])
    if columns is not None and ncols not in columns:
        want = " or ".join(str(c) for c in columns)
        raise InputError(f"expected {want} {what} per line, found {ncols}",
                         path=path, line=int(rows[0]) + 1)
    if columns is None and ncols < min_columns:
        raise InputError(f"expected at least {min_columns} {what} per line, found {ncols}",
                         path=path, line=int(rows[0]) + 1)
    bad = np.flatnonzero(counts[rows] != ncols)
    if bad.size:
        row = rows[bad[0]]
        raise InputError(f"expected {ncols} {what} per line like the first row, "
                         f"found {int(counts[row])}", path=path, line=int(row) + 1)
    try:
        values = np.array(data.split(), dtype=dtype)
    except (ValueError, OverflowError):
        line, token = _locate_bad_token(data, dtype)
        kind = "an integer" if dtype is np.int64 else "a number"
        raise InputError(f"{token!r} is not {kind}", path=path, line=line) from None
    return Table(values.reshape(rows.size, ncols), rows + 1)


def parse_table(path: Path, columns: tuple[int, ...], *, dtype: type = np.float64,
                what: str = "numbers") -> Table:
    """Reads and parses a numeric text file; see table_from_tokens."""
    data, counts = tokenise(read_bytes(path))
    return table_from_tokens(path, data, counts, columns, dtype=dtype, what=what)


def column_formats(columns: Sequence[np.ndarray]) -> list[str]:
    """The printf format that writes each (N,) column back exactly.

    Integer-valued columns (and integer dtypes) print as ``%d``; float32 columns with 9
    significant digits (``%.9g``); other floats with Python's shortest round-trip repr
    (``%r``, at most 17 digits): parsing the text gives back the same bits.
    """
    formats = []
    for col in columns:
        col = np.asarray(col)
        if np.issubdtype(col.dtype, np.integer) or col.dtype == np.bool_:
            formats.append("%d")
            continue
        with np.errstate(invalid="ignore"):
            integral = bool(np.all((col == np.round(col)) & (np.abs(col) < 2.0**53)
                                   & ~((col == 0) & np.signbit(col))))
        if integral:
            formats.append("%d")
        elif col.dtype.itemsize <= 4:
            formats.append("%.9g")
        else:
            formats.append("%r")
    return formats


def format_rows(columns: Sequence[np.ndarray], formats: Sequence[str],
                delimiter: str = " ") -> bytes:
    """C columns of N values -> text bytes, one row per line (column c formatted by formats[c]).

    Columns of up to 32-bit integers and floats go through one float64 array (exact for
    them); wider integers stay Python ints.
    """
    n = len(columns[0]) if columns else 0
    if n == 0:
        return b""
    line = delimiter.join(formats) + "\n"
    arrays = [np.asarray(c) for c in columns]
    if all(a.dtype.kind == "f" or a.dtype.itemsize <= 4 for a in arrays):
        # float64 holds every value exactly: one array, one tolist.
        cells = np.stack(arrays, axis=1).astype(np.float64)
    else:
        cells = np.empty((n, len(arrays)), dtype=object)
        for c, a in enumerate(arrays):
            cells[:, c] = a.tolist()
    return ((line * n) % tuple(cells.ravel().tolist())).encode("ascii")
