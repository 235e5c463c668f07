"""The inference layer: a model and everything done with it (one package, three modules).

    model = load_model("runs/cpu-0.05")              # a run folder or an exported model
    model = resolve_model(None)                       # the shipped weights
    pred = predict(model, points, query_indices)      # a Prediction: named per-point outputs
    pred.normals                                      # (M, 3) unit, unoriented
    sampler = model.sampler(points, normals)          # the model's patches of a cloud

Models: `load_model`, `load_default_model`, `resolve_model`, `export_model`, `random_model`,
`average_models` (a weight average) and `at_radii` (the same networks at other radii).
`Model.sampler` is the model's `PatchSampler` (`PatchSampler.for_model`, which training
calls before there is a model, is the one place a sampler is built from a config).
`predict` is the one prediction loop of the package: evaluation, training's validation and
the command all call it; `predict_normals` is its checked, chunked form for whole clouds
(neighbourhood overrides, the fast path) that returns the normals only.

    models       Model and its life: load, export, the shipped weights, averages, radii
    prediction   Prediction, block_batches, predict (the network over patches, by blocks)
    clouds       predict_normals (whole clouds: checks, overrides, fast path, chunks),
                 the fast path's tiers (fast_path_tiers, classical_tiers) and
                 neighbourhood_summary
    sharing      the shared tier: the network at anchors, their agreeing mean between
"""

from jaxnormals.inference.clouds import (
    MIN_PATCH_POINTS,
    classical_tiers,
    fast_path_tiers,
    neighbourhood_summary,
    predict_normals,
)
from jaxnormals.inference.models import (
    DEFAULT_MODEL,
    Model,
    at_radii,
    average_models,
    default_model_path,
    export_model,
    load_default_model,
    load_model,
    random_model,
    resolve_model,
)
from jaxnormals.inference.prediction import (
    BLOCK,
    CHUNK_FROM_WIDTH,
    DEFAULT_BATCH_SIZE,
    FALLBACK_NEIGHBOURS,
    INFERENCE_CHUNK,
    Prediction,
    block_batches,
    compute_dtype,
    fast_bf16,
    inference_chunk,
    predict,
)

__all__ = [
    "BLOCK",
    "CHUNK_FROM_WIDTH",
    "DEFAULT_BATCH_SIZE",
    "DEFAULT_MODEL",
    "FALLBACK_NEIGHBOURS",
    "INFERENCE_CHUNK",
    "MIN_PATCH_POINTS",
    "Model",
    "Prediction",
    "at_radii",
    "average_models",
    "block_batches",
    "classical_tiers",
    "compute_dtype",
    "default_model_path",
    "export_model",
    "fast_bf16",
    "fast_path_tiers",
    "inference_chunk",
    "load_default_model",
    "load_model",
    "neighbourhood_summary",
    "predict",
    "predict_normals",
    "random_model",
    "resolve_model",
]
