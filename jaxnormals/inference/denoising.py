"""The denoised view: the network a second time, on the cloud with its noise across the
surface projected away, averaged in where the gate reads the larger scales.

Under noise the network's error is the noise inside its patch, and no rule read from its
outputs or from the raw points moves it (MODEL_CARD.md: the gate retrained, a robust refit,
wider filters). A second look at a smoother patch does: every cloud point is moved onto the
PCA plane of its `k` nearest points (`baselines.pca_projection`, one step of a moving-least-
squares projection), the network runs at the same query points of that cloud, and its normal
is averaged with the first one by the gate's weight of the scales after the first
(`filtering.filter_weight`, the neighbour filter's blend); the view runs in one PCA frame
(`inference.frame_flips` is for the first pass):

    n = (own + w * view) / |own + w * view|     (view sign-aligned to own)

The projection rounds creases and small features, so the view alone is worse on clean
surfaces; where the gate picks the small scale (clean surfaces, creases) w is near 0, and
below `inference.denoise_min_weight` the view does not run. Knn models only: a knn patch
depends on its centre alone, so the view of a point is the same whichever points are asked
for with it.
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np
from scipy.spatial import cKDTree

from jaxnormals import baselines
from jaxnormals.config import InferenceConfig
from jaxnormals.inference.models import Model
from jaxnormals.inference.prediction import run_network
from jaxnormals.sampling import PatchSampler

__all__ = ["blend", "projected_cloud", "runs_on", "view_rows", "with_view"]

# Query points per piece of the projection (bounds memory to piece * k points).
PROJECTION_PIECE = 8192


def runs_on(k: int, neighbourhood: str, num_points: int) -> bool:
    """Whether the view of `k`-point planes runs on a cloud of `num_points` points cut into
    `neighbourhood` patches."""
    return k > 0 and neighbourhood == "knn" and num_points >= k


def projected_cloud(points: np.ndarray, tree: cKDTree, k: int, *,
                    name: str | os.PathLike | None = None) -> np.ndarray:
    """(N, 3) float64 (as the sampler keeps a cloud: far from the origin, a georeferenced
    scan's float32 coordinates would be metres apart): every point of the (N, 3) cloud moved
    onto the PCA plane of its `k` nearest points (itself included); `tree` is the cloud's
    cKDTree."""
    return baselines.pca_projection(points, k=k, tree=tree, workers=-1,
                                    chunk=PROJECTION_PIECE, source=name, checked=True)


def view_rows(weight: np.ndarray, min_weight: float) -> np.ndarray:
    """Indices of the (M,) `weight` rows (the gate's weight of the larger scales) above
    `min_weight`: where the view runs."""
    return np.flatnonzero(np.asarray(weight) > min_weight)


def blend(own: np.ndarray, view: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """(M, 3) float32 unit normals: `own` and the sign-aligned `view` (both (M, 3) unit
    normals) averaged with weights 1 and `weight` (M,), in [0, 1]."""
    own = np.asarray(own, dtype=np.float64)
    view = np.asarray(view, dtype=np.float64)
    view = np.where(np.sum(own * view, axis=1, keepdims=True) < 0, -view, view)
    w = np.clip(np.asarray(weight, dtype=np.float64), 0.0, 1.0)[:, None]
    mean = own + w * view
    # Never zero: the aligned view has a non-negative dot with own and w <= 1.
    mean /= np.linalg.norm(mean, axis=1, keepdims=True)
    return mean.astype(np.float32)


def with_view(model: Model, sampler: PatchSampler, query: np.ndarray, normals: np.ndarray,
              weight: np.ndarray, settings: InferenceConfig, *,
              view_sampler: PatchSampler | None = None, batch_size: int = 64, seed: int = 0,
              name: str | os.PathLike | None = None,
              radius: float | None = None, neighbours: int | None = None
              ) -> tuple[np.ndarray, PatchSampler | None]:
    """The network's `normals` (M, 3) at cloud indices `query` (M,) with the denoised view
    averaged in where `weight` (M,) is above ``settings.denoise_min_weight``.

    Args:
      model: the model.
      sampler: the cloud's sampler (its points and tree are projected).
      query, normals, weight: the first pass's query, normals and `filtering.filter_weight`.
      settings: ``denoise_neighbours`` (> 0) and ``denoise_min_weight``; passed on to
        `run_network`.
      view_sampler: the projected cloud's sampler from an earlier call on the same cloud and
        settings, or None to build it.
      batch_size, seed, name: as `run_network`.
      radius, neighbours: the neighbourhood override the first pass's sampler was made
        with (`Model.sampler`).
    Returns:
      ((M, 3) float32 normals, the projected cloud's sampler or None when nothing passed).
    """
    rows = view_rows(weight, settings.denoise_min_weight)
    if rows.size == 0:
        return normals, view_sampler
    if view_sampler is None:
        moved = projected_cloud(sampler.points, sampler.tree, settings.denoise_neighbours,
                                name=name)
        view_sampler = model.sampler(moved, radius=radius, neighbours=neighbours, name=name,
                                     checked=True)
    # One PCA frame: the view counts where the gate reads the large scale, and the frames
    # are the small scale's (they would make the view several times dearer on the smoother
    # cloud, where its gate gives the small scale more weight).
    view = run_network(model, view_sampler.points, query[rows], batch_size=batch_size,
                       seed=seed, name=None if name is None else os.fspath(name),
                       sampler=view_sampler, settings=dataclasses.replace(settings,
                                                                          frame_flips=1))
    out = np.array(normals, dtype=np.float32, copy=True)
    out[rows] = blend(normals[rows], view.normals, weight[rows])
    return out, view_sampler
