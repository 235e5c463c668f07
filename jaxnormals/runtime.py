"""Process settings for the command lines: glibc's malloc kept from returning memory, and
its large blocks on transparent huge pages.

With glibc's default malloc settings, each call of the compiled network frees its
activation buffers back to the kernel (large blocks are mmap'ed and unmapped; the heap top
is trimmed), and the next call faults every page in again, zero-filled by the kernel: a
large share of a prediction's CPU time goes to the kernel (measured by
`bench/predict_profile.py`; figures in `bench/README.md`). `tune_malloc` raises the three
thresholds that govern this, so freed blocks stay in the process and are reused; the peak
memory is unchanged (what is kept was in use).

The command line (`jaxnormals.cli.main`) calls it at start; a library user can call it
too, or set glibc's own ``MALLOC_MMAP_THRESHOLD_``/``MALLOC_TRIM_THRESHOLD_``/
``MALLOC_TOP_PAD_`` variables. ``JAXNORMALS_MALLOC=default`` in the environment keeps
glibc's defaults.

Blocks above 32 MiB (glibc's largest mmap threshold) are mapped afresh whatever the
thresholds, in 4 KiB pages: a paper-width train step's activations are such blocks.
glibc's ``glibc.malloc.hugetlb=1`` tunable maps them on transparent huge pages (2 MiB), but
glibc reads it only when a process starts, so `restart_with_huge_pages` re-executes the
command with it set; the entry points (`jaxnormals`, train.py, evaluate.py) call it first.
If the re-execution fails, the command goes on without huge pages.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys
from collections.abc import Callable

__all__ = ["HUGE_PAGES_TUNABLE", "MALLOC_SETTINGS", "restart_with_huge_pages", "tune_malloc"]

# glibc >= 2.35: madvise(MADV_HUGEPAGE) on malloc's mmap'ed blocks.
HUGE_PAGES_TUNABLE = "glibc.malloc.hugetlb=1"
_THP_ENABLED = "/sys/kernel/mm/transparent_hugepage/enabled"

# mallopt parameters (glibc's malloc.h) and the values set.
_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3
MALLOC_SETTINGS = {
    # Blocks up to 32 MiB (glibc's largest allowed threshold) come from the heap, not mmap.
    "M_MMAP_THRESHOLD": (_M_MMAP_THRESHOLD, 32 << 20),
    # Free memory at the heap top is handed back only beyond 256 MiB ...
    "M_TRIM_THRESHOLD": (_M_TRIM_THRESHOLD, 256 << 20),
    # ... and the heap grows 64 MiB at a time (in threads' arenas too).
    "M_TOP_PAD": (_M_TOP_PAD, 64 << 20),
}
_USER_SETTINGS = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "MALLOC_TOP_PAD_")


def tune_malloc(environ: dict[str, str] | None = None) -> bool:
    """Sets MALLOC_SETTINGS through glibc's ``mallopt``, for the rest of the process.

    Does nothing (returns False) when ``JAXNORMALS_MALLOC=default`` or one of glibc's
    MALLOC_*_ variables is set in `environ` (default ``os.environ``: the user's choice
    wins), or when the C library has no ``mallopt`` (not glibc, e.g. macOS).

    Returns:
      True when every setting was accepted.
    """
    env = os.environ if environ is None else environ
    if env.get("JAXNORMALS_MALLOC", "") == "default" or any(k in env for k in _USER_SETTINGS):
        return False
    try:
        mallopt = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    accepted = [mallopt(param, value) == 1 for param, value in MALLOC_SETTINGS.values()]
    return all(accepted)


def _glibc_version() -> tuple[int, int] | None:
    try:
        name, version = os.confstr("CS_GNU_LIBC_VERSION").split()
        major, minor = version.split(".")[:2]
        return (int(major), int(minor)) if name == "glibc" else None
    except (AttributeError, ValueError, OSError):
        return None


def huge_pages_wanted(environ: dict[str, str] | None = None, *,
                      thp_file: str = _THP_ENABLED) -> bool:
    """Whether this process should be restarted with HUGE_PAGES_TUNABLE: glibc >= 2.35, the
    kernel's transparent huge pages in ``madvise`` mode (with ``always`` they are used
    already, with ``never`` not at all), the tunable not yet in ``GLIBC_TUNABLES``, and
    neither ``JAXNORMALS_MALLOC=default`` nor ``JAXNORMALS_HUGE_PAGES=0`` set."""
    env = os.environ if environ is None else environ
    if env.get("JAXNORMALS_MALLOC", "") == "default" or env.get("JAXNORMALS_HUGE_PAGES") == "0":
        return False
    if "glibc.malloc.hugetlb" in env.get("GLIBC_TUNABLES", ""):
        return False
    version = _glibc_version()
    if version is None or version < (2, 35):
        return False
    try:
        with open(thp_file) as f:
            return "[madvise]" in f.read()
    except OSError:
        return False


def restart_with_huge_pages(*, execv: Callable[[str, list[str]], None] | None = None) -> None:
    """Re-executes the running command (``sys.orig_argv``) with HUGE_PAGES_TUNABLE added to
    ``GLIBC_TUNABLES`` when `huge_pages_wanted`; otherwise returns at once. Call it first in
    a command's entry point, never from a function a library user calls (it replaces the
    process). `execv` is for tests (None: ``os.execv``, looked up at the call).

    The restart never stops the command: when `execv` fails (an ``OSError``, e.g. a
    ``PermissionError`` where the interpreter is not executable by this user), the
    environment is put back as it was, one line says so on stderr, and the command goes on
    in this process with glibc's default pages."""
    if not huge_pages_wanted():
        return
    before = os.environ.get("GLIBC_TUNABLES")
    os.environ["GLIBC_TUNABLES"] = f"{before}:{HUGE_PAGES_TUNABLE}" if before \
        else HUGE_PAGES_TUNABLE
    sys.stdout.flush()
    sys.stderr.flush()
    try:
        (os.execv if execv is None else execv)(sys.executable, list(sys.orig_argv))
    except OSError as err:
        if before is None:
            os.environ.pop("GLIBC_TUNABLES", None)
        else:
            os.environ["GLIBC_TUNABLES"] = before
        print(f"jaxnormals: going on without huge pages (could not restart "
              f"{sys.executable}: {err.strerror or err})", file=sys.stderr)
