"""The input checks every entry point shares: clouds, index arrays, integer arguments.

Each rule lives here once, so a bad cloud gets the same clear `InputError` whether it goes to
the sampler, the network, a baseline or the orientation; ``name`` (a file or cloud name) is
put in front of the message.
"""

from __future__ import annotations

import math
import os
from typing import Any

import numpy as np

from jaxnormals.errors import InputError

__all__ = ["check_cloud", "check_indices", "check_int", "check_patch_overrides"]

Name = str | os.PathLike | None


def check_int(value: Any, what: str, least: int, *, name: Name = None) -> int:
    """`value` as an int, or InputError unless it is an integer >= `least`."""
    if isinstance(value, bool) or int(value) != value or value < least:
        raise InputError(f"{what} must be an integer >= {least}, got {value}", path=name)
    return int(value)


def check_patch_overrides(*, radius: Any = None, neighbours: Any = None,
                          name: Name = None) -> None:
    """Checks an override of a model's patches (None: not given); the inference settings'
    ranges are checked by `config.validate_inference`, the prediction's choices by
    `options.PredictOptions`.

    Args:
      radius: an absolute patch radius, a finite number > 0 (the cloud's units).
      neighbours: a neighbour count, an integer >= 3 (a plane needs 3 points).
      name: the file or cloud name, for messages.
    Raises:
      InputError: the first value out of its range, named.
    """
    if radius is not None and (isinstance(radius, bool) or not isinstance(radius, int | float)
                               or not 0 < radius < math.inf):
        raise InputError(f"radius must be a finite number > 0, got {radius}", path=name)
    if neighbours is not None:
        check_int(neighbours, "neighbours", 3, name=name)


def check_cloud(points: Any, normals: Any = None, *, name: Name = None, extent: bool = True,
                plane: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
    """Checks a cloud; returns its points as float64 and its normals as float32 (or None),
    both C-ordered (the inputs themselves where they already are: read, never written).

    Always: points of shape (N, 3), real and finite; normals (when given) of the same shape
    and finite. With `extent` (patches need a radius): at least one point and a non-zero
    bounding box. With `plane` (a normal needs a plane): at least 3 points, not all on one
    line (fewer points than a patch's K are fine: patches resample with replacement).

    Args:
      points: (N, 3) coordinates.
      normals: (N, 3) normals, or None.
      name: the file or cloud name, for messages.
      extent: require N >= 1 and a non-zero extent.
      plane: require N >= 3 and points spanning more than a line (implies `extent`).
    Returns:
      points (N, 3) float64, normals (N, 3) float32 or None.
    Raises:
      InputError: the first rule broken, named.
    """
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"points must have shape (N, 3), got {pts.shape}", path=name)
    if not np.issubdtype(pts.dtype, np.number) or np.iscomplexobj(pts):
        raise InputError(f"points must be real numbers, got dtype {pts.dtype}", path=name)
    # C order: NumPy's take/gather on a Fortran-ordered cloud (what column selection and
    # pandas give) copies the whole cloud on every call first.
    pts = np.asarray(pts, dtype=np.float64, order="C")
    n = pts.shape[0]
    least = 3 if plane else 1 if extent else 0
    if n < least:
        raise InputError(f"a cloud needs at least {least} point{'s' if least > 1 else ''} "
                         f"{'to estimate normals' if plane else 'to cut patches'}, got {n}"
                         + (" (the cloud is empty)" if n == 0 else ""), path=name)
    _check_finite(pts, "points", "coordinates", name)
    nrm = None
    if normals is not None:
        nrm = np.asarray(normals)
        if nrm.ndim != 2 or nrm.shape[1] != 3:
            raise InputError(f"normals must have shape (N, 3), got {nrm.shape}", path=name)
        if nrm.shape[0] != n:
            raise InputError(f"{nrm.shape[0]} normals for {n} points: normals must have the "
                             f"shape of the points", path=name)
        nrm = np.asarray(nrm, dtype=np.float32, order="C")
        _check_finite(nrm, "normals", "components", name)
    if extent or plane:
        diag = float(np.linalg.norm(pts.max(axis=0) - pts.min(axis=0)))
        if diag <= 0.0:
            raise InputError("the cloud has zero extent (all points coincide)", path=name)
        if plane:
            centred = (pts - pts.mean(axis=0)) / diag
            sv = np.linalg.svd(centred.T @ centred / n, compute_uv=False)
            if sv[1] <= 1e-12 * sv[0]:
                raise InputError("all points lie on one line: a normal is undefined",
                                 path=name)
    return pts, nrm


def _check_finite(a: np.ndarray, what: str, parts: str, name: Name) -> None:
    bad = ~np.isfinite(a).all(axis=1)
    if bad.any():
        raise InputError(f"{int(bad.sum())} {what} have NaN or infinite {parts} (first: "
                         f"{what[:-1]} {int(np.argmax(bad))}, 0-based); they must be finite",
                         path=name)


def check_indices(indices: Any, n: int, *, what: str = "indices", allow_empty: bool = True,
                  name: Name = None) -> np.ndarray:
    """Checks an index array into a cloud of `n` points; returns it as (M,) int64.

    Args:
      indices: (M,) integer indices, each in [0, n).
      n: the number of points indexed.
      what: the argument's name, for messages (e.g. "query_indices").
      allow_empty: whether M = 0 is allowed.
      name: the file or cloud name, for messages.
    Raises:
      InputError: not 1-D, not integers, empty (unless allowed) or out of range.
    """
    idx = np.asarray(indices)
    if idx.ndim != 1 or (idx.size == 0 and not allow_empty):
        raise InputError(f"{what} must be a {'' if allow_empty else 'non-empty '}1-D index "
                         f"array, got shape {idx.shape}", path=name)
    if idx.size and not np.issubdtype(idx.dtype, np.integer):
        raise InputError(f"{what} must be integers, got dtype {idx.dtype}", path=name)
    idx = idx.astype(np.int64)
    bad = (idx < 0) | (idx >= n)
    if bad.any():
        raise InputError(f"{what}: index {int(idx[np.argmax(bad)])} out of range [0, {n})",
                         path=name)
    return idx
