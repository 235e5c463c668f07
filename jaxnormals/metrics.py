"""The PCPNet evaluation protocol: unoriented angle errors, per-cloud RMSE, category tables.

Per test cloud the error at each evaluated point is ``degrees(arccos(|<n, n_hat>|))`` with
both normals normalised; the cloud's score is the RMSE of those angles; a category's score
is the mean of its clouds' RMSE; ``Average`` is the mean of the category scores present.
These are the numbers only; `jaxnormals.evaluation.reports` formats and writes the tables.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence

import numpy as np

from jaxnormals.errors import InputError

__all__ = [
    "AVERAGE",
    "CATEGORY_ORDER",
    "angle_errors_deg",
    "category_table",
    "ordered_categories",
    "pgp",
    "plane_accuracy",
    "rmse_deg",
]

#: The benchmark's test categories, in table order (same names as the PCPNet dataset module).
CATEGORY_ORDER: tuple[str, ...] = ("No noise", "Low", "Med", "High", "Gradient", "Stripes")
#: Name of the table's last row: the mean of the category values present.
AVERAGE = "Average"


def _normals_pair(pred, true) -> tuple[np.ndarray, np.ndarray]:
    p = np.asarray(pred, dtype=np.float64)
    t = np.asarray(true, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape != t.shape:
        raise InputError(f"pred and true must both have shape (M, 3), got {p.shape} and {t.shape}")
    for name, a in (("pred", p), ("true", t)):
        if not np.all(np.isfinite(a)):
            bad = int(np.flatnonzero(~np.isfinite(a).all(axis=1))[0])
            raise InputError(f"{name} normals contain NaN or infinite values (first at row {bad})")
    return p, t


def angle_errors_deg(pred, true) -> np.ndarray:
    """Unoriented angle between predicted and true normals, per point.

    Args:
      pred: (M, 3) float predicted normals, any length (normalised here).
      true: (M, 3) float reference normals, any length.

    Returns:
      (M,) float64 angles in degrees, in [0, 90]; a zero-length vector on either side counts
      as 90 degrees (no NaN). Flipping the sign of either normal changes nothing.

    Raises:
      InputError: mismatched shapes or non-finite values.
    """
    p, t = _normals_pair(pred, true)
    denom = np.linalg.norm(p, axis=1) * np.linalg.norm(t, axis=1)
    dot = np.abs(np.einsum("mj,mj->m", p, t))
    cos = np.divide(dot, denom, out=np.zeros_like(dot), where=denom > 0)
    return np.degrees(np.arccos(np.clip(cos, 0.0, 1.0)))


def rmse_deg(pred, true) -> float:
    """Root-mean-square unoriented angle error, degrees: ``sqrt(mean(angle^2))``.

    Args:
      pred: (M, 3) float predicted normals, M >= 1.
      true: (M, 3) float reference normals.

    Returns:
      float, degrees.
    """
    err = angle_errors_deg(pred, true)
    if err.size == 0:
        raise InputError("cannot take the RMSE of zero points")
    return float(np.sqrt(np.mean(err * err)))


def pgp(pred, true, *, thresholds: Sequence[float] = (5.0, 10.0)) -> dict[float, float]:
    """Percentage of good points: share of points whose angle error is <= each threshold.

    Args:
      pred: (M, 3) float predicted normals, M >= 1.
      true: (M, 3) float reference normals.
      thresholds: angles in degrees.

    Returns:
      dict threshold (degrees) -> percentage in [0, 100].
    """
    err = angle_errors_deg(pred, true)
    if err.size == 0:
        raise InputError("cannot take the PGP of zero points")
    return {float(th): float(100.0 * np.mean(err <= th)) for th in thresholds}


def plane_accuracy(logits, labels) -> float:
    """Fraction of patch points whose predicted plane membership ``logit > 0`` equals the label.

    Args:
      logits: (M, K) float point logits (M patches of K points).
      labels: (M, K) bool or {0, 1} labels (1 = on the local plane).

    Returns:
      float in [0, 1], over all M * K points.
    """
    lg = np.asarray(logits)
    lb = np.asarray(labels)
    if lg.shape != lb.shape or lg.ndim != 2 or lg.size == 0:
        raise InputError(f"logits and labels must have the same non-empty (M, K) shape, "
                         f"got {lg.shape} and {lb.shape}")
    return float(np.mean((lg > 0) == (lb > 0.5)))


def ordered_categories(names: Iterable[str]) -> list[str]:
    """Category names in table order: ``CATEGORY_ORDER`` first, then the others as given
    (without ``Average`` and repeats)."""
    names = list(dict.fromkeys(names))
    known = [c for c in CATEGORY_ORDER if c in names]
    return known + [c for c in names if c not in CATEGORY_ORDER and c != AVERAGE]


def category_table(per_cloud_rmse: Mapping[str, float],
                   categories: Mapping[str, Sequence[str]]) -> dict[str, float]:
    """Per-category mean of the clouds' RMSE, plus ``Average`` over the categories present.

    Args:
      per_cloud_rmse: cloud name -> RMSE in degrees.
      categories: category name -> list of cloud names (a category with no clouds, or
        not in the mapping, is left out of the table).

    Returns:
      dict category -> degrees, in ``CATEGORY_ORDER`` (then any other categories), ending
      with ``"Average"``; empty when no category has clouds.

    Raises:
      InputError: some listed clouds have no result (they are named).
    """
    missing = sorted({c for clouds in categories.values() for c in clouds
                      if c not in per_cloud_rmse})
    if missing:
        shown = ", ".join(missing[:10]) + (f" (and {len(missing) - 10} more)"
                                           if len(missing) > 10 else "")
        raise InputError(f"{len(missing)} cloud(s) have no result: {shown}")
    table: dict[str, float] = {}
    for cat in ordered_categories(categories):
        clouds = list(categories[cat])
        if clouds:
            table[cat] = float(np.mean([float(per_cloud_rmse[c]) for c in clouds]))
    if table:
        table[AVERAGE] = float(np.mean(list(table.values())))
    return table
