"""Normals for whole clouds: the library entry point and the file command.

    normals = estimate_normals(points)                       # shipped weights, unoriented
    normals = estimate_normals(points, orient=True)          # + MST orientation
    predict_file("scan.ply", "scan_normals.ply", ckpt="runs/cpu")

Models and prediction live in `jaxnormals.inference` (`predict_normals`, `resolve_model`,
`export_model`, ... are re-exported here for existing callers); this module reads and writes
the files and orients the result.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from jaxnormals import io, orientation
from jaxnormals.errors import InputError
from jaxnormals.inference import (
    BLOCK,
    DEFAULT_BATCH_SIZE,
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

__all__ = [
    "BLOCK",
    "FALLBACK_NEIGHBOURS",
    "MIN_PATCH_POINTS",
    "check_scales",
    "default_model_path",
    "estimate_normals",
    "export_model",
    "load_default_model",
    "neighbourhood_summary",
    "orient_normals",
    "predict_file",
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
      model: a `Model`, a run-folder path, or None for the shipped weights.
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


def predict_file(input_path: str | os.PathLike, output_path: str | os.PathLike, *,
                 model: Model | str | os.PathLike | None = None,
                 scales: Sequence[float] | None = None, orient: bool = False,
                 viewpoint: Sequence[float] | None = None, k: int = 10,
                 batch_size: int = DEFAULT_BATCH_SIZE, seed: int = 0,
                 chunk_size: int | None = 100_000, radius: float | None = None,
                 neighbours: int | None = None, fast_variation: float | None = None,
                 progress: bool = False) -> dict[str, Any]:
    """Reads a cloud, predicts its normals and writes the cloud with them.

    Formats by extension (see `io.read_cloud` / `io.write_cloud`): ``.ply`` (adds nx ny nz
    properties), ``.xyz``/``.pts``/``.txt`` (six columns), ``.npy`` ((N, 6) float32).
    Normals already in the input are replaced. The output is written atomically at the
    end: an error or an interrupt leaves neither an output nor a temporary file.

    Args:
      input_path: the cloud to read.
      output_path: the file to write (its folder must exist).
      model: a `Model`, a run-folder path, or None for the shipped weights.
      scales: the patch scales expected, or None; must equal the model's.
      orient, viewpoint, k: see `orient_normals`.
      batch_size, seed, chunk_size, radius, neighbours, fast_variation, progress: see
        `predict_normals`.
    Returns:
      a summary dict: points, model, scales, seconds, points_per_second, neighbourhood
      (`neighbourhood_summary`: the rule, radii and patch sizes used, warnings).
    Raises:
      InputError: unreadable/invalid input, unwritable output, mismatched scales.
      CheckpointError: no such model.
    """
    output_path = Path(output_path)
    _check_output(output_path)
    _check_input(Path(input_path))
    m = resolve_model(model)
    check_scales(m, scales)
    cloud = io.read_cloud(input_path)
    start = time.perf_counter()
    used: dict[str, Any] = {}
    normals = predict_normals(m, cloud.points, batch_size=batch_size, seed=seed,
                              chunk_size=chunk_size, radius=radius, neighbours=neighbours,
                              fast_variation=fast_variation, progress=progress,
                              name=input_path, summary=used)
    normals = orient_normals(cloud.points, normals, orient=orient, viewpoint=viewpoint, k=k)
    seconds = time.perf_counter() - start
    io.write_cloud(output_path, cloud.points, normals)
    n = cloud.points.shape[0]
    return {"points": n, "model": m.name, "scales": m.scales, "seconds": seconds,
            "points_per_second": n / seconds if seconds > 0 else float("inf"),
            "neighbourhood": used}


def _check_input(path: Path) -> None:
    """Fails early (before loading a model) on an input that cannot be read."""
    if path.suffix.lower() not in io.CLOUD_EXTENSIONS:
        raise InputError(f"unsupported extension {path.suffix!r}; supported: "
                         f"{', '.join(io.CLOUD_EXTENSIONS)}", path=path)
    if not path.is_file():
        raise InputError("file not found" if not path.exists() else "not a file", path=path)


def _check_output(path: Path) -> None:
    """Fails early (before any prediction) on an output that cannot be written."""
    if path.suffix.lower() not in io.CLOUD_EXTENSIONS:
        raise InputError(f"unsupported output extension {path.suffix!r}; supported: "
                         f"{', '.join(io.CLOUD_EXTENSIONS)}", path=path)
    if path.is_dir():
        raise InputError("output is a folder, not a file", path=path)
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise InputError(f"cannot write output: folder {folder} does not exist", path=path)
    if not os.access(folder, os.W_OK | os.X_OK):
        raise InputError(f"cannot write output: folder {folder} is not writable", path=path)
