"""Value checks shared by the readers and writers."""

from __future__ import annotations

import numpy as np

from jaxnormals.errors import InputError

__all__ = ["NOT_REPRESENTABLE", "check_array", "representable", "unit"]

NOT_REPRESENTABLE = "NaN or infinite value (or beyond float32's range, |v| > 3.4e38)"


def representable(values: np.ndarray) -> np.ndarray:
    """(N, C) -> (N,) rows that are finite and within float32's range (1e300 would overflow
    the patch computations)."""
    return (np.abs(values) <= np.finfo(np.float32).max).all(axis=1)


def unit(normals: np.ndarray) -> np.ndarray:
    """(N, 3) -> (N, 3) float32 rows scaled to unit length (rows must be non-zero)."""
    normals = np.asarray(normals, dtype=np.float64)
    return (normals / np.linalg.norm(normals, axis=1, keepdims=True)).astype(np.float32)


def check_array(values: np.ndarray | None, shape_tail: tuple[int, ...], what: str,
                n: int | None = None) -> np.ndarray | None:
    """Validates an in-memory array before writing; raises InputError naming `what`."""
    if values is None:
        return None
    values = np.asarray(values)
    if values.ndim != 1 + len(shape_tail) or values.shape[1:] != shape_tail:
        raise InputError(f"{what}: expected shape (N, {', '.join(map(str, shape_tail))}), "
                         f"got {values.shape}")
    if n is not None and values.shape[0] != n:
        raise InputError(f"{what}: {values.shape[0]} rows but there are {n} points")
    if not np.isfinite(values).all():
        raise InputError(f"{what}: NaN or infinite value")
    return values
