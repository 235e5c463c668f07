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

With ``inference.denoise_stride`` s > 1 the view is shared as the shared tier shares the
network: it runs at every s-th point of the cloud tree's leaf order (the view's anchors, even
in space), and every other point takes the sign-aligned mean of the views at its
`SHARE_NEIGHBOURS` nearest anchors where they all lie within `SHARE_ANGLE` degrees of it (else
its own view: a crease). The view is the network on a smoothed cloud at the large scale, a
field that turns slowly over a patch, so its anchors' mean loses nothing measurable
(MODEL_CARD.md, "Session 33"). The rule is the cloud's, not the query's: a point's view
depends on the seed and its nearest anchors only, whatever else is asked for with it.
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np
from scipy.spatial import cKDTree

from jaxnormals import baselines
from jaxnormals.config import InferenceConfig
from jaxnormals.inference import sharing
from jaxnormals.inference.models import Model
from jaxnormals.inference.prediction import run_network
from jaxnormals.sampling import PatchSampler

__all__ = ["SHARE_ANGLE", "SHARE_NEIGHBOURS", "View", "blend", "projected_cloud",
           "runs_on", "view_rows", "with_view"]

# Query points per piece of the projection (bounds memory to piece * k points).
PROJECTION_PIECE = 8192
# With denoise_stride > 1: the anchors whose views a point's shared view averages, and how
# far they may turn from their mean (the figures that chose them: MODEL_CARD.md, "Session 33").
SHARE_NEIGHBOURS = 8
SHARE_ANGLE = 16.0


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


@dataclasses.dataclass
class View:
    """One cloud's denoised view, built on first use and kept across calls on that cloud.

    Attributes:
      sampler: the projected cloud's sampler.
      points: (N, 3) the cloud's own positions (the first pass's sampler's).
      anchors: (A,) int64 sorted cloud indices of the view's anchors; None for stride 1
        (every point its own view).
      anchor_tree: the cKDTree of the anchors' (original) positions; None for stride 1.
      normals: (A, 3) float32 the view at each anchor, NaN where not computed yet; None for
        stride 1.
      runs: the view's network rows so far (anchors and points of their own view).
    """

    sampler: PatchSampler
    points: np.ndarray
    anchors: np.ndarray | None = None
    anchor_tree: cKDTree | None = None
    normals: np.ndarray | None = None
    runs: int = 0

    @classmethod
    def of(cls, model: Model, sampler: PatchSampler, settings: InferenceConfig, *,
           name: str | os.PathLike | None = None, radius: float | None = None,
           neighbours: int | None = None) -> View:
        """The view of `sampler`'s cloud: projected (`projected_cloud`), its anchors every
        ``settings.denoise_stride``-th point of the cloud tree's leaf order."""
        moved = projected_cloud(sampler.points, sampler.tree, settings.denoise_neighbours,
                                name=name)
        view_sampler = model.sampler(moved, radius=radius, neighbours=neighbours, name=name,
                                     checked=True)
        stride = settings.denoise_stride
        if stride == 1:
            return cls(view_sampler, sampler.points)
        anchors = sharing.anchor_positions(sampler.tree, np.arange(sampler.num_cloud_points),
                                           stride)
        return cls(view_sampler, sampler.points, anchors, cKDTree(sampler.points[anchors]),
                   np.full((anchors.size, 3), np.nan, np.float32))

    def _network(self, model: Model, centres: np.ndarray, settings: InferenceConfig,
                 batch_size: int, seed: int, name: str | None) -> np.ndarray:
        self.runs += centres.size
        # One PCA frame: the view counts where the gate reads the large scale, and the frames
        # are the small scale's (they would make the view several times dearer on the
        # smoother cloud, where its gate gives the small scale more weight).
        return run_network(model, self.sampler.points, centres, batch_size=batch_size,
                           seed=seed, name=name, sampler=self.sampler,
                           settings=dataclasses.replace(settings, frame_flips=1)).normals

    def at(self, model: Model, centres: np.ndarray, settings: InferenceConfig, *,
           batch_size: int = 64, seed: int = 0, name: str | None = None) -> np.ndarray:
        """(M, 3) float32 unit normals: the view at cloud indices `centres` (M,), its own at
        anchors, else shared from the nearest anchors (module docstring)."""
        if self.anchors is None:
            return self._network(model, centres, settings, batch_size, seed, name)
        k = min(SHARE_NEIGHBOURS, self.anchors.size)
        _, near = self.anchor_tree.query(self.points[centres], k=k, workers=-1)
        near = near.reshape(centres.size, k)
        missing = np.unique(near)
        missing = missing[np.isnan(self.normals[missing, 0])]
        if missing.size:
            self.normals[missing] = self._network(model, self.anchors[missing], settings,
                                                  batch_size, seed, name)
        # The shared tier's test: the mean aligned to the nearest, every one within the angle.
        out, counts, min_cosine = sharing.agreement(self.normals, near)
        agree = sharing.agrees(counts, min_cosine, min_anchors=1, max_angle=SHARE_ANGLE)
        # An anchor's view is its own; a point whose anchors disagree gets its own too.
        position = np.searchsorted(self.anchors, centres)
        is_anchor = self.anchors[np.minimum(position, self.anchors.size - 1)] == centres
        out[is_anchor] = self.normals[position[is_anchor]]
        own = ~is_anchor & ~agree
        if own.any():
            out[own] = self._network(model, centres[own], settings, batch_size, seed, name)
        return out


def with_view(model: Model, sampler: PatchSampler, query: np.ndarray, normals: np.ndarray,
              weight: np.ndarray, settings: InferenceConfig, *, view: View | None = None,
              batch_size: int = 64, seed: int = 0, name: str | os.PathLike | None = None,
              radius: float | None = None, neighbours: int | None = None
              ) -> tuple[np.ndarray, View | None]:
    """The network's `normals` (M, 3) at cloud indices `query` (M,) with the denoised view
    averaged in where `weight` (M,) is above ``settings.denoise_min_weight``.

    Args:
      model: the model.
      sampler: the cloud's sampler (its points and tree are projected).
      query, normals, weight: the first pass's query, normals and `filtering.filter_weight`.
      settings: ``denoise_neighbours`` (> 0), ``denoise_min_weight`` and ``denoise_stride``;
        passed on to `run_network`.
      view: the cloud's `View` from an earlier call on the same cloud and settings, or None
        to build it.
      batch_size, seed, name: as `run_network`.
      radius, neighbours: the neighbourhood override the first pass's sampler was made
        with (`Model.sampler`).
    Returns:
      ((M, 3) float32 normals, the cloud's `View`, or None when nothing passed and none was
      given).
    """
    rows = view_rows(weight, settings.denoise_min_weight)
    if rows.size == 0:
        return normals, view
    if view is None:
        view = View.of(model, sampler, settings, name=name, radius=radius,
                       neighbours=neighbours)
    shown = view.at(model, query[rows], settings, batch_size=batch_size, seed=seed,
                    name=None if name is None else os.fspath(name))
    out = np.array(normals, dtype=np.float32, copy=True)
    out[rows] = blend(normals[rows], shown, weight[rows])
    return out, view
