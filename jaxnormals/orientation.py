"""Orienting unoriented normals: MST propagation (Hoppe et al. 1992) or toward a viewpoint.

The network predicts normals up to sign. :func:`orient_mst` makes the signs consistent
over each connected piece of a surface:

1. a k-nearest-neighbour graph (``scipy.spatial.cKDTree``) weighted ``1 - |n_i . n_j|``
   (near-parallel neighbours are cheap, so the tree avoids creases and thin sheets);
2. its minimum spanning tree (``scipy.sparse.csgraph.minimum_spanning_tree``);
3. one breadth-first traversal (``scipy.sparse.csgraph.breadth_first_order``) from a
   virtual root joined to one seed per connected component; each seed is the
   component's point farthest from the component's centroid, whose true normal points
   away from the centroid (the surface touches the enclosing sphere there), so it is
   flipped to point outward;
4. each child flipped to agree with its parent: the sign of a node is the product of
   the relative signs along its tree path, computed for all nodes at once by pointer
   jumping over the BFS predecessor array (O(N log depth), vectorised).

:func:`orient_towards` flips every normal to face a viewpoint (e.g. the scanner);
:func:`orient_towards_sensors` flips each to face the sensor of its own scan (a file with
several scan stations, `io.Cloud.sensors`).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy import sparse
from scipy.sparse import csgraph
from scipy.spatial import cKDTree

from jaxnormals.checks import check_cloud
from jaxnormals.errors import InputError

__all__ = ["check_orientation_args", "orient_mst", "orient_towards", "orient_towards_sensors"]

# Added to every MST edge weight: csgraph treats explicit zeros as missing edges.
_WEIGHT_FLOOR = 1e-9


def check_orientation_args(*, viewpoint: Any = None, k: Any = 10) -> np.ndarray | None:
    """Checks the orientation's arguments (also before any prediction, by `predict`).

    Args:
      viewpoint: (3,) finite numbers, or None.
      k: the MST graph's neighbour count, a positive integer.
    Returns:
      the viewpoint as (3,) float64, or None.
    Raises:
      InputError: a bad `k` or `viewpoint`.
    """
    if isinstance(k, bool) or not isinstance(k, int | np.integer) or k < 1:
        raise InputError(f"k must be a positive integer, got {k!r}")
    if viewpoint is None:
        return None
    try:
        view = np.asarray(viewpoint, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        view = np.zeros(0)
    if view.shape != (3,) or not np.isfinite(view).all():
        raise InputError(f"viewpoint must be 3 finite numbers x, y, z, got {viewpoint!r}")
    return view


def _check(points: np.ndarray, normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) float64 points and (N, 3) float32 normals (required), any N, or InputError."""
    return check_cloud(points, np.asarray(normals, dtype=np.float32), extent=False)


def orient_towards(points: np.ndarray, normals: np.ndarray,
                   viewpoint: np.ndarray) -> np.ndarray:
    """Flips normals so that each faces the viewpoint: ``dot(n, viewpoint - p) >= 0``.

    Args:
      points: (N, 3) float coordinates.
      normals: (N, 3) float normals (any sign; length is kept).
      viewpoint: (3,) float position, in the units of `points`.
    Returns:
      (N, 3) float32 normals, each equal to ``n`` or ``-n``.
    """
    pts, nrm = _check(points, normals)
    view = check_orientation_args(viewpoint=viewpoint)
    facing = np.einsum("nc,nc->n", nrm, view[None, :] - pts)
    return np.where((facing < 0)[:, None], -nrm, nrm).astype(np.float32)


def orient_towards_sensors(points: np.ndarray, normals: np.ndarray, sensors: np.ndarray,
                           sensor_index: np.ndarray | None = None) -> np.ndarray:
    """Flips normals so that each faces its own point's sensor:
    ``dot(n_i, sensors[sensor_index[i]] - p_i) >= 0``.

    Args:
      points: (N, 3) float coordinates.
      normals: (N, 3) float normals (any sign; length is kept).
      sensors: (S, 3) float sensor positions, in the units of `points`.
      sensor_index: (N,) int index into `sensors` of each point's sensor, or None when
        every point belongs to ``sensors[0]``.
    Returns:
      (N, 3) float32 normals, each equal to ``n`` or ``-n``.
    Raises:
      InputError: no sensor, non-finite positions, an index of the wrong shape or out of
        range.
    """
    pts, nrm = _check(points, normals)
    try:
        where = np.asarray(sensors, dtype=np.float64)
    except (TypeError, ValueError):
        where = np.zeros((0, 0))
    if where.ndim != 2 or where.shape[1] != 3 or where.shape[0] < 1 or \
            not np.isfinite(where).all():
        raise InputError(f"sensors must be (S, 3) finite positions, S >= 1, got "
                         f"{getattr(sensors, 'shape', sensors)!r}")
    if sensor_index is None:
        index = np.zeros(pts.shape[0], dtype=np.int64)
    else:
        index = np.asarray(sensor_index)
        if index.shape != (pts.shape[0],) or not np.issubdtype(index.dtype, np.integer):
            raise InputError(f"sensor_index must be ({pts.shape[0]},) integers, got shape "
                             f"{index.shape} of {index.dtype}")
        if index.size and (index.min() < 0 or index.max() >= where.shape[0]):
            raise InputError(f"sensor_index must lie in [0, {where.shape[0]}), got "
                             f"[{index.min()}, {index.max()}]")
    facing = np.einsum("nc,nc->n", nrm, where[index] - pts)
    return np.where((facing < 0)[:, None], -nrm, nrm).astype(np.float32)


def _tree_signs(predecessors: np.ndarray, relative: np.ndarray, root: int) -> np.ndarray:
    """Product of `relative` signs along every node's path to `root` (pointer jumping).

    Args:
      predecessors: (V,) int parent of each node (root: any negative value).
      relative: (V,) float +-1, the sign of each node relative to its parent.
      root: the root node (its sign is +1).
    Returns:
      (V,) float signs.
    """
    parent = np.where(predecessors < 0, root, predecessors)
    parent[root] = root
    sign = relative.astype(np.float64)
    sign[root] = 1.0
    # Invariant: sign[v] = product of relative signs from v up to (excluding) parent[v].
    while True:
        open_ = parent != root
        if not open_.any():
            return sign
        sign = np.where(open_, sign * sign[parent], sign)
        parent = np.where(open_, parent[parent], parent)


def orient_mst(points: np.ndarray, normals: np.ndarray, *, k: int = 10) -> np.ndarray:
    """Consistently orients normals by MST propagation over a k-NN graph (Hoppe 1992).

    Each connected component of the k-NN graph is oriented from a seed (its point
    farthest from its centroid), whose normal is made to point away from that centroid;
    on a closed surface that is the outward orientation.

    Args:
      points: (N, 3) float coordinates.
      normals: (N, 3) float unoriented normals (unit or not; length is kept).
      k: neighbours per point in the graph (>= 1; more joins sparser regions).
    Returns:
      (N, 3) float32 normals, each equal to ``n`` or ``-n``.
    Raises:
      InputError: wrong shapes, non-finite values or a bad `k`.
    """
    pts, nrm = _check(points, normals)
    n = pts.shape[0]
    check_orientation_args(k=k)
    if n < 2:
        return nrm.copy()
    kk = min(int(k) + 1, n)  # +1: a point is its own nearest neighbour
    _, nbr = cKDTree(pts).query(pts, k=kk)
    rows = np.repeat(np.arange(n), kk)
    cols = nbr.reshape(-1)
    keep = rows != cols  # drop self-loops (duplicates may list another point first)
    rows, cols = rows[keep], cols[keep]
    unit = nrm / np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-30)
    weight = 1.0 - np.abs(np.einsum("ec,ec->e", unit[rows], unit[cols]).astype(np.float64))
    graph = sparse.coo_matrix((np.maximum(weight, 0.0) + _WEIGHT_FLOOR, (rows, cols)),
                              shape=(n, n)).tocsr()
    tree = csgraph.minimum_spanning_tree(graph)
    ncomp, labels = csgraph.connected_components(tree, directed=False)

    # One seed per component: the point farthest from the component's centroid.
    counts = np.bincount(labels, minlength=ncomp).astype(np.float64)
    centroid = np.stack([np.bincount(labels, pts[:, c], minlength=ncomp)
                         for c in range(3)], axis=1) / counts[:, None]
    offset = pts - centroid[labels]
    dist2 = np.einsum("nc,nc->n", offset, offset)
    order = np.lexsort((-dist2, labels))  # by component, farthest first
    first = np.flatnonzero(np.r_[True, labels[order][1:] != labels[order][:-1]])
    seeds = order[first]

    # The tree plus a virtual root (node n) joined to every seed; one BFS over all.
    tree = tree.tocoo()
    r = np.concatenate([tree.row, tree.col, np.full(ncomp, n), seeds])
    c = np.concatenate([tree.col, tree.row, seeds, np.full(ncomp, n)])
    full = sparse.csr_matrix((np.ones(r.size), (r, c)), shape=(n + 1, n + 1))
    _, pred = csgraph.breadth_first_order(full, n, directed=True, return_predecessors=True)

    relative = np.ones(n + 1)
    child = np.flatnonzero(pred[:n] >= 0)
    par = pred[child]
    inner = par < n
    dots = np.einsum("ec,ec->e", nrm[child[inner]], nrm[par[inner]])
    relative[child[inner]] = np.where(dots < 0, -1.0, 1.0)
    seed_dot = np.einsum("ec,ec->e", nrm[seeds], offset[seeds])
    relative[seeds] = np.where(seed_dot < 0, -1.0, 1.0)
    sign = _tree_signs(pred, relative, n)[:n]
    return (nrm * sign[:, None]).astype(np.float32)
