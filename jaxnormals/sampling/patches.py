"""The patch sampler of one cloud: PCPNet's ball rule, absolute radii, or knn patches."""

from __future__ import annotations

import itertools
import os
from collections.abc import Sequence
from typing import Any

import numpy as np
from flax import struct
from scipy.spatial import cKDTree

from jaxnormals.checks import check_cloud, check_indices, check_int, check_patch_overrides
from jaxnormals.config import NEIGHBOURHOODS, default_theta
from jaxnormals.errors import InputError
from jaxnormals.sampling.grid import CellGrid
from jaxnormals.sampling.labels import plane_labels

# A scale gets a cell grid when its probed median ball holds >= this many times K points.
_GRID_MIN_RATIO = 4.0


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


def leaf_rank(tree: cKDTree) -> np.ndarray:
    """(N,) int64 the place of each point in the tree's leaf order (``tree.indices``): the
    inverse permutation `tree_order` sorts by. It costs a pass over the whole cloud, so
    callers that order many small queries compute it once (`PatchSampler.leaf_rank`)."""
    rank = np.empty(tree.n, dtype=np.int64)
    rank[tree.indices] = np.arange(tree.n)
    return rank


def tree_order(tree: cKDTree, indices: np.ndarray, *, rank: np.ndarray | None = None
               ) -> np.ndarray:
    """The positions of `indices` sorted by their points' place in the tree's leaf order
    (``tree.indices``), so that consecutive positions hold nearby points.

    Queries made in this order touch the same tree nodes and cloud rows one after the
    other: neighbour queries on a cloud given in random order run faster (bench/README.md,
    "Figures behind constants"). Results of per-point computations do not change.

    Args:
      tree: the cKDTree of the cloud `indices` point into.
      indices: (M,) int point indices in [0, tree.n).
      rank: `leaf_rank(tree)`, to reuse across calls (without it every call makes it anew,
        a pass over all N points and an (N,) array per call).
    Returns:
      (M,) int64 permutation of range(M).
    """
    rank = leaf_rank(tree) if rank is None else rank
    return np.argsort(rank[np.asarray(indices)], kind="stable")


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
      points: (N, 3) float coordinates (kept without a copy when already float64 and
        C-ordered: leave them unchanged while the sampler is in use).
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
      checked: `points` and `normals` are already those returned by `checks.check_cloud`
        (with ``extent=True`` or ``plane=True``), so the sampler does not check them again.
    Raises:
      InputError: empty cloud, NaN points, wrong shapes, mismatched normal count,
        zero extent, scales <= 0, bad num_points or thetas.
    """

    def __init__(self, points: np.ndarray, normals: np.ndarray | None = None, *,
                 scales: Sequence[float], num_points: int = 500,
                 thetas: Sequence[float] | None = None, workers: int = 1,
                 neighbourhood: str = "bbox", neighbours: Sequence[int] | None = None,
                 radii: Sequence[float] | None = None,
                 name: str | os.PathLike | None = None, checked: bool = False):
        self.name = None if name is None else os.fspath(name)
        self._points, self._normals = (points, normals) if checked else check_cloud(
            points, normals, name=self.name)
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
        self._leaf_rank: np.ndarray | None = None
        self._grids: tuple[CellGrid | None, ...] = (None,) * scales_arr.size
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
            CellGrid(self._points, r) if np.median(self._tree.query_ball_point(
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
          **kwargs: ``workers``, ``name``, ``checked``.
        """
        from jaxnormals.config import knn_neighbour_counts, thetas_of

        mc = config.model
        kwargs.update(scales=mc.scales, num_points=mc.num_points, thetas=thetas_of(config))
        if radius is not None and neighbours is not None:
            raise InputError("give a radius or a neighbour count, not both",
                             path=kwargs.get("name"))
        check_patch_overrides(radius=radius, neighbours=neighbours, name=kwargs.get("name"))
        ratios = np.asarray(mc.scales, dtype=np.float64) / mc.scales[0]
        if radius is not None:
            return cls(points, normals, radii=float(radius) * ratios, **kwargs)
        if neighbours is not None or mc.neighbourhood == "knn":
            counts = np.asarray(knn_neighbour_counts(mc), dtype=np.float64)
            if neighbours is not None:
                counts = int(neighbours) * counts / counts[0]
            return cls(points, normals, neighbourhood="knn",
                       neighbours=tuple(max(1, round(c)) for c in counts), **kwargs)
        return cls(points, normals, **kwargs)

    @classmethod
    def from_cloud(cls, cloud: Any, **kwargs: Any) -> PatchSampler:
        """A sampler of a :class:`jaxnormals.io.PCPNetShape` (its name goes in errors).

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

    @property
    def leaf_rank(self) -> np.ndarray:
        """`leaf_rank` of the sampler's tree, made on first use and kept (pass it as
        ``tree_order(..., rank=)``)."""
        if self._leaf_rank is None:
            self._leaf_rank = leaf_rank(self._tree)
        return self._leaf_rank

    @property
    def distinct_points(self) -> tuple[int, ...]:
        """Per scale, how many leading points of each patch are distinct: K_s under the knn
        rule when K_s divides K (the patch is those points tiled K / K_s times, see
        `_knn_indices`), else K. `nets.apply(..., distinct_points=...)` runs each subnetwork
        on that many points only."""
        k = self.num_points
        if self.neighbours is None:
            return (k,) * len(self.scales)
        return tuple(ks if ks < k and k % ks == 0 else k for ks in self.neighbours)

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
