"""The inference layer: a model and everything done with it.

    model = load_model("runs/cpu-0.05")              # a run folder or an exported model
    model = resolve_model(None)                       # the shipped weights
    result = cloud_normals(model, points, PredictOptions(preset="exact"))
    result.normals, result.sources                    # (N, 3) unoriented; (N,) where from
    pred = run_network(model, points, query_indices)  # the network alone: a Prediction
    sampler = model.sampler(points, normals)          # the model's patches of a cloud

Three names, three levels: `cloud_normals` is the whole-cloud prediction (the stages: flat
PCA, the shared tier, the network; checks, neighbourhood, summary); `run_network` is the
batched network loop it calls (evaluation and training's validation call it directly); the
file command is `jaxnormals.predict.write_normals`.

    models       Model and its life: load, export, the shipped weights, averages, radii
    prediction   Prediction, block_batches, run_network (the network over patches, by blocks)
    stages       cloud_normals and its stages, neighbourhood_summary, the source names
    sharing      the shared tier: the network at anchors, their agreeing mean between
"""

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
    run_network,
)
from jaxnormals.inference.stages import (
    MIN_PATCH_POINTS,
    SOURCE_NAMES,
    CloudNormals,
    cloud_normals,
    neighbourhood_summary,
)

__all__ = [
    "BLOCK",
    "CHUNK_FROM_WIDTH",
    "DEFAULT_BATCH_SIZE",
    "DEFAULT_MODEL",
    "FALLBACK_NEIGHBOURS",
    "INFERENCE_CHUNK",
    "MIN_PATCH_POINTS",
    "SOURCE_NAMES",
    "CloudNormals",
    "Model",
    "Prediction",
    "at_radii",
    "average_models",
    "block_batches",
    "cloud_normals",
    "compute_dtype",
    "default_model_path",
    "export_model",
    "fast_bf16",
    "inference_chunk",
    "load_default_model",
    "load_model",
    "neighbourhood_summary",
    "random_model",
    "resolve_model",
    "run_network",
]
