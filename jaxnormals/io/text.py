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
import hashlib
import re
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from jaxnormals.errors import InputError
from jaxnormals.io.atomic import read_bytes
from jaxnormals.io.cloud import (
    DEFAULT_NORMAL_NAMES,
    Cloud,
    Columns,
    assign_columns,
    check_column_names,
    cloud_from_table,
    ordered_columns,
)
from jaxnormals.io.table import column_formats, format_rows, table_from_tokens, tokenise

__all__ = ["TEXT_EXTENSIONS", "TextLayout", "may_be_cloud", "read_text", "text_bytes"]

TEXT_EXTENSIONS = (".xyz", ".pts", ".txt", ".csv")
# How much of a text file `may_be_cloud` reads: a cloud's first row comes long before.
SNIFF_BYTES = 1 << 20
_SEPARATORS = (",", ";")
_WHAT = "numbers (x y z, then any other columns)"
_LAST_GAP = re.compile(rb"(\s+)\S+$")


@dataclasses.dataclass(frozen=True)
class TextLayout:
    """How a text cloud was written: what its writer needs to write it the same way.

    Attributes:
      columns: the meaning of each column.
      delimiter: " ", "\\t", "," or ";".
      header: the file had a header line (the names in `columns`).
      count_line: the file (a ``.pts``) started with its point count.
      comments: the comment lines before the data, without their newline.
      raw: the file's bytes as read.
      rows: (N,) 0-based line of each data row in `raw`.
      header_line: the 0-based line whose names the normal names extend (the header), or
        None (no header, or a stray first line that --columns overrides).
      count_index: the 0-based line of a ``.pts`` count, or None.
      digest: `_digest` of the points and fields as read (unchanged: lines written as read).
    """

    columns: Columns
    delimiter: str
    header: bool
    count_line: bool
    comments: tuple[str, ...]
    raw: bytes = dataclasses.field(default=b"", repr=False)
    rows: np.ndarray | None = dataclasses.field(default=None, repr=False)
    header_line: int | None = None
    count_index: int | None = None
    digest: bytes = b""


def _digest(points: np.ndarray, fields: Mapping[str, np.ndarray]) -> bytes:
    """A hash of the coordinates and every field (names, dtypes, values)."""
    h = hashlib.blake2b(digest_size=20)
    for name, values in (("", points), *fields.items()):
        values = np.ascontiguousarray(values)
        h.update(f"{name}\0{values.dtype.str}{values.shape}\0".encode())
        h.update(values.tobytes())
    return h.digest()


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


def may_be_cloud(path: Path) -> bool:
    """Whether a text file may hold a cloud: a line of its first SNIFF_BYTES, outside
    ``#`` comments, holds three numbers or names x, y and z (a header). A note, a list of
    names (PCPNet's ``testset_all.txt``) or a column of labels does not: a folder's such
    files are not point clouds. True where the file cannot be read (reading it says why).
    """
    try:
        with open(path, "rb") as f:
            seen = 0
            # Line by line, so that a cloud is told by its first rows, not its first MiB
            # (readline's bound: a file of one endless line is not read whole).
            while line := f.readline(SNIFF_BYTES - seen + 1):
                seen += len(line)
                if seen > SNIFF_BYTES:
                    return False  # a line cut at the limit
                content = line.split(b"#", 1)[0]
                for sep in _SEPARATORS:
                    content = content.replace(sep.encode(), b" ")
                tokens = content.split()
                if sum(_is_number(t) for t in tokens) >= 3:
                    return True
                if {b"x", b"y", b"z"} <= {t.strip(b"/\"'").lower() for t in tokens}:
                    return True
    except OSError:
        return True
    return False


def _fill_empty_cells(raw: bytes, delimiter: str) -> bytes:
    """A delimited file with every empty cell (``1,2,3,,,``) made ``nan``.

    A delimiter that ends every data line (``1,2,3,``), or ends a line one cell longer than
    the header, closes the row rather than starting an empty cell. Files without an empty
    cell are returned as they are.
    """
    d = re.escape(delimiter.encode())
    if not re.search(rb"%s[ \t]*(?:%s|\r?$|#)|^[ \t]*%s" % (d, d, d), raw, re.MULTILINE):
        return raw
    sep = delimiter.encode()
    lines = raw.split(b"\n")
    split = [line.split(b"#", 1) for line in lines]
    cells = [parts[0].rstrip(b"\r").split(sep) if parts[0].strip() else [] for parts in split]
    filled = [c for c in cells if c]
    header = None
    if filled and not all(_is_number(t) for t in b" ".join(filled[0]).split()):
        header = len(filled[0])
        filled = filled[1:]
    closing = header is None and all(c[-1].strip() == b"" for c in filled if len(c) > 1)
    out = []
    for line, parts, row in zip(lines, split, cells, strict=True):
        if len(row) < 2 or (header is not None and row is cells[0]):
            out.append(line)
            continue
        if row[-1].strip() == b"" and (closing or (header is not None
                                                   and len(row) == header + 1)):
            row = row[:-1]
        cr = b"\r" if parts[0].endswith(b"\r") else b""
        text = sep.join(c if c.strip() else b"nan" for c in row) + cr
        out.append(text if len(parts) == 1 else text + b"#" + parts[1])
    return b"\n".join(out)


def read_text(path: Path, ext: str, *, columns: Sequence[str] | None = None,
              normals: str = "keep") -> Cloud:
    """Reads a text cloud (see the module docstring).

    Args:
      path: the file.
      ext: its lower-case extension (``.pts`` allows a count line).
      columns: the name of every column (overrides a header line), or None.
      normals: ``"keep"`` (checked) or ``"replace"`` (read for the layout only; the cloud's
        normals are None), see `jaxnormals.io.cloud.NORMALS_MODES`. Empty cells of a
        delimited file read as NaN.
    Returns:
      Cloud with float64 points and fields, float32 unit normals or None, a TextLayout.
    Raises:
      InputError: naming the file and line: empty file, ragged rows, a token that is not a
        number, fewer than 3 columns, a header or `columns` that names no x/y/z or names a
        different number of columns, NaN/inf coordinates, NaN or zero-length normals to be
        kept (naming the column and row).
    """
    raw = read_bytes(path)
    delimiter, comments = _layout_of(raw)
    data = raw
    if delimiter in _SEPARATORS:
        data = _fill_empty_cells(raw, delimiter).replace(delimiter.encode(), b" ")
    data, counts = tokenise(data)
    rows = np.flatnonzero(counts)
    count_line = False
    count_index = None
    if ext == ".pts" and rows.size > 1 and counts[rows[0]] == 1:
        count_index = int(rows[0])
        data, counts = _blank(data, counts, count_index)  # the point count
        rows, count_line = rows[1:], True
    names = None if columns is None else check_column_names(columns, path=path)
    header = False
    header_line = None
    if rows.size:
        first = int(rows[0])
        tokens = _line(data, first).split()
        if not all(_is_number(t) for t in tokens):
            header = True
            found = tuple(t.decode("utf-8", errors="replace") for t in tokens)
            if names is None:
                names = check_column_names(found, path=path, source=f"header line {first + 1}")
            if len(found) == len(names):  # a header (else a stray line --columns overrides)
                header_line = first
            data, counts = _blank(data, counts, first)
            rows = rows[1:]
    if names is not None and rows.size and counts[rows[0]] != len(names):
        source = "the header line" if columns is None else "columns"
        raise InputError(f"{source} names {len(names)} columns but the data has "
                         f"{int(counts[rows[0]])}", path=path, line=int(rows[0]) + 1)
    table = table_from_tokens(path, data, counts, None, min_columns=3, what=_WHAT)
    meaning = assign_columns(table.values, names)
    layout = TextLayout(meaning, delimiter, header, count_line, comments, raw, table.lines - 1,
                        header_line, count_index)
    cloud = cloud_from_table(path, table.values, table.lines, meaning,
                             dtype=np.dtype(np.float64), layout=layout, normals=normals)
    layout = dataclasses.replace(layout, digest=_digest(cloud.points, cloud.fields))
    return dataclasses.replace(cloud, layout=layout)


def _quoted(header: bytes, names: Sequence[str]) -> list[bytes]:
    """`names` in the style of `header`'s first name (quoted ``"x"`` or ``'x'``, or bare)."""
    token = header.split(b"#", 1)[0].strip()[:1]
    quote = token if token in (b'"', b"'") else b""
    return [quote + n.encode("utf-8") + quote for n in names]


def _insert(line: bytes, cells: Sequence[bytes], sep: bytes, ncols: int) -> bytes:
    """`line` with `cells` after its last value (before trailing spaces, ``\\r``, a comment,
    and a delimiter that closes a row of `ncols` values, ``1,2,3,``), each after `sep` (for
    whitespace files: the whitespace before the line's last value, a tab or a space)."""
    content, hash_, comment = line.partition(b"#")
    body = content.rstrip()
    end = len(body)
    if sep.strip():
        if body.endswith(sep) and body.count(sep) == ncols:
            end -= len(sep)
    else:
        last = _LAST_GAP.search(body)
        sep = b"\t" if last is not None and last.group(1) == b"\t" else b" "
    return body[:end] + b"".join(sep + c for c in cells) + content[end:] + hash_ + comment


def _replace_cells(line: bytes, sep: bytes, where: Sequence[int],
                   cells: Sequence[bytes]) -> bytes:
    """`line` with its values at 0-based columns `where` replaced by `cells`, every other
    character as it was (an empty cell of a delimited line is filled)."""
    content, hash_, comment = line.partition(b"#")
    if sep.strip():
        parts = content.split(sep)
        for c, cell in zip(where, cells, strict=True):
            parts += [b""] * (c + 1 - len(parts))  # a row shortened by a closing delimiter
            old = parts[c]
            body = old.strip()
            if body:
                i = old.index(body)
                parts[c] = old[:i] + cell + old[i + len(body):]
            else:
                parts[c] = cell + (b"\r" if old.endswith(b"\r") else b"")
        return sep.join(parts) + hash_ + comment
    pieces = re.split(rb"(\s+)", content)  # values at the even positions
    values = [i for i in range(0, len(pieces), 2) if pieces[i]]
    for c, cell in zip(where, cells, strict=True):
        pieces[values[c]] = cell
    return b"".join(pieces) + hash_ + comment


def _exact_bytes(cloud: Cloud, layout: TextLayout, ext: str) -> bytes:
    """The input's bytes, each data line with the normals appended or put in place."""
    lines = layout.raw.split(b"\n")
    if layout.count_index is not None and ext != ".pts":
        lines[layout.count_index] = None  # type: ignore[call-overload]
    if cloud.normals is not None:
        nrm = np.asarray(cloud.normals)
        cols = [nrm[:, i] for i in range(3)]
        sep = layout.delimiter.encode()
        plain = re.escape(sep) if sep.strip() else rb"[ \t]"
        if layout.columns.normals is None and \
                (sep.strip() or b"\t" not in layout.raw) and \
                not re.search(rb"[#\r]|(?:%s)(?:\n|$)" % plain, layout.raw):
            # Nothing to step around (comments, \r, closing delimiters): append whole rows.
            sep = sep if sep.strip() else b" "
            tails = format_rows(cols, column_formats(cols), sep.decode()).split(b"\n")
            for row, tail in zip(layout.rows.tolist(), tails, strict=False):
                lines[row] += sep + tail
            cells = None
        else:
            cells = format_rows(cols, column_formats(cols), "\n").split(b"\n")[:-1]
            cells = [cells[i::3] for i in range(3)]
        ncols = len(layout.columns.names)
        where = layout.columns.normals
        if where is None:
            if cells is not None:
                for row, a, b, c in zip(layout.rows.tolist(), *cells, strict=True):
                    lines[row] = _insert(lines[row], (a, b, c), sep, ncols)
            if layout.header_line is not None:
                head = lines[layout.header_line]
                lines[layout.header_line] = _insert(
                    head, _quoted(head, DEFAULT_NORMAL_NAMES), sep, ncols)
        else:
            for row, a, b, c in zip(layout.rows.tolist(), *cells, strict=True):
                lines[row] = _replace_cells(lines[row], sep, where, (a, b, c))
    return b"\n".join(line for line in lines if line is not None)


def text_bytes(cloud: Cloud, ext: str) -> bytes:
    """The text file of `cloud`: when read from text, its input's characters line for line
    (normals appended or put in place) if the points and fields are as read, else in its
    input's layout (delimiter, header, comments, column order)."""
    layout = cloud.layout if isinstance(cloud.layout, TextLayout) else None
    if layout is not None and layout.rows is not None \
            and len(layout.rows) == len(cloud.points) \
            and _digest(np.asarray(cloud.points), cloud.fields) == layout.digest:
        return _exact_bytes(cloud, layout, ext)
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
