"""The older keyword form of the whole-cloud prediction, for existing callers (benchmarks,
scripts): `predict_normals` and the flat-PCA tiers alone (`fast_path_tiers`,
`classical_tiers`). New code calls `stages.cloud_normals` with a `PredictOptions`.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from jaxnormals.config import InferenceConfig
from jaxnormals.errors import InputError
from jaxnormals.inference.models import Model
from jaxnormals.inference.stages import cloud_normals, run_tiers
from jaxnormals.options import DEFAULT_BATCH_SIZE, Neighbourhood, PredictOptions, Rule

__all__ = ["classical_tiers", "fast_path_tiers", "predict_normals"]


def fast_path_tiers(inference: InferenceConfig, num_cloud_points: int, *,
                    fast_variation: float | None = None,
                    wide_variation: float | None = None) -> list[tuple[int, float]]:
    """The flat-PCA tiers of a cloud: [(neighbour count, variation threshold), ...]; a
    threshold of 0 or a cloud smaller than the tier's neighbourhood drops it (None: the
    model's threshold)."""
    fast = inference.fast_variation if fast_variation is None else float(fast_variation)
    wide = inference.wide_variation if wide_variation is None else float(wide_variation)
    tiers = [(inference.fast_neighbours, fast), (inference.wide_neighbours, wide)]
    return [(k, t) for k, t in tiers if t > 0 and num_cloud_points >= k]


def classical_tiers(points: np.ndarray, query: np.ndarray, tiers: list[tuple[int, float]],
                    out: np.ndarray, **kwargs: Any) -> tuple[np.ndarray, list[int]]:
    """The flat-PCA tiers alone on a query (`stages.run_tiers`; ``tree=`` is passed on)."""
    return run_tiers(points, query, tiers, out, tree=kwargs.get("tree"))


def predict_normals(model: Model, points: np.ndarray, query_indices: np.ndarray | None = None,
                    *, batch_size: int = DEFAULT_BATCH_SIZE, seed: int = 0,
                    chunk_size: int | None = 100_000, radius: float | None = None,
                    neighbours: int | None = None, progress: bool = False,
                    name: str | os.PathLike | None = None,
                    summary: dict[str, Any] | None = None,
                    fast_variation: float | None = None,
                    wide_variation: float | None = None, share_angle: float | None = None,
                    dtype: str | None = None, across_processes: bool = False) -> np.ndarray:
    """(M, 3) float32 unoriented normals at `query_indices` (None: all): `cloud_normals`
    with the model's settings changed by these keywords (None: the model's). As before,
    ``fast_variation=0`` turns both flat-PCA tiers off; `summary` receives the summary."""
    if radius is not None and neighbours is not None:
        raise InputError("give a radius or a neighbour count, not both", path=name)
    hood = (Neighbourhood(Rule.RADIUS, radius) if radius is not None
            else Neighbourhood(Rule.KNN, neighbours) if neighbours is not None
            else Neighbourhood())
    if fast_variation is not None and fast_variation == 0 and wide_variation is None:
        wide_variation = 0.0
    settings = [f"inference.{field}={value!r}" for field, value in (
        ("fast_variation", fast_variation), ("wide_variation", wide_variation),
        ("share_angle", share_angle)) if value is not None]
    if chunk_size is not None:
        settings.append(f"inference.chunk_size={chunk_size!r}")
    options = PredictOptions(neighbourhood=hood, dtype=dtype, batch_size=batch_size, seed=seed,
                             settings=tuple(settings))
    result = cloud_normals(model, points, options, query_indices=query_indices,
                           progress=progress, name=name, across_processes=across_processes)
    if summary is not None:
        summary.update(result.summary)
    return result.normals
