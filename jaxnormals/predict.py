"""Normals for whole clouds: the shipped model, deterministic chunked prediction, files.

    normals = estimate_normals(points)                       # shipped weights, unoriented
    normals = estimate_normals(points, orient=True)          # + MST orientation
    predict_file("scan.ply", "scan_normals.ply", model="runs/cpu")   # input + normals
    predict_files(["a.laz", "scans/"], "out/")               # many files, one model load

Prediction runs through `jaxnormals.inference.predict_cloud`, whose patch sampling is
reproducible per point position: the query is cut into blocks of ``BLOCK`` consecutive
positions and block ``b`` draws its random patch subsets from
``np.random.default_rng([seed, b])``. The result therefore depends only on ``seed``
and the point order -- not on ``batch_size`` nor on ``chunk_size`` -- so a cloud
processed in chunks gives the normals it gives in one go.

Memory: the cloud and its cKDTree (O(N)), the (M, 3) output, and O(batch_size * S * K)
of patches in flight; nothing of size N * K is ever allocated.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Sequence
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from jaxnormals import baselines, checkpoints, io, orientation
from jaxnormals.errors import CheckpointError, InputError
from jaxnormals.inference import (
    BLOCK,
    DEFAULT_BATCH_SIZE,
    FALLBACK_NEIGHBOURS,
    Model,
    load_model,
    predict_cloud,
)
from jaxnormals.sampling import PatchSampler

__all__ = [
    "BLOCK",
    "DEFAULT_MODEL",
    "FALLBACK_NEIGHBOURS",
    "check_cloud_geometry",
    "check_orientation_args",
    "check_scales",
    "default_model_path",
    "estimate_normals",
    "export_model",
    "load_default_model",
    "orient_normals",
    "predict_file",
    "predict_files",
    "predict_normals",
    "resolve_model",
]


# The model name of the shipped weights, in every command (--ckpt, --init-from).
DEFAULT_MODEL = "default"


def default_model_path() -> Path:
    """The folder of the shipped weights: ``jaxnormals/weights/default`` (may be absent)."""
    return Path(str(resources.files("jaxnormals"))) / "weights" / "default"


def load_default_model() -> Model:
    """Loads the shipped model.

    Raises:
      CheckpointError: this install has no shipped weights.
    """
    path = default_model_path()
    if not (path / checkpoints.CONFIG_FILE).is_file():
        raise CheckpointError(f"no shipped weights in this install (looked in {path}); "
                              f"pass --ckpt RUN (a run folder written by train.py)")
    model = load_model(path)
    return Model(model.config, model.variables, "default")


def resolve_model(model: Model | str | os.PathLike | None) -> Model:
    """A `Model` from a Model, a run-folder path, or ``"default"``/None (the shipped weights;
    a folder named default is ``./default``)."""
    if model is None or (isinstance(model, str) and model == DEFAULT_MODEL):
        return load_default_model()
    if isinstance(model, Model):
        return model
    if isinstance(model, str | os.PathLike):
        return load_model(model)
    raise TypeError(f"model must be a Model, a run-folder path or None, got {type(model)}")


def export_model(model: Model, out_dir: str | os.PathLike) -> Path:
    """Writes a model folder that `load_model` reads: config.json, model_info.json and
    the variables only (no optimizer state) as checkpoint step 0 under checkpoints/best.

    Args:
      model: the model to export.
      out_dir: the destination folder (created; an earlier export there is replaced).
    Returns:
      the folder, as a Path.
    """
    out = Path(out_dir)
    checkpoints.write_run_header(out, model.config)
    paths = checkpoints.run_paths(out)
    mgr = checkpoints.manager(paths["best"], max_to_keep=1)
    checkpoints.save(mgr, 0, {"variables": model.variables}, {"exported": True})
    mgr.close()
    return out


def check_scales(model: Model, scales: Sequence[float] | None) -> None:
    """Raises InputError unless `scales` (if given) are the scales the model was trained with.

    Args:
      model: the model.
      scales: patch radii as fractions of the bounding-box diagonal, or None (no check).
    """
    if scales is None:
        return
    want = tuple(float(s) for s in model.scales)
    got = tuple(float(s) for s in scales)
    if len(got) != len(want) or not np.allclose(got, want, rtol=1e-6, atol=0):
        raise InputError(f"model {model.name!r} was trained with scales "
                         f"{', '.join(map(str, want))}; got --scales "
                         f"{', '.join(map(str, got))} (the scales are part of the model: "
                         f"omit --scales, or pass --ckpt with a model trained at those scales)")


def check_cloud_geometry(points: np.ndarray, *, name: str | os.PathLike | None = None) -> None:
    """Raises InputError for clouds that have no normals to estimate.

    Needs at least 3 points, finite coordinates, a non-zero extent, and points not all on
    one line (fewer points than a patch's K are fine: patches resample with replacement).

    Args:
      points: (N, 3) float coordinates.
      name: the file or cloud name, for messages.
    """
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"points must have shape (N, 3), got {pts.shape}", path=name)
    n = pts.shape[0]
    if n < 3:
        raise InputError(f"a cloud needs at least 3 points to estimate normals, got {n}",
                         path=name)
    finite = np.isfinite(pts).all(axis=1)
    if not finite.all():
        raise InputError(f"NaN or infinite coordinates in {int((~finite).sum())} points "
                         f"(first: point {int(np.argmin(finite))}, 0-based)", path=name)
    pts = pts.astype(np.float64)
    extent = float(np.linalg.norm(pts.max(axis=0) - pts.min(axis=0)))
    if extent <= 0.0:
        raise InputError("the cloud has zero extent (all points coincide)", path=name)
    centred = (pts - pts.mean(axis=0)) / extent
    sv = np.linalg.svd(centred.T @ centred / n, compute_uv=False)
    if sv[1] <= 1e-12 * sv[0]:
        raise InputError("all points lie on one line: a normal is undefined", path=name)


# A patch should hold at least this many distinct points: fewer and the network sees
# a handful of resampled points (describe_neighbourhood warns).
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
                    fast_variation: float | None = None) -> np.ndarray:
    """Unoriented normals at `query_indices` of a cloud, in bounded memory.

    The query is processed `chunk_size` positions at a time (rounded up to a multiple of
    BLOCK), each chunk by `inference.predict_cloud` with its first block number and one
    shared `PatchSampler`; the network compiles once (the last batch is padded). The output
    depends only on (`seed`, point order), not on `batch_size` or `chunk_size`.
    At an isolated point (its smallest patch ball holds no other point, e.g. in a cloud
    of a few far-apart points) the network has no input; the PCA normal of its
    FALLBACK_NEIGHBOURS nearest points is returned there instead.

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
    Returns:
      (M, 3) float32 unit normals (sign arbitrary).
    Raises:
      InputError: bad points (see `check_cloud_geometry`), indices or arguments.
    """
    check_cloud_geometry(points, name=name)
    for arg, value in (("batch_size", batch_size), ("chunk_size", chunk_size)):
        if value is not None and (int(value) != value or value < 1):
            raise InputError(f"{arg} must be a positive integer, got {value}", path=name)
    if int(seed) != seed or seed < 0:
        raise InputError(f"seed must be a non-negative integer, got {seed}", path=name)
    if radius is not None and not (isinstance(radius, int | float) and 0 < radius < math.inf):
        raise InputError(f"radius must be a finite number > 0, got {radius}", path=name)
    sampler = PatchSampler.for_model(model.config, points, None, radius=radius,
                                     neighbours=neighbours, name=name)
    if summary is not None:
        summary.update(neighbourhood_summary(sampler))
    n = sampler.num_cloud_points
    query = np.arange(n) if query_indices is None else np.asarray(query_indices)
    if query.ndim != 1 or query.size == 0:
        raise InputError(f"query_indices must be a non-empty 1-D index array, got shape "
                         f"{query.shape}", path=name)
    chunk = query.size if chunk_size is None else int(chunk_size)
    chunk = max(BLOCK, math.ceil(chunk / BLOCK) * BLOCK)
    label = None if name is None else os.fspath(name)
    out = np.empty((query.size, 3), dtype=np.float32)
    inference = model.config.inference
    threshold = inference.fast_variation if fast_variation is None else float(fast_variation)
    if not 0 <= threshold <= 1 / 3:
        raise InputError(f"fast_variation must be in [0, 1/3], got {threshold}", path=name)
    bar = tqdm(total=query.size, unit="pt", disable=not progress, desc=label or "predict",
               smoothing=0.05)
    positions = np.arange(query.size)
    if threshold > 0 and n >= inference.fast_neighbours:
        fast_normals, variation = baselines.pca_with_variation(
            sampler.points, query, k=inference.fast_neighbours, tree=sampler.tree, workers=-1,
            source=name)
        flat = variation < threshold
        out[flat] = fast_normals[flat]
        positions = np.flatnonzero(~flat)
        bar.update(int(flat.sum()))
    if summary is not None:
        summary["fast_share"] = 1.0 - positions.size / query.size
    for start in range(0, positions.size, chunk):
        part = positions[start:start + chunk]
        out[part] = predict_cloud(
            model, points, query[part], batch_size=batch_size, seed=seed,
            progress=bar, name=label, block_start=start // BLOCK, sampler=sampler).normals
    bar.close()
    return out


def estimate_normals(points: np.ndarray, *, model: Model | str | os.PathLike | None = None,
                     orient: bool = False, viewpoint: Sequence[float] | None = None,
                     k: int = 10, batch_size: int = DEFAULT_BATCH_SIZE, seed: int = 0,
                     radius: float | None = None, neighbours: int | None = None,
                     progress: bool = False) -> np.ndarray:
    """Normals of every point of a cloud (the library entry point).

    Args:
      points: (N, 3) float coordinates, N >= 3, not all on one line.
      model: a `Model`, a run-folder path, or ``"default"``/None for the shipped weights.
      orient: make the signs consistent by MST propagation (`orientation.orient_mst`),
        outward on closed surfaces.
      viewpoint: (3,) position to orient toward instead (`orientation.orient_towards`).
      k: neighbours of the orientation graph.
      batch_size: patches per network call.
      seed: seed of the random patch subsets.
      radius, neighbours: override the model's neighbourhood (see `predict_normals`).
      progress: show a progress bar.
    Returns:
      (N, 3) float32 unit normals; unoriented unless `orient` or `viewpoint` is given.
    Raises:
      InputError: bad points or arguments. CheckpointError: no such model.
    """
    check_orientation_args(viewpoint=viewpoint, k=k)
    m = resolve_model(model)
    normals = predict_normals(m, points, batch_size=batch_size, seed=seed, radius=radius,
                              neighbours=neighbours, progress=progress)
    return orient_normals(points, normals, orient=orient, viewpoint=viewpoint, k=k)


def orient_normals(points: np.ndarray, normals: np.ndarray, *, orient: bool = False,
                   viewpoint: Sequence[float] | None = None, k: int = 10) -> np.ndarray:
    """Applies the requested orientation: a viewpoint wins over MST; neither: unchanged.

    Args:
      points: (N, 3) float coordinates.
      normals: (N, 3) float normals.
      orient: MST propagation when True.
      viewpoint: (3,) position to orient toward, or None.
      k: neighbours of the MST graph.
    Returns:
      (N, 3) float32 normals.
    """
    if viewpoint is not None:
        return orientation.orient_towards(points, normals, np.asarray(viewpoint))
    if orient:
        return orientation.orient_mst(points, normals, k=k)
    return np.asarray(normals, dtype=np.float32)


def check_orientation_args(*, viewpoint: Sequence[float] | None = None, k: int = 10) -> None:
    """Raises InputError unless `k` is a positive integer and `viewpoint` (if given) three
    finite numbers: checked before any prediction, not after it."""
    if isinstance(k, bool) or not isinstance(k, int | np.integer) or k < 1:
        raise InputError(f"k must be a positive integer, got {k!r}")
    if viewpoint is not None:
        try:
            view = np.asarray(viewpoint, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            view = np.zeros(0)
        if view.shape != (3,) or not np.isfinite(view).all():
            raise InputError(f"viewpoint must be 3 finite numbers x, y, z, got {viewpoint!r}")


def predict_files(inputs: Sequence[str | os.PathLike], output: str | os.PathLike, *,
                  model: Model | str | os.PathLike | None = None,
                  scales: Sequence[float] | None = None, columns: Sequence[str] | None = None,
                  orient: bool = False, viewpoint: Sequence[float] | None = None, k: int = 10,
                  batch_size: int = DEFAULT_BATCH_SIZE, seed: int = 0,
                  chunk_size: int | None = 100_000, radius: float | None = None,
                  neighbours: int | None = None, fast_variation: float | None = None,
                  progress: bool = False,
                  report: Callable[[dict[str, Any]], None] | None = None
                  ) -> list[dict[str, Any]]:
    """Predicts the normals of many clouds with one model, each written as input + normals.

    Every path and argument is checked first (`io.plan_outputs`: inputs exist and are
    readable formats, outputs writable and never an input; then `k`, `viewpoint`,
    `columns`, `radius`, `neighbours`, `fast_variation`), then the model is loaded once
    (and `scales` checked), then each cloud is read, predicted and written (atomically)
    in turn. An error stops at that cloud: the clouds before it are written, nothing of
    it or after it.

    Args:
      inputs: cloud files, or folders of them.
      output: the output file (one input) or folder; see `io.plan_outputs`.
      model: a `Model`, a run-folder path, ``"default"`` or None for the shipped weights.
      scales: the patch scales expected, or None; must equal the model's.
      columns: the name of every column of text/``.npy`` inputs (see `io.read_cloud`).
      orient, viewpoint, k: see `orient_normals`.
      batch_size, seed, chunk_size, radius, neighbours, fast_variation, progress: see
        `predict_normals`.
      report: called with each cloud's summary as soon as it is written.
    Returns:
      one summary dict per cloud: input, output, points, model, scales, seconds,
      points_per_second, neighbourhood (`neighbourhood_summary`: the rule, radii and patch
      sizes used, warnings, fast_share).
    Raises:
      InputError: a bad path or argument, unreadable/invalid input, mismatched scales.
      CheckpointError: no such model.
    """
    jobs = io.plan_outputs(inputs, output)
    check_orientation_args(viewpoint=viewpoint, k=k)
    _check_patch_args(radius=radius, neighbours=neighbours, fast_variation=fast_variation)
    if columns is not None:
        columns = io.check_column_names(columns, source="--columns")
        other = next((src for src, _ in jobs
                      if src.suffix.lower() not in io.COLUMN_EXTENSIONS), None)
        if other is not None:
            raise InputError(f"--columns names the columns of text and .npy files, not of "
                             f"{other.suffix} files", path=other)
    m = resolve_model(model)
    check_scales(m, scales)
    summaries = []
    for src, dst in jobs:
        cloud = io.read_cloud(src, columns=columns)
        start = time.perf_counter()
        used: dict[str, Any] = {}
        normals = predict_normals(m, cloud.points, batch_size=batch_size, seed=seed,
                                  chunk_size=chunk_size, radius=radius, neighbours=neighbours,
                                  fast_variation=fast_variation, progress=progress,
                                  name=src, summary=used)
        normals = orient_normals(cloud.points, normals, orient=orient, viewpoint=viewpoint, k=k)
        seconds = time.perf_counter() - start
        io.save_cloud(dst, io.with_normals(cloud, normals), make_parents=True)
        n = cloud.points.shape[0]
        summary = {"input": str(src), "output": str(dst), "points": n, "model": m.name,
                   "scales": m.scales, "seconds": seconds,
                   "points_per_second": n / seconds if seconds > 0 else float("inf"),
                   "neighbourhood": used}
        if report is not None:
            report(summary)
        summaries.append(summary)
    return summaries


def _check_patch_args(*, radius: float | None, neighbours: int | None,
                      fast_variation: float | None) -> None:
    """Raises InputError for a bad neighbourhood override or fast-path threshold, before
    any work (`predict_normals` checks them again, per cloud)."""
    if radius is not None and not (isinstance(radius, int | float) and 0 < radius < math.inf):
        raise InputError(f"radius must be a finite number > 0, got {radius}")
    if neighbours is not None and (isinstance(neighbours, bool) or int(neighbours) != neighbours
                                   or neighbours < 1):
        raise InputError(f"neighbours must be a positive integer, got {neighbours}")
    if fast_variation is not None and not 0 <= fast_variation <= 1 / 3:
        raise InputError(f"fast_variation must be in [0, 1/3], got {fast_variation}")


def predict_file(input_path: str | os.PathLike, output_path: str | os.PathLike, *,
                 model: Model | str | os.PathLike | None = None,
                 scales: Sequence[float] | None = None, columns: Sequence[str] | None = None,
                 orient: bool = False, viewpoint: Sequence[float] | None = None, k: int = 10,
                 batch_size: int = DEFAULT_BATCH_SIZE, seed: int = 0,
                 chunk_size: int | None = 100_000, radius: float | None = None,
                 neighbours: int | None = None, fast_variation: float | None = None,
                 progress: bool = False) -> dict[str, Any]:
    """Reads a cloud, predicts its normals and writes the cloud with them.

    The output is the input plus normals (`io.save_cloud`): every PLY property, element
    and comment, every text column, every LAS dimension, in the input's precision; the
    format follows the output's extension. Normals already in the input are replaced.
    The output is written atomically at the end: an error or an interrupt leaves neither
    an output nor a temporary file. The output is never the input.

    Args:
      input_path: the cloud to read.
      output_path: the file to write, or an existing folder (the input's name there).
      model, scales, columns, orient, viewpoint, k, batch_size, seed, chunk_size, radius,
        neighbours, fast_variation, progress: see `predict_files`.
    Returns:
      a summary dict: input, output, points, model, scales, seconds, points_per_second,
      neighbourhood (`neighbourhood_summary`: the rule, radii and patch sizes used,
      warnings).
    Raises:
      InputError: unreadable/invalid input, unwritable output, mismatched scales.
      CheckpointError: no such model.
    """
    return predict_files([input_path], output_path, model=model, scales=scales,
                         columns=columns, orient=orient, viewpoint=viewpoint, k=k,
                         batch_size=batch_size, seed=seed, chunk_size=chunk_size,
                         radius=radius, neighbours=neighbours, fast_variation=fast_variation,
                         progress=progress)[0]
