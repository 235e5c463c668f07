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
from tqdm.auto import tqdm

from jaxnormals import baselines, distributed
from jaxnormals.checks import check_cloud, check_indices, check_int, check_patch_overrides
from jaxnormals.inference.models import Model
from jaxnormals.inference.prediction import BLOCK, DEFAULT_BATCH_SIZE, predict
from jaxnormals.sampling import PatchSampler

# A patch should hold at least this many distinct points: fewer and the network sees
# a handful of resampled points (`neighbourhood_summary` warns).
MIN_PATCH_POINTS = 32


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


def predict_normals(model: Model, points: np.ndarray, query_indices: np.ndarray | None = None,
                    *, batch_size: int = DEFAULT_BATCH_SIZE, seed: int = 0,
                    chunk_size: int | None = 100_000, radius: float | None = None,
                    neighbours: int | None = None, progress: bool = False,
                    name: str | os.PathLike | None = None,
                    summary: dict[str, Any] | None = None,
                    fast_variation: float | None = None,
                    across_processes: bool = False) -> np.ndarray:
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
    cloud, runs the fast path on its share of the query and the network on its share of the
    rest (BLOCK-aligned, with the blocks' own numbers), and the shares are gathered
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
      summary: a dict that receives `neighbourhood_summary` of the patches used, and
        ``fast_share``, the fraction of the query given the fast path's normal.
      fast_variation: the fast path's threshold (see config.InferenceConfig; 0 = the
        network everywhere), or None for the model's ``config.inference.fast_variation``.
        Where the network runs, knn models give exactly the normals of the full network.
      across_processes: split the work over every process of the run (see above); the
        progress bar then counts this process's share.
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
    threshold = inference.fast_variation if fast_variation is None else float(fast_variation)
    check_patch_overrides(radius=radius, neighbours=neighbours, fast_variation=threshold,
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
    positions = np.arange(query.size)
    fast = threshold > 0 and n >= inference.fast_neighbours
    lo, hi = distributed.process_rows(query.size) if split else (0, query.size)
    if fast:
        fast_normals, variation = baselines.pca_with_variation(
            sampler.points, query[lo:hi], k=inference.fast_neighbours, tree=sampler.tree,
            workers=-1, source=name)
        flat = variation < threshold
        if split:  # the flat points and their normals of every share
            flat = distributed.gather_rows(flat)
            fast_normals = distributed.gather_rows(fast_normals.astype(np.float32))
        out[flat] = fast_normals[flat]
        positions = np.flatnonzero(~flat)
    if summary is not None:
        summary["fast_share"] = 1.0 - positions.size / query.size
    # The network's share: whole blocks of `positions`, numbered as in one process.
    first, stop = distributed.process_rows(positions.size, align=BLOCK) if split else (
        0, positions.size)
    bar = tqdm(total=(stop - first) if split else query.size, unit="pt",
               disable=not progress, desc=label or "predict", smoothing=0.05)
    if not split:
        bar.update(query.size - positions.size)
    mine = np.empty((stop - first, 3), dtype=np.float32)
    for start in range(first, stop, chunk):
        part = np.arange(start, min(start + chunk, stop))
        mine[part - first] = predict(
            model, points, query[positions[part]], batch_size=batch_size, seed=seed,
            progress=bar, name=label, block_start=start // BLOCK, sampler=sampler).normals
    out[positions] = distributed.gather_rows(mine) if split else mine
    bar.close()
    return out
