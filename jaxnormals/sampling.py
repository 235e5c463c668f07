"""Patch sampling: cKDTree balls, PCPNet's patch rules, LPFC labels, the training order.

The host side of the input pipeline (NumPy/SciPy only, no JAX):

- :class:`PatchSampler` builds one :class:`scipy.spatial.cKDTree` per cloud and cuts
  multi-scale patches around given centre points: all points within r of the centre
  (the centre included), K of them drawn uniformly without replacement when the ball
  holds at least K, resampled uniformly with replacement when it holds fewer (never
  zero padding), translated to the centre and divided by r so they lie in the unit
  ball. Radii are fractions of the cloud's bounding-box diagonal (the paper's rule,
  ``neighbourhood="bbox"``), or absolute (``radii=``); with ``neighbourhood="knn"`` a
  patch is the K_s nearest neighbours of its centre, divided by the distance to the
  K_s-th, so it follows the local density and no global quantity enters
  (docs/NEIGHBOURHOODS.md).
- :func:`plane_labels` computes the Local Plane Features Constraint (LPFC) labels.
- :class:`TrainBatches` yields the batches of one training epoch, reproducible from
  ``(seed, epoch)`` alone, with cheap resumption through ``start_batch``.
- :func:`prefetch` runs any batch iterator in a background thread.

Everything is vectorised over the balls of a batch: one ``query_ball_point`` call
for all centres and all scales, the returned lists flattened once, and the random
selection done with segmented NumPy operations.
"""

from __future__ import annotations

import dataclasses
import itertools
import os
import queue
import threading
from collections.abc import Iterable, Iterator, Sequence
from typing import Any

import numpy as np
from flax import struct
from scipy.spatial import cKDTree

from jaxnormals.checks import check_cloud, check_indices, check_int
from jaxnormals.config import NEIGHBOURHOODS, default_theta
from jaxnormals.errors import InputError

__all__ = [
    "NEIGHBOURHOODS",
    "PatchBatch",
    "PatchSampler",
    "Prefetcher",
    "TrainBatches",
    "epoch_center_indices",
    "plane_labels",
    "prefetch",
]


@struct.dataclass
class PatchBatch:
    """A batch of multi-scale patches (a typed pytree; NumPy arrays on the host).

    Attributes:
      patches: (B, S, K, 3) float32, patch points ``(p - p_t) / r_s``, inside the unit
        ball; S scales, K points per patch, in random order.
      point_normals: (B, S, K, 3) float32 ground-truth normals of the patch points, or
        None when the cloud has no normals.
      normals: (B, 3) float32 ground-truth normal of each centre point, or None.
      plane_labels: (B, S, K) float32 LPFC labels in {0, 1} (1 = on the main plane),
        or None when the cloud has no normals.
      center_indices: (B,) int32 index of each centre point in its cloud.
      shape_ids: (B,) int32 index of each patch's cloud (its position in the sampler
        list of :class:`TrainBatches`; 0 for a single sampler).
    """

    patches: np.ndarray
    point_normals: np.ndarray | None = None
    normals: np.ndarray | None = None
    plane_labels: np.ndarray | None = None
    center_indices: np.ndarray | None = None
    shape_ids: np.ndarray | None = None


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


# Cells per patch radius of the rejection-sampling grids (cell edge h = r / 3).
_CELLS_PER_RADIUS = 3
# A ball goes to the rejection sampler when it provably holds >= this many times K points.
_REJECTION_MIN_RATIO = 2.0
# A scale gets a grid when its probed median ball holds >= this many times K points.
_GRID_MIN_RATIO = 4.0
# ... and when its candidate budget is at most this many times K.
_REJECTION_MAX_BUDGET = 16


def point_keys(salt: int, centres: np.ndarray, scale: int, count: int) -> np.ndarray:
    """Uniform [0, 1) numbers, a pure function of (salt, centre index, scale, rank).

    SplitMix64 (Steele et al. 2014) of a per-(centre, scale, rank) counter: cheap,
    vectorised, and independent of which other centres are drawn with it.

    Args:
      salt: an integer in [0, 2^63).
      centres: (B,) int centre indices.
      scale: the scale's index.
      count: numbers per centre.
    Returns:
      (B, count) float64.
    """
    with np.errstate(over="ignore"):
        z = (np.asarray(centres, np.uint64)[:, None] * np.uint64(0x9E3779B97F4A7C15)
             + np.arange(count, dtype=np.uint64) * np.uint64(0xD1B54A32D192ED03)
             + np.uint64(salt) + np.uint64(scale + 1) * np.uint64(0x94D049BB133111EB))
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z ^= z >> np.uint64(31)
    return (z >> np.uint64(11)).astype(np.float64) * (1.0 / 2**53)


class _CellGrid:
    """The cloud's points bucketed in cubic cells of edge ``h = r / 3`` (one patch scale).

    Draws uniform random ball points by rejection: uniform over the points of the cells
    that meet the ball, kept when within r. Used for balls that provably hold many more
    points than K, where enumerating the whole ball (``query_ball_point``) dominates.
    """

    def __init__(self, points: np.ndarray, radius: float):
        self.radius = float(radius)
        self.h = self.radius / _CELLS_PER_RADIUS
        pad = _CELLS_PER_RADIUS + 1  # neighbour cells of any point stay inside the grid
        self.origin = points.min(axis=0) - pad * self.h
        cells = np.floor((points - self.origin) / self.h).astype(np.int64)
        self.dims = cells.max(axis=0) + pad + 1
        keys = self._keys(cells)
        self.order = np.argsort(keys, kind="stable")
        self.keys, self.starts, self.counts = np.unique(keys[self.order], return_index=True,
                                                        return_counts=True)
        span = np.arange(-_CELLS_PER_RADIUS, _CELLS_PER_RADIUS + 1)
        self.offsets = np.stack(np.meshgrid(span, span, span, indexing="ij"), -1).reshape(-1, 3)

    def _keys(self, cells: np.ndarray) -> np.ndarray:
        return (cells[..., 0] * self.dims[1] + cells[..., 1]) * self.dims[2] + cells[..., 2]

    def draw_distinct(self, points: np.ndarray, centres: np.ndarray, k: int,
                      rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """K distinct uniform ball points, for the balls that surely hold >= 2K points.

        The accepted candidates of a row are i.i.d. uniform over its ball; the first K
        distinct of them (in draw order) are a uniform random K-subset in random order.
        A row whose budget of candidates yields fewer than K distinct points is left to
        the caller (its exact sampler), which keeps every row's law exact.

        Args:
          points: (N, 3) float64 cloud (the one the grid was built from).
          centres: (R, 3) float64 ball centres.
          k: K.
          rng: the generator.
        Returns:
          rows (R',) int64 indices of the rows served and (R', K) int64 point indices.
        """
        r2 = self.radius * self.radius
        cells = np.floor((centres - self.origin) / self.h).astype(np.int64)
        cells = cells[:, None, :] + self.offsets  # (R, C, 3)
        lo = self.origin + cells * self.h
        rel_lo, rel_hi = lo - centres[:, None, :], lo + self.h - centres[:, None, :]
        near2 = np.square(np.maximum(np.maximum(rel_lo, -rel_hi), 0.0)).sum(-1)
        far2 = np.square(np.maximum(-rel_lo, rel_hi)).sum(-1)
        keys = self._keys(cells)
        pos = np.minimum(np.searchsorted(self.keys, keys), self.keys.size - 1)
        meets = (self.keys[pos] == keys) & (near2 <= r2 * (1 + 1e-9) + 1e-9 * self.h ** 2)
        cnt = np.where(meets, self.counts[pos], 0)
        upper = cnt.sum(axis=1)  # points in the cells that meet the ball >= n
        lower = np.where(far2 <= r2 * (1 - 1e-9), cnt, 0).sum(axis=1)  # cells inside <= n
        # Accepted draws for K distinct of n are n ln(n / (n - K)) on average, with an
        # acceptance rate of n / upper. Round 0 budgets for n = (lower + upper) / 2, round
        # 1 (the rows round 0 left) for the sure n = lower; each adds a ~4-sigma margin.
        # A round is a fresh stream and its rows' outcome is kept only when it has K
        # distinct points, so each row's law stays exact; rows with too few sure points,
        # too costly a budget, or no luck in either round go the exact way.
        lower = lower.astype(np.float64)
        sure = lower >= _REJECTION_MIN_RATIO * k
        served_rows, served_picks = [], []
        left = np.flatnonzero(sure)
        for n_est in ((lower + upper) / 2, lower):
            n_est = np.maximum(n_est[left], 2.0 * k)
            need = n_est * np.log(n_est / (n_est - k))
            cost = (need + 4 * np.sqrt(need) + 16) * upper[left] / n_est
            rows = left[cost <= _REJECTION_MAX_BUDGET * k]
            if rows.size == 0:
                break
            budget = int(np.ceil(cost[cost <= _REJECTION_MAX_BUDGET * k].max()))
            ok, picks = self._draw(points, centres[rows], cnt[rows], pos[rows], budget, k,
                                   rng)
            served_rows.append(rows[ok])
            served_picks.append(picks)
            left = rows[~ok]
        if not served_rows:
            return np.zeros(0, dtype=np.int64), np.zeros((0, k), dtype=np.int64)
        return np.concatenate(served_rows), np.concatenate(served_picks)

    def _draw(self, points: np.ndarray, centres: np.ndarray, cnt: np.ndarray,
              pos: np.ndarray, budget: int, k: int,
              rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """One round: ``budget`` candidates per row; the first K distinct ball points.

        Returns (R,) bool rows that got K distinct points and their (R_ok, K) indices.
        """
        r2 = self.radius * self.radius
        upper = cnt.sum(axis=1)
        base = np.cumsum(upper) - upper  # row offsets in the concatenated candidate lists
        gcum = (np.cumsum(cnt, axis=1) + base[:, None]).ravel()
        u = np.floor(rng.random((upper.size, budget)) * upper[:, None]).astype(np.int64)
        np.minimum(u, upper[:, None] - 1, out=u)
        u += base[:, None]
        j = np.searchsorted(gcum, u, side="right")  # the (row, cell) slot of each draw
        cell_first = self.starts[pos.ravel()]
        cand = self.order[cell_first[j] + u - (gcum[j] - cnt.ravel()[j])]
        d2 = np.square(points[cand] - centres[:, None, :]).sum(-1)
        cand[d2 > r2] = -1
        # Keep the first occurrence of each accepted point: a stable sort per row puts
        # equal values in draw order.
        srt = np.argsort(cand, axis=1, kind="stable")
        vals = np.take_along_axis(cand, srt, axis=1)
        first = np.ones_like(vals, dtype=bool)
        first[:, 1:] = vals[:, 1:] != vals[:, :-1]
        first &= vals >= 0
        keep = np.zeros_like(first)
        np.put_along_axis(keep, srt, first, axis=1)
        rank = np.cumsum(keep, axis=1)
        ok = rank[:, -1] >= k
        keep &= rank <= k
        return ok, cand[ok][keep[ok]].reshape(-1, k)


class PatchSampler:
    """Multi-scale patch sampler of one point cloud (PCPNet's rules, vectorised).

    Builds one cKDTree when constructed. Three neighbourhood rules (one per sampler):

    - ``neighbourhood="bbox"`` (the paper's, PCPNet's): balls of radius
      ``r_s = scales[s] * diag``, ``diag`` the length of the bounding-box diagonal;
    - ``radii=`` given: balls of these absolute radii (the cloud's units);
    - ``neighbourhood="knn"``: the ``neighbours[s]`` nearest points of the centre (itself
      included; all N when the cloud is smaller), divided by the distance to the farthest
      of them. Nothing global enters: far stray points change no other point's patch, and
      the patches of a translated or rescaled cloud are the same.

    Args:
      points: (N, 3) float coordinates.
      normals: (N, 3) float ground-truth normals (unoriented), or None.
      scales: S radii as fractions of the bounding-box diagonal, each > 0.
      num_points: K, points per patch.
      thetas: S LPFC thresholds, or None for ``config.default_theta(scale)`` per scale.
      workers: threads for the cKDTree queries (-1: all cores). Default 1: one batch's
        query is too short for threads to pay off (measured on 2 cores:
        ``bench/sampler.py``); run the sampler in :func:`prefetch` to overlap it.
      neighbourhood: "bbox" or "knn" (see above).
      neighbours: S neighbour counts K_s (>= 1) for ``neighbourhood="knn"``.
      radii: S absolute ball radii (> 0, the cloud's units) instead of the bbox rule.
      name: the cloud's name or path, used in error messages.
    Raises:
      InputError: empty cloud, NaN points, wrong shapes, mismatched normal count,
        zero extent, scales <= 0, bad num_points or thetas.
    """

    def __init__(self, points: np.ndarray, normals: np.ndarray | None = None, *,
                 scales: Sequence[float], num_points: int = 500,
                 thetas: Sequence[float] | None = None, workers: int = 1,
                 neighbourhood: str = "bbox", neighbours: Sequence[int] | None = None,
                 radii: Sequence[float] | None = None,
                 name: str | os.PathLike | None = None):
        self.name = None if name is None else os.fspath(name)
        self._points, self._normals = check_cloud(points, normals, name=self.name)
        scales_arr = np.asarray(scales, dtype=np.float64).reshape(-1)
        if scales_arr.size == 0:
            raise InputError("scales must hold at least one scale", path=self.name)
        if not (np.isfinite(scales_arr).all() and (scales_arr > 0).all()):
            raise InputError(f"scales must be finite and > 0, got {list(scales_arr)}",
                             path=self.name)
        num_points = check_int(num_points, "num_points", 1, name=self.name)
        if thetas is None:
            thetas_arr = np.array([default_theta(float(s)) for s in scales_arr])
        else:
            thetas_arr = np.asarray(thetas, dtype=np.float64).reshape(-1)
            if thetas_arr.shape != scales_arr.shape:
                raise InputError(f"{thetas_arr.size} thetas for {scales_arr.size} scales",
                                 path=self.name)
        if neighbourhood not in NEIGHBOURHOODS:
            raise InputError(f"neighbourhood must be one of {NEIGHBOURHOODS}, got "
                             f"{neighbourhood!r}", path=self.name)
        diag = float(np.linalg.norm(self._points.max(axis=0) - self._points.min(axis=0)))
        self.scales = tuple(float(s) for s in scales_arr)
        self.thetas = tuple(float(t) for t in thetas_arr)
        self.num_points = int(num_points)
        self.workers = int(workers)
        self.diagonal = diag
        self.neighbourhood = neighbourhood
        self.neighbours: tuple[int, ...] | None = None
        self._tree = cKDTree(self._points)
        self._grids: tuple[_CellGrid | None, ...] = (None,) * scales_arr.size
        if neighbourhood == "knn":
            if radii is not None:
                raise InputError("radii= and neighbourhood='knn' exclude each other",
                                 path=self.name)
            counts = np.asarray(() if neighbours is None else neighbours).reshape(-1)
            if counts.shape != scales_arr.shape or not all(
                    int(c) == c and c >= 1 for c in counts):
                raise InputError(f"neighbourhood='knn' needs one neighbour count >= 1 per "
                                 f"scale, got {list(counts)} for {scales_arr.size} scales",
                                 path=self.name)
            self.neighbours = tuple(min(int(c), self.num_cloud_points) for c in counts)
            self.radii = None
            return
        if radii is not None:
            self.radii = np.asarray(radii, dtype=np.float64).reshape(-1)
            if self.radii.shape != scales_arr.shape or not (
                    np.isfinite(self.radii).all() and (self.radii > 0).all()):
                raise InputError(f"radii must be one finite radius > 0 per scale, got "
                                 f"{list(self.radii)}", path=self.name)
        else:
            self.radii = scales_arr * diag
        # Cell grids only for the scales whose balls typically hold many more than K
        # points (probed at 64 fixed centres); other scales enumerate every ball.
        probe = np.random.default_rng(0).integers(0, self.num_cloud_points, 64)
        self._grids = tuple(
            _CellGrid(self._points, r) if np.median(self._tree.query_ball_point(
                self._points[probe], r, return_length=True)) >= _GRID_MIN_RATIO * self.num_points
            else None for r in self.radii)

    @classmethod
    def for_model(cls, config: Any, points: np.ndarray, normals: np.ndarray | None = None,
                  *, radius: float | None = None, neighbours: int | None = None,
                  **kwargs: Any) -> PatchSampler:
        """The sampler of a cloud for a model: its scales, K, LPFC thresholds and
        neighbourhood rule, from a :class:`jaxnormals.config.Config`.

        Args:
          config: the model's resolved Config.
          points, normals: the cloud (see the class).
          radius: an absolute radius (the cloud's units) for the first scale instead of the
            model's rule; the others keep their ratio to it (``scales[s] / scales[0]``).
          neighbours: a neighbour count for the first scale instead of the model's (the knn
            rule then, whatever the model's); the others keep their ratio to it.
          **kwargs: ``workers``, ``name``.
        """
        from jaxnormals.config import knn_neighbour_counts, thetas_of

        mc = config.model
        kwargs.update(scales=mc.scales, num_points=mc.num_points, thetas=thetas_of(config))
        if radius is not None and neighbours is not None:
            raise InputError("give a radius or a neighbour count, not both",
                             path=kwargs.get("name"))
        ratios = np.asarray(mc.scales, dtype=np.float64) / mc.scales[0]
        if radius is not None:
            return cls(points, normals, radii=float(radius) * ratios, **kwargs)
        if neighbours is not None or mc.neighbourhood == "knn":
            counts = np.asarray(knn_neighbour_counts(mc), dtype=np.float64)
            if neighbours is not None:
                neighbours = check_int(neighbours, "neighbours", 3, name=kwargs.get("name"))
                counts = neighbours * counts / counts[0]
            return cls(points, normals, neighbourhood="knn",
                       neighbours=tuple(max(1, round(c)) for c in counts), **kwargs)
        return cls(points, normals, **kwargs)

    @classmethod
    def from_cloud(cls, cloud: Any, **kwargs: Any) -> PatchSampler:
        """A sampler of a :class:`jaxnormals.io.PointCloud` (its name goes in errors).

        Args:
          cloud: an object with ``points`` (N, 3), ``normals`` (N, 3) | None and ``name``.
          **kwargs: the keyword arguments of :class:`PatchSampler` (``scales`` required).
        """
        kwargs.setdefault("name", getattr(cloud, "name", None))
        return cls(cloud.points, cloud.normals, **kwargs)

    @property
    def points(self) -> np.ndarray:
        """(N, 3) float64, the cloud (read-only use)."""
        return self._points

    @property
    def tree(self) -> cKDTree:
        """The cloud's cKDTree (shared with callers that query the same points)."""
        return self._tree

    def patch_radii(self, center_indices: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """(B, S) float64 radius of each patch (the cloud's units) around the given centres."""
        return self._select(self._check_indices(center_indices), rng)[1]

    @property
    def num_cloud_points(self) -> int:
        """N, the number of points in the cloud."""
        return self._points.shape[0]

    @property
    def has_normals(self) -> bool:
        """Whether the cloud has ground-truth normals (needed for labels)."""
        return self._normals is not None

    def _check_indices(self, center_indices: Any) -> np.ndarray:
        return check_indices(center_indices, self.num_cloud_points, what="center_indices",
                             name=self.name)

    def point_indices(self, center_indices: np.ndarray,
                      rng: np.random.Generator) -> np.ndarray:
        """Indices of the patch points (the random selection, before normalising).

        Args:
          center_indices: (B,) int indices of the centre points, in [0, N).
          rng: the NumPy generator that draws the random subsets.
        Returns:
          (B, S, K) int64 indices into the cloud.
        """
        return self._select(self._check_indices(center_indices), rng)[0]

    def _select(self, idx: np.ndarray, rng: np.random.Generator
                ) -> tuple[np.ndarray, np.ndarray]:
        """(B, S, K) int64 patch point indices and (B, S) float64 patch radii."""
        b, s, k = idx.size, len(self.scales), self.num_points
        if b == 0:
            return np.zeros((0, s, k), dtype=np.int64), np.zeros((0, s))
        if self.neighbours is not None:
            return self._knn_indices(idx, rng)
        # Row m = i*S + s. Balls that surely hold >= 2K points: rejection sampling on
        # the scale's cell grid; the others (and any row the grid leaves): the exact
        # enumeration of the ball by one cKDTree query.
        centres = np.repeat(np.take(self._points, idx, axis=0), s, axis=0)
        out = np.empty((b * s, k), dtype=np.int64)
        todo = np.ones(b * s, dtype=bool)
        for si, grid in enumerate(self._grids):
            if grid is None:
                continue
            rows = np.arange(si, b * s, s)
            served, picks = grid.draw_distinct(self._points, centres[rows], k, rng)
            out[rows[served]] = picks
            todo[rows[served]] = False
        rest = np.flatnonzero(todo)
        if rest.size:
            out[rest] = self._exact_indices(centres[rest], self.radii[rest % s], rng)
        return out.reshape(b, s, k), np.broadcast_to(self.radii, (b, s))

    def _knn_indices(self, idx: np.ndarray, rng: np.random.Generator
                     ) -> tuple[np.ndarray, np.ndarray]:
        """The knn rule: for each scale, K of the K_s nearest points (a uniform K-subset
        when K_s >= K; else every one of them, each ceil(K / K_s) or floor(K / K_s) times, in
        random order); the radius is the distance to the K_s-th nearest point.

        The random order of a centre's neighbours comes from `point_keys` of one salt drawn
        from `rng`, the centre's index and the scale: a patch depends on the generator's
        state and its own centre only, not on the other centres of the batch."""
        b, k = idx.size, self.num_points
        dist, near = self._tree.query(np.take(self._points, idx, axis=0),
                                      k=max(self.neighbours), workers=self.workers)
        dist, near = dist.reshape(b, -1), near.reshape(b, -1)
        out = np.empty((b, len(self.neighbours), k), dtype=np.int64)
        radii = np.empty((b, len(self.neighbours)))
        salt = int(rng.integers(0, 2**63))
        for si, ks in enumerate(self.neighbours):
            perm = np.argsort(point_keys(salt, idx, si, ks), axis=1)
            pick = np.tile(perm, (1, -(-k // ks)))[:, :k]
            out[:, si] = np.take_along_axis(near, pick, axis=1)
            radii[:, si] = dist[:, ks - 1]
        # A centre whose K_s neighbours all coincide with it gives an all-zero patch (the
        # prediction's isolated-point fallback), not a division by zero.
        radii[radii <= 0] = 1.0
        return out, radii

    def _exact_indices(self, centres: np.ndarray, radii: np.ndarray,
                       rng: np.random.Generator) -> np.ndarray:
        """(M, K) patch point indices of M balls by enumerating them (the reference rule)."""
        k = self.num_points
        balls = self._tree.query_ball_point(centres, radii, workers=self.workers,
                                            return_sorted=False)
        m = balls.size
        counts = np.fromiter(map(len, balls), dtype=np.int64, count=m)
        total = int(counts.sum())
        flat = np.fromiter(itertools.chain.from_iterable(balls), dtype=np.int64,
                           count=total)
        starts = np.cumsum(counts) - counts
        out = np.empty((m, k), dtype=np.int64)
        big = counts >= k
        small = ~big
        if big.any():
            # K distinct of n uniformly = the first K of a random permutation of the
            # ball: sort random keys offset by the segment id (segments stay in place).
            seg_b = np.flatnonzero(big)
            cnt_b = counts[seg_b]
            start_b = np.cumsum(cnt_b) - cnt_b  # segment starts in the big balls' array
            flat_b = flat if not small.any() else flat.take(np.repeat(
                starts[seg_b] - start_b, cnt_b) + np.arange(int(cnt_b.sum())))
            keys = rng.random(flat_b.size)
            keys += np.repeat(np.arange(seg_b.size, dtype=np.float64), cnt_b)
            order = np.argsort(keys)
            out[seg_b] = flat_b.take(order.take(start_b[:, None] + np.arange(k)))
        if small.any():
            seg_s = np.flatnonzero(small)
            cnt_s = counts[seg_s][:, None]
            pick = np.floor(rng.random((seg_s.size, k)) * cnt_s).astype(np.int64)
            np.minimum(pick, cnt_s - 1, out=pick)
            out[seg_s] = flat.take(starts[seg_s][:, None] + pick)
        return out

    def _normalise(self, idx: np.ndarray, pidx: np.ndarray, radii: np.ndarray) -> np.ndarray:
        rel = np.take(self._points, pidx, axis=0)
        rel -= np.take(self._points, idx, axis=0)[:, None, None, :]
        rel /= radii[:, :, None, None]
        return rel.astype(np.float32)

    def patches(self, center_indices: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Normalised patches only (inference; no normals needed).

        Args:
          center_indices: (B,) int indices of the centre points, in [0, N).
          rng: the NumPy generator that draws the random subsets.
        Returns:
          (B, S, K, 3) float32 ``(p - p_t) / r_s``, inside the unit ball.
        """
        idx = self._check_indices(center_indices)
        return self._normalise(idx, *self._select(idx, rng))

    def sample(self, center_indices: np.ndarray, rng: np.random.Generator) -> PatchBatch:
        """Patches, their normals and LPFC labels around the given centres.

        Args:
          center_indices: (B,) int indices of the centre points, in [0, N).
          rng: the NumPy generator that draws the random subsets.
        Returns:
          a :class:`PatchBatch` of NumPy arrays; ``point_normals``, ``normals`` and
          ``plane_labels`` are None when the cloud has no normals; ``shape_ids`` is 0.
        Raises:
          InputError: non-integer or out-of-range indices.
        """
        idx = self._check_indices(center_indices)
        pidx, radii = self._select(idx, rng)
        patches = self._normalise(idx, pidx, radii)
        point_normals = normals = labels = None
        if self._normals is not None:
            point_normals = np.take(self._normals, pidx, axis=0)
            normals = np.take(self._normals, idx, axis=0)
            labels = plane_labels(normals[:, None, :], point_normals,
                                  np.asarray(self.thetas, dtype=np.float32))
        return PatchBatch(patches=patches, point_normals=point_normals, normals=normals,
                          plane_labels=labels, center_indices=idx.astype(np.int32),
                          shape_ids=np.zeros(idx.size, dtype=np.int32))


def _epoch_seed(seed: int, epoch: int, *key: int) -> np.random.SeedSequence:
    if seed < 0 or epoch < 0:
        raise InputError(f"seed and epoch must be >= 0, got seed={seed}, epoch={epoch}")
    return np.random.SeedSequence(int(seed), spawn_key=(int(epoch), *key))


def epoch_center_indices(cloud_sizes: Sequence[int], *, patches_per_shape: int, seed: int,
                         epoch: int) -> tuple[np.ndarray, np.ndarray]:
    """The shuffled (shape, centre) pairs of one training epoch.

    Draws ``patches_per_shape`` random centres per shape (without replacement, or with
    replacement when the cloud has fewer points), then shuffles all pairs together so
    shapes mix in every batch. A pure function of its arguments.

    Args:
      cloud_sizes: N of each shape.
      patches_per_shape: centres per shape per epoch (PCPNet: 1000).
      seed: non-negative run seed.
      epoch: non-negative epoch number.
    Returns:
      shape_ids (T,) int64 and center_indices (T,) int64, T = shapes * patches_per_shape.
    """
    if patches_per_shape < 1:
        raise InputError(f"patches_per_shape must be >= 1, got {patches_per_shape}")
    rng = np.random.default_rng(_epoch_seed(seed, epoch, 0))
    shape_ids, centres = [], []
    for sid, n in enumerate(cloud_sizes):
        centres.append(rng.choice(int(n), size=patches_per_shape,
                                  replace=int(n) < patches_per_shape))
        shape_ids.append(np.full(patches_per_shape, sid, dtype=np.int64))
    if not centres:
        raise InputError("no shapes to sample")
    shape_ids_a = np.concatenate(shape_ids)
    centres_a = np.concatenate(centres).astype(np.int64)
    perm = rng.permutation(shape_ids_a.size)
    return shape_ids_a[perm], centres_a[perm]


def _concat_batch(parts: list[tuple[np.ndarray, PatchBatch]], size: int) -> PatchBatch:
    """Scatters per-shape sub-batches (positions, batch) back into one batch of ``size``."""
    fields = {}
    for f in dataclasses.fields(PatchBatch):
        first = getattr(parts[0][1], f.name)
        if first is None:
            fields[f.name] = None
            continue
        arr = np.empty((size, *first.shape[1:]), dtype=first.dtype)
        for pos, part in parts:
            arr[pos] = getattr(part, f.name)
        fields[f.name] = arr
    return PatchBatch(**fields)


class TrainBatches:
    """The batches of one training epoch over several clouds, reproducible.

    The order comes from :func:`epoch_center_indices` (seeded by ``(seed, epoch)``);
    batch b's random patch subsets come from a generator seeded by ``(seed, epoch, b)``,
    so ``start_batch=j`` yields exactly the batches j, j+1, ... of a run from 0 without
    sampling the skipped ones. The last partial batch is dropped.

    Args:
      samplers: one :class:`PatchSampler` per shape, all with the same scales count and
        K, and all with or all without normals.
      patches_per_shape: centres per shape per epoch.
      batch_size: B.
      seed: non-negative run seed.
      epoch: non-negative epoch number.
      start_batch: the first batch to yield (resuming mid-epoch).
    Yields:
      :class:`PatchBatch` of exactly B patches; ``shape_ids`` index ``samplers``.
    """

    def __init__(self, samplers: Sequence[PatchSampler], *, patches_per_shape: int,
                 batch_size: int, seed: int, epoch: int, start_batch: int = 0):
        self.samplers = list(samplers)
        if not self.samplers:
            raise InputError("TrainBatches needs at least one sampler")
        if batch_size < 1:
            raise InputError(f"batch_size must be >= 1, got {batch_size}")
        layouts = {(len(s.scales), s.num_points, s.has_normals) for s in self.samplers}
        if len(layouts) != 1:
            raise InputError("samplers disagree on (number of scales, num_points, "
                             f"has normals): {sorted(layouts)}")
        self.batch_size = int(batch_size)
        self.seed, self.epoch = int(seed), int(epoch)
        self.shape_ids, self.center_indices = epoch_center_indices(
            [s.num_cloud_points for s in self.samplers],
            patches_per_shape=patches_per_shape, seed=seed, epoch=epoch)
        if not 0 <= start_batch <= self.num_batches:
            raise InputError(f"start_batch {start_batch} outside [0, {self.num_batches}]")
        self.start_batch = int(start_batch)

    @property
    def num_batches(self) -> int:
        """Full batches in the epoch (the partial tail is dropped)."""
        return self.shape_ids.size // self.batch_size

    def __len__(self) -> int:
        """Batches this iterator yields (from ``start_batch`` on)."""
        return self.num_batches - self.start_batch

    def batch(self, b: int) -> PatchBatch:
        """Batch number b of the epoch (0-based), built on its own.

        Groups the batch's entries per shape, samples each group with its shape's
        sampler, and restores the shuffled order.
        """
        if not 0 <= b < self.num_batches:
            raise InputError(f"batch {b} outside [0, {self.num_batches})")
        sl = slice(b * self.batch_size, (b + 1) * self.batch_size)
        sids, cids = self.shape_ids[sl], self.center_indices[sl]
        rng = np.random.default_rng(_epoch_seed(self.seed, self.epoch, 1, b))
        parts = []
        for sid in np.unique(sids):
            pos = np.flatnonzero(sids == sid)
            part = self.samplers[sid].sample(cids[pos], rng)
            parts.append((pos, part.replace(shape_ids=np.full(pos.size, sid, np.int32))))
        return _concat_batch(parts, self.batch_size)

    def __iter__(self) -> Iterator[PatchBatch]:
        for b in range(self.start_batch, self.num_batches):
            yield self.batch(b)


_END = object()


class _Failure:
    def __init__(self, exc: BaseException):
        self.exc = exc


class Prefetcher:
    """Iterator that pulls items from a source iterator in a daemon thread.

    Use as ``with prefetch(it) as batches: for batch in batches: ...`` or call
    :meth:`close` when stopping early. An exception raised by the source is re-raised
    in the consumer at the position where it happened.
    """

    def __init__(self, iterator: Iterable[Any], *, size: int = 2):
        if size < 1:
            raise InputError(f"prefetch size must be >= 1, got {size}")
        self._source = iter(iterator)
        self._queue: queue.Queue = queue.Queue(maxsize=size)
        self._stop = threading.Event()
        self._done = False
        self._thread = threading.Thread(target=self._work, name="jaxnormals-prefetch",
                                        daemon=True)
        self._thread.start()

    def _put(self, item: Any) -> bool:
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=0.05)
                return True
            except queue.Full:
                continue
        return False

    def _work(self) -> None:
        try:
            for item in self._source:
                if not self._put(item):
                    return
        except BaseException as exc:  # noqa: BLE001 - handed to the consumer
            self._put(_Failure(exc))
            return
        self._put(_END)

    def __iter__(self) -> Prefetcher:
        return self

    def __next__(self) -> Any:
        if self._done:
            raise StopIteration
        item = self._queue.get()
        if item is _END:
            self.close()
            raise StopIteration
        if isinstance(item, _Failure):
            self.close()
            raise item.exc
        return item

    def close(self) -> None:
        """Stops the worker thread and waits for it (idempotent)."""
        self._done = True
        self._stop.set()
        while True:  # unblock a worker waiting on a full queue
            try:
                self._queue.get_nowait()
            except queue.Empty:
                break
        self._thread.join()

    def __enter__(self) -> Prefetcher:
        return self

    def __exit__(self, *exc_info: Any) -> None:
        self.close()


def prefetch(iterator: Iterable[Any], *, size: int = 2) -> Prefetcher:
    """Produces the items of ``iterator`` ahead of time in a background daemon thread.

    Args:
      iterator: any iterable (e.g. :class:`TrainBatches`).
      size: how many items may wait in the bounded queue.
    Returns:
      a :class:`Prefetcher`: an iterator and context manager; ``close()`` stops it.
    """
    return Prefetcher(iterator, size=size)
