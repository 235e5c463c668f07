"""Normals for whole clouds: the library entry point and the file command.

    normals = estimate_normals(points)                       # shipped weights, unoriented
    normals = estimate_normals(points, orient=True)          # + MST orientation
    predict_file("scan.ply", "scan_normals.ply", model="runs/cpu")   # input + normals
    predict_files(["a.laz", "scans/"], "out/")               # many files, one model load

Models and prediction live in `jaxnormals.inference` (`predict_normals`, `resolve_model`,
`export_model`, ... are re-exported here for existing callers); this module reads and writes
the files and orients the result.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Sequence
from typing import Any

import jax
import numpy as np

from jaxnormals import distributed, io, orientation
from jaxnormals.checks import check_patch_overrides
from jaxnormals.errors import InputError
from jaxnormals.inference import (
    BLOCK,
    DEFAULT_BATCH_SIZE,
    DEFAULT_MODEL,
    FALLBACK_NEIGHBOURS,
    MIN_PATCH_POINTS,
    Model,
    default_model_path,
    export_model,
    load_default_model,
    neighbourhood_summary,
    predict_normals,
    resolve_model,
)
from jaxnormals.orientation import check_orientation_args

__all__ = [
    "BLOCK",
    "DEFAULT_MODEL",
    "FALLBACK_NEIGHBOURS",
    "MIN_PATCH_POINTS",
    "check_orientation_args",
    "check_scales",
    "default_model_path",
    "estimate_normals",
    "export_model",
    "load_default_model",
    "neighbourhood_summary",
    "orient_normals",
    "predict_file",
    "predict_files",
    "predict_normals",
    "resolve_model",
]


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


def predict_files(inputs: Sequence[str | os.PathLike], output: str | os.PathLike, *,
                  model: Model | str | os.PathLike | None = None,
                  scales: Sequence[float] | None = None, columns: Sequence[str] | None = None,
                  orient: bool = False, viewpoint: Sequence[float] | None = None, k: int = 10,
                  batch_size: int = DEFAULT_BATCH_SIZE, seed: int = 0,
                  chunk_size: int | None = 100_000, radius: float | None = None,
                  neighbours: int | None = None, fast_variation: float | None = None,
                  wide_variation: float | None = None, share_angle: float | None = None,
                  dtype: str | None = None, progress: bool = False,
                  report: Callable[[dict[str, Any]], None] | None = None
                  ) -> list[dict[str, Any]]:
    """Predicts the normals of many clouds with one model, each written as input + normals.

    Every path and argument is checked first (`io.plan_outputs`: inputs exist and are
    readable formats, outputs writable and never an input; then `k`, `viewpoint`,
    `columns`, `radius`, `neighbours`, `fast_variation`, `wide_variation`, `share_angle`,
    `dtype`), then the
    model is loaded once (and `scales` checked), then each cloud is read, predicted and
    written (atomically) in turn. An error stops at that cloud: the clouds before it are
    written, nothing of it or after it.

    Several processes (`distributed.initialize` first; every process calls this with the
    same arguments): with at least as many clouds as processes, the clouds are shared out
    (`distributed.assign_files`, by size) and each process predicts and writes its own;
    otherwise each cloud is split over every process (`predict_normals` with
    ``across_processes``) and process 0 writes it. Either way the files are those of one
    process, the progress bar and `report` are process 0's (`report` sees the other
    processes' clouds after they are all done), and every process returns every summary.
    An error on one process is raised on every process once the others have finished
    (their clouds are written).

    Args:
      inputs: cloud files, or folders of them.
      output: the output file (one input) or folder; see `io.plan_outputs`.
      model: a `Model`, a run-folder path, ``"default"`` or None for the shipped weights.
      scales: the patch scales expected, or None; must equal the model's.
      columns: the name of every column of text/``.npy`` inputs (see `io.read_cloud`).
      orient, viewpoint, k: see `orient_normals`.
      batch_size, seed, chunk_size, radius, neighbours, fast_variation, wide_variation,
        share_angle, dtype, progress: see `predict_normals`.
      report: called with each cloud's summary as soon as it is written.
    Returns:
      one summary dict per cloud: input, output, points, model, scales, neighbours (a knn
      model's trained counts, else []), seconds, points_per_second, neighbourhood
      (`neighbourhood_summary`: the rule, radii and patch sizes used, warnings, and the
      fast path's fast_share, fast_tiers, fast_shares, and the shared tier's shared_share).
    Raises:
      InputError: a bad path or argument, unreadable/invalid input, mismatched scales.
      CheckpointError: no such model.
    """
    jobs = io.plan_outputs(inputs, output)
    check_orientation_args(viewpoint=viewpoint, k=k)
    check_patch_overrides(radius=radius, neighbours=neighbours, fast_variation=fast_variation,
                          wide_variation=wide_variation, share_angle=share_angle, dtype=dtype)
    if columns is not None:
        columns = io.check_column_names(columns, source="--columns")
        other = next((src for src, _ in jobs
                      if src.suffix.lower() not in io.COLUMN_EXTENSIONS), None)
        if other is not None:
            raise InputError(f"--columns names the columns of text and .npy files, not of "
                             f"{other.suffix} files", path=other)
    m = resolve_model(model)
    check_scales(m, scales)
    here, processes = jax.process_index(), jax.process_count()
    split_files = processes > 1 and len(jobs) >= processes
    owners = (distributed.assign_files([os.path.getsize(src) for src, _ in jobs])
              if split_files else [here] * len(jobs))
    main = distributed.is_main()
    summaries: list[dict[str, Any] | None] = [None] * len(jobs)
    failure: Exception | None = None
    for j, (src, dst) in enumerate(jobs):
        if owners[j] != here:
            continue
        try:
            summaries[j] = _predict_one(
                m, src, dst, columns=columns, orient=orient, viewpoint=viewpoint, k=k,
                batch_size=batch_size, seed=seed, chunk_size=chunk_size, radius=radius,
                neighbours=neighbours, fast_variation=fast_variation,
                wide_variation=wide_variation, share_angle=share_angle, dtype=dtype,
                progress=progress and main,
                across_processes=processes > 1 and not split_files,
                write=main or split_files)
        except Exception as e:  # noqa: BLE001 - raised below, once every process knows
            if processes == 1:
                raise
            failure = e
        if processes > 1 and not split_files and distributed.agree_max([failure is not None])[0]:
            if failure is not None:
                raise failure
            raise InputError(f"another process failed on {src} (process 0 writes it: see "
                             f"its error)")
        if failure is not None:
            break
        if report is not None and main:
            report(summaries[j])
    if split_files:
        summaries = _share_summaries(summaries, failure, owners)
        if report is not None and main:
            for j, summary in enumerate(summaries):
                if owners[j] != 0:
                    report(summary)
    return summaries


def _predict_one(m: Model, src, dst, *, columns, orient, viewpoint, k, batch_size, seed,
                 chunk_size, radius, neighbours, fast_variation, wide_variation, share_angle,
                 dtype, progress, across_processes, write) -> dict[str, Any]:
    """Reads, predicts, orients and (when `write`) writes one cloud; returns its summary."""
    cloud = io.read_cloud(src, columns=columns)
    start = time.perf_counter()
    used: dict[str, Any] = {}
    normals = predict_normals(m, cloud.points, batch_size=batch_size, seed=seed,
                              chunk_size=chunk_size, radius=radius, neighbours=neighbours,
                              fast_variation=fast_variation,
                              wide_variation=wide_variation, share_angle=share_angle,
                              dtype=dtype, progress=progress, name=src,
                              summary=used, across_processes=across_processes)
    if write:  # a process that does not write skips the orientation too
        normals = orient_normals(cloud.points, normals, orient=orient, viewpoint=viewpoint,
                                 k=k)
    seconds = time.perf_counter() - start
    if write:
        io.save_cloud(dst, io.with_normals(cloud, normals), make_parents=True)
    n = cloud.points.shape[0]
    mc = m.config.model
    return {"input": str(src), "output": str(dst), "points": n, "model": m.name,
            "scales": m.scales, "seconds": seconds,
            "neighbours": list(mc.neighbours) if mc.neighbourhood == "knn" else [],
            "points_per_second": n / seconds if seconds > 0 else float("inf"),
            "neighbourhood": used}


def _share_summaries(summaries: list[dict[str, Any] | None], failure: Exception | None,
                     owners: list[int]) -> list[dict[str, Any]]:
    """Every process's summaries (and failures) on every process, in job order; raises this
    process's failure, or an InputError naming another process's first failure."""
    mine = {"summaries": {j: s for j, s in enumerate(summaries) if s is not None},
            "error": None if failure is None else f"{type(failure).__name__}: {failure}"}
    raw = np.frombuffer(json.dumps(mine).encode(), np.uint8)
    parts = distributed.gather_rows(np.array([raw.size], np.int64))
    every = distributed.gather_rows(raw)
    shared: dict[int, dict[str, Any]] = {}
    errors = []
    for p, stop in enumerate(np.cumsum(parts)):
        piece = json.loads(every[stop - parts[p]:stop].tobytes())
        shared.update({int(j): s for j, s in piece["summaries"].items()})
        if piece["error"] is not None:
            errors.append(f"process {p}: {piece['error']}")
    if failure is not None:
        raise failure
    if errors:
        raise InputError("; ".join(errors))
    return [shared[j] for j in range(len(owners))]


def predict_file(input_path: str | os.PathLike, output_path: str | os.PathLike, *,
                 model: Model | str | os.PathLike | None = None,
                 scales: Sequence[float] | None = None, columns: Sequence[str] | None = None,
                 orient: bool = False, viewpoint: Sequence[float] | None = None, k: int = 10,
                 batch_size: int = DEFAULT_BATCH_SIZE, seed: int = 0,
                 chunk_size: int | None = 100_000, radius: float | None = None,
                 neighbours: int | None = None, fast_variation: float | None = None,
                 wide_variation: float | None = None, share_angle: float | None = None,
                 dtype: str | None = None, progress: bool = False) -> dict[str, Any]:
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
        neighbours, fast_variation, wide_variation, share_angle, dtype, progress: see
        `predict_files`.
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
                         wide_variation=wide_variation, share_angle=share_angle, dtype=dtype,
                         progress=progress)[0]
