"""Process settings for the command lines: glibc's malloc kept from returning memory.

With glibc's default malloc settings, each call of the compiled network frees its
activation buffers back to the kernel (large blocks are mmap'ed and unmapped; the heap top
is trimmed), and the next call faults every page in again, zero-filled by the kernel: on
the shipped model 48,107 page faults per 64-patch batch, and in a 50k-point
`jaxnormals predict` 36% of the CPU time in the kernel (18.7 million faults); with these
settings 1.8% (0.25 million): `bench/predict_profile.py`, `bench/README.md`.
`tune_malloc` raises the three thresholds that govern this, so freed blocks stay in the
process and are reused; the peak memory is unchanged (what is kept was in use).

The command line (`jaxnormals.cli.main`) calls it at start; a library user can call it
too, or set glibc's own ``MALLOC_MMAP_THRESHOLD_``/``MALLOC_TRIM_THRESHOLD_``/
``MALLOC_TOP_PAD_`` variables. ``JAXNORMALS_MALLOC=default`` in the environment keeps
glibc's defaults.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os

__all__ = ["MALLOC_SETTINGS", "tune_malloc"]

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
