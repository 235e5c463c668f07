"""Classical normal estimators: PCA (Hoppe et al. 1992) and osculating jets (Cazals & Pouget 2003).

Both are the PCPNet benchmark's classical baselines. They work on the ``k`` nearest
neighbours of each query point (the query point itself included, as ``cKDTree.query``
returns it at distance 0), processed in chunks of query points with stacked 3x3
eigen-decompositions and stacked least-squares solves: there is no Python loop over
points, and memory stays bounded by ``chunk * k``.

Normals are unoriented (the sign is arbitrary), as the benchmark scores them with
``arccos(|<n, n_hat>|)``.
"""

from __future__ import annotations

import os

import numpy as np
from scipy.spatial import cKDTree

from jaxnormals.checks import check_cloud, check_indices
from jaxnormals.errors import InputError
from jaxnormals.sampling.patches import tree_order

__all__ = ["DEFAULT_K_SWEEP", "jet_coefficient_count", "jet_normals", "pca_normals",
           "pca_with_variation"]

#: Neighbourhood sizes (points) swept by the evaluation for both baselines: small,
#: medium, large and extra large, in the spirit of PCPNet's small/medium/large baseline
#: columns; the table reports each size and the best one.
DEFAULT_K_SWEEP: tuple[int, ...] = (18, 64, 112, 256)

_DEFAULT_CHUNK = 2048


def jet_coefficient_count(order: int) -> int:
    """Number of coefficients of a bivariate polynomial of total degree ``order``.

    Args:
      order: int >= 0.

    Returns:
      ``(order + 1) * (order + 2) // 2`` (3, 6, 10 for orders 1, 2, 3).
    """
    return (order + 1) * (order + 2) // 2


def _prepare(points, query_indices, k: int, tree, source, checked: bool = False):
    """Validate inputs; return (points float64 (N,3), query indices int64 (M,), tree).
    With `checked`, `points` are already those `check_cloud` returned (not checked again)."""
    where = None if source is None else os.fspath(source)
    pts = points if checked else check_cloud(points, name=where, extent=False)[0]
    n = pts.shape[0]
    if isinstance(k, bool) or not isinstance(k, int | np.integer):
        raise InputError(f"k must be an integer, got {k!r}", path=where)
    if k < 3:
        raise InputError(f"k must be >= 3 (a plane needs 3 points), got {k}", path=where)
    if k > n:
        raise InputError(f"k = {k} exceeds the number of points N = {n}", path=where)
    if query_indices is None:
        q = np.arange(n, dtype=np.int64)
    else:
        q = check_indices(query_indices, n, what="query_indices", name=where)
    if tree is None:
        tree = cKDTree(pts)
    elif not isinstance(tree, cKDTree) or tree.n != n or tree.m != 3:
        raise InputError(f"tree must be a cKDTree built on the same (N={n}, 3) points", path=where)
    return pts, q, tree


def _check_neighbours(neighbours, m: int, n: int, k: int, where) -> np.ndarray | None:
    """Validate precomputed kNN indices: (M, >= k) int in [0, N), or None."""
    if neighbours is None:
        return None
    nb = np.asarray(neighbours)
    if nb.ndim != 2 or nb.shape[0] != m or nb.shape[1] < k or \
            not np.issubdtype(nb.dtype, np.integer):
        raise InputError(f"neighbours must be an (M={m}, >= k={k}) integer array, got "
                         f"{nb.dtype} {nb.shape}", path=where)
    if nb.size and (nb.min() < 0 or nb.max() >= n):
        raise InputError(f"neighbours hold indices outside [0, {n})", path=where)
    return nb


def _neighbourhoods(pts, q, k, tree, workers, chunk, neighbours=None, rank=None):
    """Yield (rows, neighbours (c, k, 3) float64, query points (c, 3)) per chunk: `rows`
    indexes `q`, in the tree's spatial order when the tree is queried (`tree_order`, with
    `rank` when given: the queries run faster, each row's result is the same)."""
    if chunk < 1:
        raise InputError(f"chunk must be >= 1, got {chunk}")
    order = None if neighbours is not None else tree_order(tree, q, rank=rank)
    for start in range(0, q.shape[0], chunk):
        stop = min(start + chunk, q.shape[0])
        rows = slice(start, stop) if order is None else order[start:stop]
        centres = pts[q[rows]]
        if neighbours is None:
            _, idx = tree.query(centres, k=k, workers=workers)
        else:
            idx = neighbours[rows, :k]
        yield rows, pts[idx.reshape(-1, k)], centres


def _pca_frames(nb):
    """Eigenvectors (c, 3, 3), ascending eigenvalues, of the neighbourhood covariances."""
    d = nb - nb.mean(axis=1, keepdims=True)
    cov = np.matmul(d.transpose(0, 2, 1), d) / nb.shape[1]   # batched BLAS, not einsum
    _, vec = np.linalg.eigh(cov)
    return vec


def pca_normals(points, query_indices=None, *, k: int, tree: cKDTree | None = None,
                neighbours: np.ndarray | None = None, workers: int = 1,
                chunk: int = _DEFAULT_CHUNK,
                source: str | os.PathLike | None = None) -> np.ndarray:
    """PCA normals: the smallest-eigenvalue eigenvector of each kNN covariance (Hoppe et al.).

    Args:
      points: (N, 3) float, any length unit.
      query_indices: (M,) int indices into ``points`` where normals are wanted; None = all N.
      k: neighbourhood size in points, query point included; 3 <= k <= N.
      tree: optional prebuilt ``cKDTree(points)`` to share between calls.
      neighbours: optional (M, >= k) int kNN indices of the query points, nearest first
        (``tree.query(points[q], k=K)[1]`` with K >= k); the first k columns are used, so
        one query serves a sweep over k. None = query the tree.
      workers: threads for the kNN query (``-1`` = all cores).
      chunk: query points processed per batch (bounds memory to ``chunk * k`` points).
      source: optional file name used in error messages.

    Returns:
      (M, 3) float32 unit normals, unoriented.

    Raises:
      InputError: bad shapes, NaN/inf coordinates, k < 3 or k > N, bad indices or tree.
    """
    pts, q, tree = _prepare(points, query_indices, k, tree, source)
    nbrs = _check_neighbours(neighbours, q.shape[0], pts.shape[0], k, source)
    out = np.empty((q.shape[0], 3), dtype=np.float32)
    for rows, nb, _ in _neighbourhoods(pts, q, k, tree, workers, chunk, nbrs):
        out[rows] = _pca_frames(nb)[:, :, 0]
    return out


def pca_with_variation(points, query_indices=None, *, k: int, tree: cKDTree | None = None,
                       workers: int = 1, chunk: int = _DEFAULT_CHUNK,
                       source: str | os.PathLike | None = None,
                       rank: np.ndarray | None = None, checked: bool = False
                       ) -> tuple[np.ndarray, np.ndarray]:
    """PCA normals and the surface variation of each kNN neighbourhood (Pauly et al. 2002).

    The variation ``l0 / (l0 + l1 + l2)`` of the covariance's ascending eigenvalues is 0 on a
    plane, grows with curvature, noise and creases inside the neighbourhood, and is at most
    1/3; it is unitless, so one threshold serves every scale of cloud.

    Args:
      points, query_indices, k, tree, workers, chunk, source: as `pca_normals`.
      rank: `sampling.leaf_rank(tree)`, for callers that query a large cloud piece by piece
        (else each call computes it, a pass over all N points).
      checked: `points` are those `checks.check_cloud` returned, not checked again (for
        callers that query a large cloud piece by piece).
    Returns:
      (M, 3) float32 unit normals (unoriented) and (M,) float32 variations in [0, 1/3].
    """
    pts, q, tree = _prepare(points, query_indices, k, tree, source, checked)
    normals = np.empty((q.shape[0], 3), dtype=np.float32)
    variation = np.empty(q.shape[0], dtype=np.float32)
    for rows, nb, _ in _neighbourhoods(pts, q, k, tree, workers, chunk, rank=rank):
        d = nb - nb.mean(axis=1, keepdims=True)
        values, vectors = np.linalg.eigh(np.matmul(d.transpose(0, 2, 1), d) / nb.shape[1])
        normals[rows] = vectors[:, :, 0]
        total = values.sum(axis=1)
        variation[rows] = np.where(total > 0, values[:, 0] / np.where(total > 0, total, 1), 0)
    return normals, variation


def pca_projection(points, query_indices=None, *, k: int, tree: cKDTree | None = None,
                   workers: int = 1, chunk: int = _DEFAULT_CHUNK,
                   source: str | os.PathLike | None = None, checked: bool = False
                   ) -> np.ndarray:
    """Each query point moved onto the PCA plane of its k nearest points (one step of a
    moving-least-squares projection: the plane through their centroid, normal to the
    smallest-eigenvalue eigenvector). Noise across the surface is averaged away; a point on
    a plane stays where it is; creases are rounded over about k points.

    Args:
      points, query_indices, k, tree, workers, chunk, source: as `pca_normals`.
      checked: as `pca_with_variation`.
    Returns:
      (M, 3) float64 projected positions, in the points' units.
    """
    pts, q, tree = _prepare(points, query_indices, k, tree, source, checked)
    out = np.empty((q.shape[0], 3), dtype=np.float64)
    for rows, nb, centres in _neighbourhoods(pts, q, k, tree, workers, chunk):
        normal = _pca_frames(nb)[:, :, 0]
        offset = np.sum((centres - nb.mean(axis=1)) * normal, axis=1, keepdims=True)
        out[rows] = centres - offset * normal
    return out


def _monomial_exponents(order: int) -> np.ndarray:
    """(C, 2) int exponents (i, j) of x^i y^j with i + j <= order, graded order."""
    return np.array([(d - j, j) for d in range(order + 1) for j in range(d + 1)],
                    dtype=np.int64)


def jet_normals(points, query_indices=None, *, k: int, order: int = 2,
                tree: cKDTree | None = None, neighbours: np.ndarray | None = None,
                workers: int = 1, chunk: int = _DEFAULT_CHUNK,
                ridge: float = 1e-10, source: str | os.PathLike | None = None) -> np.ndarray:
    """Osculating-jet normals (Cazals & Pouget): normal of a fitted polynomial height function.

    Per query point: the PCA frame of its k neighbours gives the provisional height axis
    (smallest eigenvalue) and two tangent axes; the neighbours, expressed relative to the
    query point in that frame and divided by the neighbourhood radius (max neighbour
    distance) for conditioning, are fitted by least squares with
    ``z = sum_{i+j<=order} a_ij x^i y^j`` (constant term included, so the query point's own
    height noise is absorbed, as CGAL's jet fitting does with the query point as origin).
    The normal at the query point is ``normalise(-a_10, -a_01, 1)`` in the local frame,
    rotated back to world coordinates. The stacked normal equations are solved with a
    relative ridge ``ridge * trace(A^T A) / C`` so degenerate neighbourhoods stay finite.

    Args:
      points: (N, 3) float, any length unit.
      query_indices: (M,) int indices into ``points``; None = all N.
      k: neighbourhood size in points, query point included; k >= number of coefficients
        (3, 6, 10 for orders 1, 2, 3) and k <= N.
      order: polynomial degree, 1, 2 or 3 (2 is the benchmark's baseline).
      tree: optional prebuilt ``cKDTree(points)`` to share between calls.
      neighbours: optional (M, >= k) int kNN indices of the query points, nearest first
        (``tree.query(points[q], k=K)[1]`` with K >= k); the first k columns are used, so
        one query serves a sweep over k. None = query the tree.
      workers: threads for the kNN query (``-1`` = all cores).
      chunk: query points processed per batch.
      ridge: relative Tikhonov regulariser of the normal equations (dimensionless).
      source: optional file name used in error messages.

    Returns:
      (M, 3) float32 unit normals, unoriented.

    Raises:
      InputError: bad shapes, NaN/inf coordinates, order not in 1..3, k too small for the
        order or k > N, bad indices or tree.
    """
    where = None if source is None else os.fspath(source)
    if isinstance(order, bool) or not isinstance(order, int | np.integer) or not 1 <= order <= 3:
        raise InputError(f"jet order must be 1, 2 or 3, got {order!r}", path=where)
    n_coef = jet_coefficient_count(order)
    if isinstance(k, int | np.integer) and not isinstance(k, bool) and k < n_coef:
        raise InputError(f"jet of order {order} has {n_coef} coefficients and needs "
                         f"k >= {n_coef} neighbours, got k = {k}", path=where)
    pts, q, tree = _prepare(points, query_indices, k, tree, source)
    nbrs = _check_neighbours(neighbours, q.shape[0], pts.shape[0], k, source)
    exps = _monomial_exponents(order)
    ix10 = int(np.flatnonzero((exps[:, 0] == 1) & (exps[:, 1] == 0))[0])
    ix01 = int(np.flatnonzero((exps[:, 0] == 0) & (exps[:, 1] == 1))[0])
    eye = np.eye(n_coef)
    out = np.empty((q.shape[0], 3), dtype=np.float32)
    for rows, nb, centres in _neighbourhoods(pts, q, k, tree, workers, chunk, nbrs):
        frames = _pca_frames(nb)                      # (c, 3, 3), columns ascending
        rel = nb - centres[:, None, :]                # (c, k, 3) relative to query point
        radius = np.sqrt((rel * rel).sum(-1).max(axis=1))
        scale = np.where(radius > 0, radius, 1.0)
        local = np.matmul(rel, frames) / scale[:, None, None]
        x, y, z = local[..., 2], local[..., 1], local[..., 0]   # largest, middle, normal axis
        # Powers by repeated products: float ** int-array is much slower (bench/README.md).
        xp, yp = [np.ones_like(x)], [np.ones_like(y)]
        for _ in range(order):
            xp.append(xp[-1] * x)
            yp.append(yp[-1] * y)
        design = np.stack([xp[i] * yp[j] for i, j in exps], axis=-1)   # (c, k, C)
        design_t = design.transpose(0, 2, 1)
        ata = np.matmul(design_t, design)
        atz = np.matmul(design_t, z[..., None])[..., 0]
        lam = ridge * np.trace(ata, axis1=1, axis2=2) / n_coef + 1e-300
        coef = np.linalg.solve(ata + lam[:, None, None] * eye, atz[..., None])[..., 0]
        # World normal = -a10 * e_x - a01 * e_y + e_z, e_z the smallest-eigenvalue axis.
        nrm = (frames[:, :, 0] - coef[:, ix10, None] * frames[:, :, 2]
               - coef[:, ix01, None] * frames[:, :, 1])
        out[rows] = nrm / np.linalg.norm(nrm, axis=1, keepdims=True)
    return out
