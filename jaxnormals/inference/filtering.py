"""The neighbour filter: the last stage of a whole-cloud prediction (`stages.cloud_normals`).

Under noise the network's normals at neighbouring points err independently in part, so their
mean is closer to the surface's; across a crease the neighbours' normals differ by more than
the threshold and are left out of the mean, so edges keep their sides. At a point p with own
normal n_p, its `k` nearest cloud points q and the gate's weight w_p of the model's larger
scales (`filter_weight`: near 0 on clean surfaces, where the small scale wins; near 1 under
noise):

    mean_p = unit(n_p + sum of the n_q, sign-aligned with n_p, within `max_angle` of it)
    filtered_p = unit(w_p * mean_p + (1 - w_p) * n_p)

Points whose normal did not come from the network (flat PCA, shared) have w = 0 and keep
theirs. `filter_query` reads only normals the query computes anyway: a point is filtered
where its k nearest cloud points are all in the query (every point of a whole cloud), and
keeps its normal elsewhere (a sparse query, such as a benchmark's `.pidx` points, the edge of
a cropped query). `filter_completed` first predicts the missing neighbours of the points
whose weight is above a threshold (`inference.filter_complete_weight`), so that a sparse
query's noisy points are filtered as a whole cloud's are. The figures that chose the filter
(MODEL_CARD.md, "After stage 11") are from `bench/inference_variants.py`, which computes the
same rule.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.spatial import cKDTree


def runs_on(k: int, neighbourhood: str, num_points: int) -> bool:
    """Whether the filter of `k` neighbours runs on a cloud of `num_points` points cut into
    `neighbourhood` patches ("knn", "radius", "bbox"): it needs the gate's weights of knn
    patches and a cloud of more than k points."""
    return k > 0 and neighbourhood == "knn" and num_points > k


def filter_weight(scale_weights: np.ndarray) -> np.ndarray:
    """(M,) how far the filter moves each network normal: the gate's summed weight of the
    scales after the first (the smallest neighbourhood) from its (M, S) softmax weights; 1
    for a one-scale model."""
    w = np.asarray(scale_weights, dtype=np.float32)
    return w[:, 1:].sum(axis=1) if w.shape[1] > 1 else np.ones(len(w), np.float32)


def neighbour_rows(tree: cKDTree, points: np.ndarray, centres: np.ndarray, k: int
                   ) -> np.ndarray:
    """(M, k) int64 indices of the `k` nearest cloud points of each centre, itself excluded
    (the first of the k + 1 nearest, or the one equal to the centre, is dropped).

    Args:
      tree: the cloud's cKDTree.
      points: (N, 3) the cloud, N > k.
      centres: (M,) int cloud indices.
      k: >= 1.
    """
    _, rows = tree.query(points[centres], k + 1, workers=-1)
    rows = np.asarray(rows, dtype=np.int64)
    # A duplicate point may come before the centre itself: drop the centre wherever it is,
    # else the farthest.
    own = rows == centres[:, None]
    drop = np.where(own.any(axis=1), np.argmax(own, axis=1), k)
    keep = np.ones_like(rows, dtype=bool)
    keep[np.arange(rows.shape[0]), drop] = False
    return rows[keep].reshape(rows.shape[0], k)


def filter_normals(own: np.ndarray, around: np.ndarray, weight: np.ndarray,
                   max_angle: float) -> np.ndarray:
    """The filtered normals (the rule in the module docstring).

    Args:
      own: (M, 3) float unit normals at the points.
      around: (M, k, 3) float unit normals at each point's k nearest points.
      weight: (M,) float in [0, 1], `filter_weight` of the gate's weights (0: unchanged).
      max_angle: degrees in (0, 90); neighbours farther from `own` are left out.
    Returns:
      (M, 3) float32 unit normals; `own`'s rows where the weight is 0.
    """
    own = np.asarray(own, dtype=np.float64)
    around = np.asarray(around, dtype=np.float64)
    dot = np.einsum("mkc,mc->mk", around, own)
    aligned = np.where(dot[..., None] < 0, -around, around)
    keep = np.abs(dot) > np.cos(np.radians(max_angle))
    mean = own + np.einsum("mk,mkc->mc", keep, aligned)
    # Never zero: own is in the sum and every kept neighbour has a positive dot with it.
    mean /= np.linalg.norm(mean, axis=1, keepdims=True)
    w = np.clip(np.asarray(weight, dtype=np.float64), 0.0, 1.0)[:, None]
    out = w * mean + (1.0 - w) * own
    out /= np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)
    # Weight 0 (a normal not from the network) keeps its value bit for bit.
    return np.where(w > 0, out, own).astype(np.float32)


def filter_query(tree: cKDTree, points: np.ndarray, query: np.ndarray, normals: np.ndarray,
                 weight: np.ndarray, k: int, max_angle: float, *, piece: int = 65_536,
                 filtered: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The rule at every query point whose `k` nearest cloud points are all in the query.

    Args:
      tree: the cloud's cKDTree.
      points: (N, 3) the cloud, N > k.
      query: (M,) int cloud indices the normals are at.
      normals: (M, 3) float unit normals at the query points.
      weight: (M,) float in [0, 1], `filter_weight` of the gate's weights (0: unchanged).
      k: neighbours, >= 1.
      max_angle: degrees in (0, 90).
      piece: query points filtered at once (bounded memory: (piece, k, 3) floats).
      filtered: only the first this many query points are filtered (the others only lend
        their normals: `filter_completed`'s added neighbours); None: all M.
    Returns:
      ((M, 3) float32 normals, (M,) bool: which points had their k nearest in the query).
    """
    position = np.full(len(points), -1, dtype=np.int64)
    position[query] = np.arange(query.size)
    out = np.array(normals, dtype=np.float32)
    complete = np.zeros(query.size, dtype=bool)
    stop = query.size if filtered is None else filtered
    for start in range(0, stop, piece):
        rows = np.arange(start, min(start + piece, stop))
        around = position[neighbour_rows(tree, points, query[rows], k)]
        full = (around >= 0).all(axis=1)
        rows, around = rows[full], around[full]
        out[rows] = filter_normals(normals[rows], normals[around], weight[rows], max_angle)
        complete[rows] = True
    return out, complete


def missing_neighbours(tree: cKDTree, points: np.ndarray, query: np.ndarray,
                       weight: np.ndarray, k: int, min_weight: float, *, piece: int = 65_536
                       ) -> np.ndarray:
    """(P,) sorted int64 cloud indices outside `query` (M,) among the `k` nearest cloud points
    of the query points whose `weight` (M,) is above `min_weight`; `tree` is the cloud's
    cKDTree over `points` (N, 3), N > k. Empty for a whole cloud."""
    asked = np.zeros(len(points), dtype=bool)
    asked[query] = True
    rows = np.flatnonzero(np.asarray(weight) > min_weight)
    if asked.all() or rows.size == 0:
        return np.empty(0, dtype=np.int64)
    missing = np.zeros(len(points), dtype=bool)
    for start in range(0, rows.size, piece):
        near = neighbour_rows(tree, points, query[rows[start:start + piece]], k)
        missing[near[~asked[near]]] = True
    return np.flatnonzero(missing)


def filter_completed(tree: cKDTree, points: np.ndarray, query: np.ndarray,
                     normals: np.ndarray, weight: np.ndarray, k: int, max_angle: float,
                     min_weight: float,
                     predict: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]], *,
                     piece: int = 65_536) -> tuple[np.ndarray, np.ndarray, int]:
    """`filter_query` with the neighbourhoods of the points whose weight is above
    `min_weight` completed first (`missing_neighbours`; nothing is added for 0).

    Args:
      tree, points, query, normals, weight, k, max_angle, piece: as `filter_query`.
      min_weight: in [0, 1); 0 = no point is completed.
      predict: (P,) missing cloud indices -> ((P, 3) unit normals, (P,) `filter_weight`s)
        there, as the query's own were computed.
    Returns:
      ((M, 3) float32 normals, (M,) bool which points had their k nearest at hand, the number
      of points predicted to complete them).
    """
    m = query.size
    extra = (missing_neighbours(tree, points, query, weight, k, min_weight, piece=piece)
             if min_weight > 0 else np.empty(0, dtype=np.int64))
    if extra.size:
        more, more_weight = predict(extra)
        query = np.concatenate([query, extra])
        normals = np.concatenate([np.asarray(normals, np.float32),
                                  np.asarray(more, np.float32)])
        weight = np.concatenate([np.asarray(weight, np.float32),
                                 np.asarray(more_weight, np.float32)])
    out, complete = filter_query(tree, points, query, normals, weight, k, max_angle,
                                 piece=piece, filtered=m)
    return out[:m], complete[:m], int(extra.size)
