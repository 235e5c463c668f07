"""Sharing the network's normals between neighbouring points (the shared tier).

On a dense cloud the knn patches of neighbouring points are nearly the same points, so the
network gives them nearly the same normal. The shared tier runs the network on a spatially
even subset of its points (the anchors: every ``stride``-th point in the cloud tree's leaf
order) and gives each other point the sign-aligned mean of the anchor normals among its
``neighbours`` nearest cloud points, where at least ``min_anchors`` are there and all lie
within ``max_angle`` degrees of their mean; every other point (a crease between anchors
that disagree, too few anchors near it: a sparse query) goes to the network as before.

Where the network runs, its normal is exactly the full network's (knn patches depend on
(seed, centre) alone); only the shared points change, and only to a mean of normals the
network gave within a few point spacings. The figures that chose the defaults are in
bench/README.md ("The shared tier").

The wide flat-PCA tier shares its PCA the same way (`share_flat`): a 512-point PCA at every
point of a noisy million-point cloud costs more than the network time it saves, at the
anchors alone it does not.

`predict_shared` runs the tier piece by piece in space (the network at the anchors a piece
needs, then at the piece's points the anchors leave), so a progress bar advances at the
whole tier's mean rate and memory stays bounded; its result is the one rule above, whatever
the pieces (`anchor_agreement` is the same rule on anchors known in advance).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import numpy as np
from scipy.spatial import cKDTree

from jaxnormals.errors import InputError
from jaxnormals.sampling import tree_order

__all__ = ["SHARE_PIECE", "agreement", "agrees", "anchor_agreement", "anchor_positions",
           "predict_shared", "share_flat", "share_from_anchors"]

# Points per piece of the tier (one cKDTree query, one agreement test, two network calls):
# as fast as larger pieces, at a lower peak memory (the figures: bench/README.md, "Figures
# behind constants").
SHARE_PIECE = 16_384


def anchor_positions(tree: cKDTree, centres: np.ndarray, stride: int) -> np.ndarray:
    """The anchors among `centres`: every `stride`-th in the tree's leaf order (even in
    space at the scale of a leaf, 16 points), as sorted positions into `centres`.

    Args:
      tree: the cloud's cKDTree.
      centres: (M,) int cloud indices.
      stride: >= 2.
    Returns:
      (ceil(M / stride),) int64 sorted positions.
    """
    if stride < 2:
        raise InputError(f"the shared tier's stride must be >= 2, got {stride}")
    return np.sort(tree_order(tree, centres)[::stride])


def _position_of_point(n: int, centres: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """(n,) int64: a cloud index -> its position in `centres` where that is one of
    `positions`, -1 elsewhere (an anchor's row of a piece's neighbours)."""
    position = np.full(n, -1, dtype=np.int64)
    position[centres[positions]] = positions
    return position


def _pieces_between(points: np.ndarray, tree: cKDTree, centres: np.ndarray,
                    anchors: np.ndarray, neighbours: int, workers: int
                    ) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """The positions of `centres` other than `anchors`, SHARE_PIECE at a time in the tree's
    order: yields (rows (R,), (R, neighbours) the cloud indices nearest to each)."""
    is_anchor = np.zeros(centres.size, dtype=bool)
    is_anchor[anchors] = True
    rest = np.flatnonzero(~is_anchor)
    rest = rest[tree_order(tree, centres[rest])]
    for start in range(0, rest.size, SHARE_PIECE):
        rows = rest[start:start + SHARE_PIECE]
        # not kept in this frame: the caller frees it before its network calls
        yield rows, tree.query(points[centres[rows]], k=neighbours,
                               workers=workers)[1].reshape(rows.size, neighbours)


def agreement(normals: np.ndarray, anchor_row: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(R, 3) normals and (P, k) rows into them (-1: no anchor there) -> (P, 3) the
    sign-aligned unit mean of each row's anchors (zero where none), (P,) int32 counts, (P,)
    float32 the smallest |cosine| of an anchor's normal to the mean (1 where none)."""
    present = anchor_row >= 0
    found = normals[np.maximum(anchor_row, 0)] * present[..., None]
    # Align every normal's sign with the nearest anchor's, then take their mean.
    nearest = found[np.arange(found.shape[0]), np.argmax(present, axis=1)]
    sign = np.where(np.einsum("pkc,pc->pk", found, nearest) < 0, np.float32(-1), np.float32(1))
    mean = np.einsum("pk,pkc->pc", sign, found)
    mean /= np.maximum(np.linalg.norm(mean, axis=1, keepdims=True), 1e-12)
    cosine = np.where(present, np.abs(np.einsum("pkc,pc->pk", found, mean)), 1.0)
    return mean, present.sum(axis=1).astype(np.int32), cosine.min(axis=1).astype(np.float32)


def _check(neighbours: int, min_anchors: int) -> None:
    if neighbours < 1:
        raise InputError(f"the shared tier's neighbours must be >= 1, got {neighbours}")
    if min_anchors < 1:
        raise InputError(f"the shared tier's min_anchors must be >= 1, got {min_anchors}")


def anchor_agreement(points: np.ndarray, tree: cKDTree, centres: np.ndarray,
                     anchors: np.ndarray, anchor_normals: np.ndarray, *, neighbours: int,
                     workers: int = -1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What the anchors near each of `centres` say: their sign-aligned mean normal, how many
    there are, and how far the farthest of them is from that mean.

    Args:
      points: (N, 3) float the cloud (the tree's points).
      tree: its cKDTree.
      centres: (M,) int cloud indices of the points to share to.
      anchors: (A,) int cloud indices of the anchors.
      anchor_normals: (A, 3) float unit normals at the anchors (unoriented).
      neighbours: how many nearest cloud points of a centre are looked at (>= 1).
      workers: cKDTree query threads (-1: all cores).
    Returns:
      (M, 3) float32 unit mean normals (zero where no anchor is near), (M,) int32 anchor
      counts, and (M,) float32 the smallest |cosine| between a near anchor's normal and the
      mean (1 where none).
    """
    anchors = np.asarray(anchors, dtype=np.int64)
    anchor_normals = np.asarray(anchor_normals, dtype=np.float32)
    if anchor_normals.shape != (anchors.size, 3):
        raise InputError(f"anchor_normals has shape {anchor_normals.shape}, expected "
                         f"({anchors.size}, 3)")
    _check(neighbours, 1)
    neighbours = min(int(neighbours), tree.n)
    row_of_point = np.full(tree.n, -1, dtype=np.int64)
    row_of_point[anchors] = np.arange(anchors.size)
    means = np.zeros((centres.size, 3), dtype=np.float32)
    counts = np.zeros(centres.size, dtype=np.int32)
    min_cosine = np.ones(centres.size, dtype=np.float32)
    order = tree_order(tree, centres)  # faster queries; each row's result is the same
    for start in range(0, centres.size, SHARE_PIECE):
        rows = order[start:start + SHARE_PIECE]
        _, near = tree.query(points[centres[rows]], k=neighbours, workers=workers)
        anchor_row = row_of_point[near.reshape(rows.size, neighbours)]
        means[rows], counts[rows], min_cosine[rows] = agreement(anchor_normals, anchor_row)
    return means, counts, min_cosine


def share_from_anchors(points: np.ndarray, tree: cKDTree, centres: np.ndarray,
                       anchors: np.ndarray, anchor_normals: np.ndarray, *, neighbours: int,
                       min_anchors: int, max_angle: float, workers: int = -1
                       ) -> tuple[np.ndarray, np.ndarray]:
    """The anchors' shared normal at each of `centres`, where they agree: at least
    `min_anchors` (>= 1) anchors among its `neighbours` nearest cloud points, all within
    `max_angle` degrees of their mean (see `anchor_agreement` for the arguments).

    Returns:
      (M, 3) float32 unit normals (the mean; defined where shared) and (M,) bool shared.
    """
    _check(neighbours, min_anchors)
    means, counts, min_cosine = anchor_agreement(points, tree, centres, anchors, anchor_normals,
                                                 neighbours=neighbours, workers=workers)
    return means, agrees(counts, min_cosine, min_anchors=min_anchors, max_angle=max_angle)


def agrees(counts: np.ndarray, min_cosine: np.ndarray, *, min_anchors: int,
           max_angle: float) -> np.ndarray:
    """The tier's test on `anchor_agreement`'s counts and smallest cosines: (M,) bool."""
    return (counts >= min_anchors) & (min_cosine >= np.float32(np.cos(np.radians(max_angle))))


def predict_shared(points: np.ndarray, tree: cKDTree, centres: np.ndarray,
                   network: Callable[[np.ndarray], np.ndarray], *, stride: int,
                   neighbours: int, min_anchors: int, max_angle: float,
                   on_shared: Callable[[int], None] | None = None, workers: int = -1
                   ) -> tuple[np.ndarray, np.ndarray]:
    """The shared tier's normals at `centres`: the network at the anchors
    (`anchor_positions`) and at the points whose anchors do not agree, the anchors' mean
    at the others (`share_from_anchors`'s rule, exactly).

    The points other than anchors are taken SHARE_PIECE at a time in the tree's order; for
    each piece the network first runs at the anchors among its points' `neighbours`
    nearest that have no normal yet, then at the piece's points left unshared; anchors no
    piece needed run last. Every call of `network` gets rows that depend on the cloud and
    the settings only, so processes that share `network`'s work (and gather it) stay in
    step.

    Args:
      points: (N, 3) float the cloud (the tree's points).
      tree: its cKDTree.
      centres: (M,) int cloud indices.
      network: rows (R,) int positions into `centres` -> (R, 3) float32 normals there.
      stride, neighbours, min_anchors, max_angle: the tier's settings
        (config.InferenceConfig's share_*).
      on_shared: called with the number of points each piece shared (a progress bar).
      workers: cKDTree query threads (-1: all cores).
    Returns:
      (M, 3) float32 unit normals and (M,) bool shared (the points given a mean).
    """
    _check(neighbours, min_anchors)
    neighbours = min(int(neighbours), tree.n)
    m = centres.size
    anchors = anchor_positions(tree, centres, stride)
    anchor_of_point = _position_of_point(tree.n, centres, anchors)
    normals = np.zeros((m, 3), dtype=np.float32)
    known = np.zeros(m, dtype=bool)
    shared = np.zeros(m, dtype=bool)
    for rows, near in _pieces_between(points, tree, centres, anchors, neighbours, workers):
        anchor_row = anchor_of_point[near]
        del near  # the network runs next: hold only what the piece still needs
        needed = np.unique(anchor_row[anchor_row >= 0])
        needed = needed[~known[needed]]
        if needed.size:
            normals[needed] = network(needed)
            known[needed] = True
        mean, counts, min_cosine = agreement(normals, anchor_row)
        del anchor_row
        agree = agrees(counts, min_cosine, min_anchors=min_anchors, max_angle=max_angle)
        normals[rows[agree]] = mean[agree]
        shared[rows[agree]] = True
        if on_shared is not None:
            on_shared(int(agree.sum()))
        left = rows[~agree]
        if left.size:
            normals[left] = network(left)
    last = anchors[~known[anchors]]
    if last.size:
        normals[last] = network(last)
    return normals, shared


def share_flat(points: np.ndarray, tree: cKDTree, centres: np.ndarray,
               flat_pca: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]], *,
               stride: int, neighbours: int, min_anchors: int, max_angle: float,
               on_shared: Callable[[int], None] | None = None, workers: int = -1
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A flat-PCA test shared from anchors: which of `centres` are flat, and their normals.

    `flat_pca` runs at the anchors (`anchor_positions`); each other point looks at the
    anchors among its `neighbours` nearest cloud points:

    - at least `min_anchors` of them flat, more than half of them flat, and every flat one
      within `max_angle` degrees of their mean: flat, with that mean;
    - fewer than `min_anchors` anchors at all (a sparse query, the cloud's edge): its own
      `flat_pca`, exactly as without sharing;
    - otherwise (too few flat anchors, most of them not flat, or flat ones that disagree):
      not flat here, for the tiers after this one, with no PCA of its own.

    Every call of `flat_pca` gets rows that depend on the cloud and the settings only (the
    anchors, then each SHARE_PIECE of points in the tree's order), so processes that share
    its work stay in step.

    Args:
      points, tree, centres, stride, neighbours, min_anchors, max_angle, on_shared, workers:
        as `predict_shared`.
      flat_pca: rows (R,) int positions into `centres` -> ((R, 3) float32 normals, (R,) bool
        flat) there.
    Returns:
      (M, 3) float32 unit normals (defined where flat), (M,) bool flat, and (M,) bool shared
      (the flat points given the anchors' mean; the other flat ones had their own PCA).
    """
    _check(neighbours, min_anchors)
    neighbours = min(int(neighbours), tree.n)
    m = centres.size
    anchors = anchor_positions(tree, centres, stride)
    normals = np.zeros((m, 3), dtype=np.float32)
    flat = np.zeros(m, dtype=bool)
    shared = np.zeros(m, dtype=bool)
    normals[anchors], flat[anchors] = flat_pca(anchors)
    anchor_of_point = _position_of_point(tree.n, centres, anchors)
    flat_of_point = _position_of_point(tree.n, centres, anchors[flat[anchors]])
    for rows, near in _pieces_between(points, tree, centres, anchors, neighbours, workers):
        anchor_count = (anchor_of_point[near] >= 0).sum(axis=1)
        mean, flat_count, min_cosine = agreement(normals, flat_of_point[near])
        del near
        take = (2 * flat_count > anchor_count) & agrees(flat_count, min_cosine,
                                                        min_anchors=min_anchors,
                                                        max_angle=max_angle)
        normals[rows[take]] = mean[take]
        flat[rows[take]] = shared[rows[take]] = True
        if on_shared is not None:
            on_shared(int(take.sum()))
        own = rows[anchor_count < min_anchors]
        if own.size:
            normals[own], flat[own] = flat_pca(own)
    return normals, flat, shared
