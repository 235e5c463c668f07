"""Normals of whole clouds: the checked, chunked form of `predict`, with the neighbourhood
overrides (an absolute radius or a neighbour count), the fast path, and a summary of the
patches used for the user.
"""

from __future__ import annotations

import math
import os
from typing import Any

import jax
import numpy as np
from scipy.spatial import cKDTree
from tqdm.auto import tqdm

from jaxnormals import baselines, distributed
from jaxnormals.checks import check_cloud, check_indices, check_int, check_patch_overrides
from jaxnormals.inference import sharing
from jaxnormals.inference.models import Model
from jaxnormals.inference.prediction import BLOCK, DEFAULT_BATCH_SIZE, predict
from jaxnormals.sampling import PatchSampler, leaf_rank

# A patch should hold at least this many distinct points: fewer and the network sees
# a handful of resampled points (`neighbourhood_summary` warns).
MIN_PATCH_POINTS = 32
# Query points per piece of a fast-path tier (the progress bar advances per piece).
TIER_PIECE = 65_536
# A tier runs on more than TIER_PROBE_FROM query points only when a probe of TIER_PROBE of
# them, evenly spread over the query, finds at least TIER_MIN_SHARE flat: on a noisy scan no
# point passes the test, and the pass over every point was time for nothing (bench/README.md,
# "The fast path's probe").
TIER_PROBE = 4096
TIER_PROBE_FROM = 16 * TIER_PROBE
TIER_MIN_SHARE = 0.01


def neighbourhood_summary(sampler: PatchSampler, *, probe: int = 256) -> dict[str, Any]:
    """What the sampler's neighbourhood rule gives on its cloud, for the user: the rule, the
    median patch radius of each scale in the cloud's units and the median number of cloud
    points a patch is cut from (measured at `probe` fixed random centres), and warnings
    when the cloud is too small or too sparse for sensible patches.

    Returns:
      {"rule": str, "radii": [S floats], "points": [S ints], "warnings": [str, ...]}.
    """
    n = sampler.num_cloud_points
    centres = np.random.default_rng(0).choice(n, size=min(n, probe), replace=False)
    radii = sampler.patch_radii(centres, np.random.default_rng(0))
    radii = np.median(radii, axis=0)
    if sampler.neighbours is not None:
        rule = "knn " + ",".join(map(str, sampler.neighbours))
        counts = np.asarray(sampler.neighbours)
    else:
        rule = ("radius " if sampler.neighbourhood == "bbox" and not np.allclose(
            sampler.radii, np.asarray(sampler.scales) * sampler.diagonal) else "bbox ")
        rule += ",".join(f"{r:.4g}" for r in sampler.radii)
        counts = np.array([np.median(sampler.tree.query_ball_point(
            sampler.points[centres], r, return_length=True)) for r in sampler.radii])
    warnings = []
    if n < 10 * MIN_PATCH_POINTS:
        warnings.append(f"the cloud has only {n} points: patches span much of it, so "
                        f"normals are smoothed (a classical estimator may do as well)")
    if counts.min() < MIN_PATCH_POINTS:
        warnings.append(f"the smallest patch holds a median {int(counts.min())} points "
                        f"(fewer than {MIN_PATCH_POINTS}): the cloud is too sparse for this "
                        f"neighbourhood; pass a larger --radius or --neighbours")
    return {"rule": rule, "radii": [float(r) for r in radii],
            "points": [int(c) for c in counts], "warnings": warnings}


def fast_path_tiers(inference, num_cloud_points: int, *, fast_variation: float | None = None,
                    wide_variation: float | None = None) -> list[tuple[int, float]]:
    """The fast path's tiers for a cloud: [(neighbour count, variation threshold), ...].

    The small tier (``inference.fast_neighbours``, `fast_variation`) takes flat, clean
    regions; the wide one (``inference.wide_neighbours``, `wide_variation`) takes, of the
    rest, regions flat over many points (noise averages out there). A threshold of 0, or a
    cloud with fewer points than the tier's neighbourhood, drops the tier; `fast_variation`
    0 drops both. None = the model's threshold.
    """
    fast = inference.fast_variation if fast_variation is None else float(fast_variation)
    wide = inference.wide_variation if wide_variation is None else float(wide_variation)
    if fast <= 0:
        return []
    tiers = [(inference.fast_neighbours, fast), (inference.wide_neighbours, wide)]
    return [(k, t) for k, t in tiers if t > 0 and num_cloud_points >= k]


def classical_tiers(points: np.ndarray, query: np.ndarray, tiers: list[tuple[int, float]],
                    out: np.ndarray, *, tree=None, rank: np.ndarray | None = None,
                    split: bool = False, name=None, bar: tqdm | None = None
                    ) -> tuple[np.ndarray, list[int]]:
    """Runs the fast path's tiers in order on the query points no earlier tier took.

    A tier takes the points whose k-point neighbourhood has a surface variation below its
    threshold and writes their PCA normal (`baselines.pca_with_variation`) into `out`. On a
    query of more than TIER_PROBE_FROM points it first tests TIER_PROBE of them, evenly
    spread, and is skipped when fewer than TIER_MIN_SHARE of those pass (the points then go
    to the network). The probe depends on the cloud and the query alone.
    With `split`, each process computes its share of a tier's candidates and the shares are
    gathered, so every process returns the same.

    Args:
      points: (N, 3) float the cloud.
      query: (M,) int centre indices.
      tiers: see `fast_path_tiers`.
      out: (M, 3) float32, written at the points taken.
      tree: the cloud's cKDTree (e.g. the sampler's), or None to build one.
      rank: its `sampling.leaf_rank` (e.g. the sampler's), or None to make it once here.
      split, name: across processes; the cloud's name for messages.
      bar: a progress bar advanced by the points taken, piece by piece (with `split`, by
        every process's points, once each tier's shares are gathered).
    Returns:
      (M,) bool the points taken, and the number each tier took.
    """
    taken = np.zeros(query.size, dtype=bool)
    counts = []
    if tiers:  # checked and converted once, so each piece's check takes the array as is
        points, _ = check_cloud(points, name=name, extent=False)
        tree = cKDTree(points) if tree is None else tree
        rank = leaf_rank(tree) if rank is None else rank
    for k, threshold in tiers:
        rest = np.flatnonzero(~taken)
        if rest.size > TIER_PROBE_FROM:
            probe = query[rest[np.linspace(0, rest.size - 1, TIER_PROBE).astype(np.int64)]]
            _, variation = baselines.pca_with_variation(points, probe, k=k, tree=tree,
                                                        workers=-1, source=name, rank=rank)
            if np.mean(variation < threshold) < TIER_MIN_SHARE:
                counts.append(0)
                continue
        lo, hi = distributed.process_rows(rest.size) if split else (0, rest.size)
        candidates = query[rest[lo:hi]]
        flat = np.zeros(candidates.size, dtype=bool)
        normals = np.empty((candidates.size, 3), dtype=np.float32)
        for start in range(0, candidates.size, TIER_PIECE):
            piece = slice(start, start + TIER_PIECE)
            normals[piece], variation = baselines.pca_with_variation(
                points, candidates[piece], k=k, tree=tree, workers=-1, source=name, rank=rank)
            flat[piece] = variation < threshold
            if bar is not None and not split:
                bar.update(int(flat[piece].sum()))
        if split:  # the flat points and their normals of every share
            flat = distributed.gather_rows(flat)
            normals = distributed.gather_rows(normals)
            if bar is not None:
                bar.update(int(flat.sum()))
        out[rest[flat]] = normals[flat]
        taken[rest[flat]] = True
        counts.append(int(flat.sum()))
    return taken, counts


def predict_normals(model: Model, points: np.ndarray, query_indices: np.ndarray | None = None,
                    *, batch_size: int = DEFAULT_BATCH_SIZE, seed: int = 0,
                    chunk_size: int | None = 100_000, radius: float | None = None,
                    neighbours: int | None = None, progress: bool = False,
                    name: str | os.PathLike | None = None,
                    summary: dict[str, Any] | None = None,
                    fast_variation: float | None = None,
                    wide_variation: float | None = None, share_angle: float | None = None,
                    dtype: str | None = None, across_processes: bool = False) -> np.ndarray:
    """Unoriented normals at `query_indices` of a cloud, in bounded memory.

    The query is processed `chunk_size` positions at a time (rounded up to a multiple of
    BLOCK), each chunk by `predict` with its first block number and one
    shared `PatchSampler`; the network compiles once (the last batch is padded). The output
    depends only on (`seed`, point order), not on `batch_size` or `chunk_size`.
    At an isolated point (its smallest patch ball holds no other point, e.g. in a cloud
    of a few far-apart points) the network has no input; the PCA normal of its
    FALLBACK_NEIGHBOURS nearest points is returned there instead.

    With `across_processes` (a run started with `distributed.initialize`), every process
    calls this with the same cloud and arguments; each builds the sampler of the whole
    cloud, runs the fast path on its share of the query and the network on its share of
    each set of points left to it (BLOCK-aligned, with the blocks' own numbers; the shared
    tier's anchors and remainders piece by piece), and the shares are gathered
    (`distributed.gather_rows`): every process returns the normals of the whole query,
    bit-identical to one process's (a patch depends on its block and seed only).

    Args:
      model: the model.
      points: (N, 3) float coordinates (any units: patch radii are fractions of the
        bounding-box diagonal, as in training).
      query_indices: (M,) int indices of the points to estimate; None for all N.
      batch_size: patches per network call (>= 1).
      seed: seed of the random patch subsets (>= 0).
      chunk_size: query positions per chunk (>= 1), or None for one chunk.
      radius: an absolute patch radius for the first scale (the cloud's units) instead of
        the model's neighbourhood rule; the other scales keep their ratio to it.
      neighbours: the first scale's neighbour count instead of the model's rule (knn
        patches); the other scales keep their ratio to it.
      progress: show a tqdm bar with points/s.
      name: the cloud's file or name, for messages and the bar.
      summary: a dict that receives `neighbourhood_summary` of the patches used,
        ``fast_share``, the fraction of the query given a fast-path normal,
        ``fast_tiers``, the tiers used ([k, threshold] pairs, see `fast_path_tiers`), and
        ``fast_shares``, the fraction each tier took, and ``shared_share``, the fraction
        given a neighbour's network normal by the shared tier.
      fast_variation: the fast path's threshold (see config.InferenceConfig; 0 = both
        tiers off; with `share_angle` 0 too, the network everywhere), or None for the model's
        ``config.inference.fast_variation``. Where the network runs, knn models give
        exactly the normals of the full network.
      wide_variation: the wide tier's threshold (0 = off), or None for the model's.
      share_angle: the shared tier's angle in degrees (0 = off; see `inference.sharing` and
        config.InferenceConfig), or None for the model's; knn models only.
      dtype: the network's compute dtype ("model", "float32", "bfloat16", "auto"; see
        `prediction.compute_dtype`), or None for the model's ``inference.dtype``.
      across_processes: split the work over every process of the run (see above); the
        progress bar then advances as each gathered piece arrives.
    Returns:
      (M, 3) float32 unit normals (sign arbitrary).
    Raises:
      InputError: bad points (see `checks.check_cloud` with ``plane=True``), indices or
        arguments.
    """
    check_cloud(points, name=name, plane=True)
    check_int(batch_size, "batch_size", 1, name=name)
    check_int(seed, "seed", 0, name=name)
    inference = model.config.inference
    check_patch_overrides(radius=radius, neighbours=neighbours, fast_variation=fast_variation,
                          wide_variation=wide_variation, share_angle=share_angle, dtype=dtype,
                          name=name)
    sampler = model.sampler(points, radius=radius, neighbours=neighbours, name=name)
    if summary is not None:
        summary.update(neighbourhood_summary(sampler))
    n = sampler.num_cloud_points
    query = np.arange(n) if query_indices is None else check_indices(
        query_indices, n, what="query_indices", allow_empty=False, name=name)
    chunk = query.size if chunk_size is None else check_int(chunk_size, "chunk_size", 1,
                                                            name=name)
    chunk = max(BLOCK, math.ceil(chunk / BLOCK) * BLOCK)
    label = None if name is None else os.fspath(name)
    split = across_processes and jax.process_count() > 1
    out = np.empty((query.size, 3), dtype=np.float32)
    tiers = fast_path_tiers(inference, n, fast_variation=fast_variation,
                            wide_variation=wide_variation)
    # One bar over the whole query: the fast path's and the shared tier's points count as
    # they are given, the network's as they are computed (across processes: as each
    # gathered piece arrives).
    bar = tqdm(total=query.size, unit="pt", disable=not progress, desc=label or "predict",
               smoothing=0.05)
    taken, counts = classical_tiers(sampler.points, query, tiers, out, tree=sampler.tree,
                                    rank=sampler.leaf_rank, split=split, name=name, bar=bar)
    positions = np.flatnonzero(~taken)
    if summary is not None:
        summary["fast_share"] = 1.0 - positions.size / query.size
        summary["fast_tiers"] = [list(t) for t in tiers]
        summary["fast_shares"] = [c / query.size for c in counts]
    angle = inference.share_angle if share_angle is None else float(share_angle)

    def network(rows: np.ndarray) -> np.ndarray:  # positions -> the network's normals
        return _network(model, points, query, positions[rows], sampler, bar, split=split,
                        chunk=chunk, batch_size=batch_size, seed=seed, name=label,
                        dtype=dtype)

    if angle > 0 and sampler.neighbours is not None and positions.size > 1:
        # The shared tier (a knn patch depends on its centre alone, so the network's normals
        # at the points it runs on are the full network's).
        out[positions], shared = sharing.predict_shared(
            sampler.points, sampler.tree, query[positions], network,
            stride=inference.share_stride, neighbours=inference.share_neighbours,
            min_anchors=inference.share_min_anchors, max_angle=angle, on_shared=bar.update)
        shared_share = float(shared.sum()) / query.size
    else:
        out[positions] = network(np.arange(positions.size))
        shared_share = 0.0
    if summary is not None:
        summary["shared_share"] = shared_share
    bar.close()
    return out


def _network(model: Model, points: np.ndarray, query: np.ndarray, positions: np.ndarray,
             sampler: PatchSampler, bar: tqdm, *, split: bool, chunk: int, batch_size: int,
             seed: int, name: str | None, dtype: str | None) -> np.ndarray:
    """The network's normals at ``query[positions]``, `chunk` positions per `predict` call,
    advancing `bar`; with `split`, each process computes whole BLOCKs of its share
    (numbered as in one process), the shares are gathered and the bar advances by all of
    them. Returns (positions.size, 3) float32."""
    first, stop = distributed.process_rows(positions.size, align=BLOCK) if split else (
        0, positions.size)
    mine = np.empty((stop - first, 3), dtype=np.float32)
    for start in range(first, stop, chunk):
        part = np.arange(start, min(start + chunk, stop))
        mine[part - first] = predict(
            model, points, query[positions[part]], batch_size=batch_size, seed=seed,
            progress=False if split else bar, name=name, block_start=start // BLOCK,
            sampler=sampler, dtype=dtype).normals
    if not split:
        return mine
    every = distributed.gather_rows(mine)
    bar.update(positions.size)
    return every
