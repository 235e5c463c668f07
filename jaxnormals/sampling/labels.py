"""LPFC main-plane labels of patch points (the Local Plane Features Constraint)."""

from __future__ import annotations

import numpy as np


def plane_labels(center_normals: np.ndarray, point_normals: np.ndarray,
                 theta: float | np.ndarray) -> np.ndarray:
    """LPFC main-plane labels of patch points (pure NumPy).

    ``P_j = min(||n_j - n_t||, ||n_j + n_t||)``, rescaled over the patch's K points as
    ``(P - min P) / (max P - min P + 0.01)``; ``Y_j = 1`` if ``P_j <= theta`` else 0.
    Invariant to the sign of every normal.

    Args:
      center_normals: (..., 3) float, the centre normal n_t of each patch.
      point_normals: (..., K, 3) float, the normals n_j of the patch points.
      theta: threshold, a float or an array broadcastable to the leading shape ``...``
        (e.g. shape (S,) for point normals of shape (B, S, K, 3)).
    Returns:
      (..., K) float32 labels in {0, 1}.
    """
    nt = np.asarray(center_normals, dtype=np.float32)
    nj = np.asarray(point_normals, dtype=np.float32)
    # min(|n_j - n_t|^2, |n_j + n_t|^2) = |n_j|^2 + |n_t|^2 - 2 |n_j . n_t|.
    dot = np.einsum("...kc,...c->...k", nj, nt)
    dev2 = np.einsum("...kc,...kc->...k", nj, nj)
    dev2 += np.einsum("...c,...c->...", nt, nt)[..., None]
    dev2 -= 2 * np.abs(dot)
    np.maximum(dev2, 0, out=dev2)
    # (P_j - lo) / (hi - lo + 0.01) <= theta  <=>  P_j <= lo + theta (hi - lo + 0.01),
    # compared on squares so that only the per-patch lo and hi need a square root.
    lo = np.sqrt(dev2.min(axis=-1, keepdims=True))
    hi = np.sqrt(dev2.max(axis=-1, keepdims=True))
    th = np.asarray(theta, dtype=np.float32)[..., None]
    bound = lo + th * (hi - lo + np.float32(0.01))
    bound2 = np.where(bound >= 0, bound * bound, np.float32(-1))
    return (dev2 <= bound2).astype(np.float32)
