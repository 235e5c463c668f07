"""Whole-file reads and atomic writes, with errors that name the file."""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

from jaxnormals.errors import InputError

__all__ = ["atomic_write", "read_bytes"]


def read_bytes(path: Path) -> bytes:
    """Reads a whole file, turning a missing or unreadable file into an InputError."""
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise InputError("file not found", path=path) from None
    except IsADirectoryError:
        raise InputError("is a folder, expected a file", path=path) from None
    except OSError as exc:
        raise InputError(f"cannot read file ({exc.strerror})", path=path) from None


def atomic_write(path: str | os.PathLike, data: bytes, *, make_parents: bool = False) -> None:
    """Writes bytes to `path` via a temporary file in the same folder and os.replace.

    Readers never see a half-written file, and an error or an interrupt (even during
    os.replace) leaves no temporary file behind. A missing parent folder is an error
    unless `make_parents`. An OSError becomes an InputError naming the file. The file gets
    the permissions a plain ``open(path, "wb")`` would give it: an existing file's mode, or
    0o666 less the process umask (mkstemp's own 0o600 would hide outputs from other users).
    """
    path = Path(path)
    tmp = None
    try:
        if make_parents:
            path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix="." + path.name + ".", suffix=".tmp", dir=path.parent)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, _mode_for(path))
        os.replace(tmp, path)
        tmp = None
    except OSError as exc:
        raise InputError(f"cannot write file ({exc.strerror or exc})", path=path) from None
    finally:
        if tmp is not None:
            with contextlib.suppress(OSError):
                os.unlink(tmp)


def _umask() -> int:
    """The process umask, read without changing it where Linux allows (os.umask sets it)."""
    with contextlib.suppress(OSError, ValueError):
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _mode_for(path: Path) -> int:
    """The permission bits `path` keeps (it exists) or gets (a new file)."""
    try:
        return path.stat().st_mode & 0o7777
    except OSError:
        return 0o666 & ~_umask()
