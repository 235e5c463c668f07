"""Using a trained model: load it, and predict normals over whole clouds in batches.

    model = load_model("runs/cpu-0.05")            # a run folder (or an exported model)
    pred = predict_cloud(model, points, query_indices)
    pred.normals                                    # (M, 3) unit, unoriented
"""

from __future__ import annotations

import dataclasses
import functools
import os
from collections.abc import Iterator, Sequence
from typing import Any

import jax
import numpy as np
from tqdm.auto import tqdm

from jaxnormals import baselines, checkpoints, nets
from jaxnormals.config import Config, same_parameters, validate
from jaxnormals.errors import InputError
from jaxnormals.sampling import PatchSampler, prefetch


@dataclasses.dataclass(frozen=True)
class Model:
    """A model ready to use: its resolved config and its variables pytree."""

    config: Config
    variables: dict[str, Any]
    name: str = "model"

    @property
    def scales(self) -> tuple[float, ...]:
        return self.config.model.scales


def random_model(config: Config, *, seed: int = 0, name: str = "random") -> Model:
    """An untrained model (for tests and benchmarks)."""
    return Model(config, nets.init(jax.random.key(seed), config.model), name)


def at_radii(model: Model, scales: Sequence[float]) -> Model:
    """The same networks run at other patch radii, a diagnostic: patches are in radius units,
    so subnetwork s can run at any radius; which radii suit a trained model can be measured
    (``evaluate.py --radii``) and then trained at (``train.py --init-from``).

    Args:
      model: a loaded model.
      scales: one radius per subnetwork, as fractions of the bounding-box diagonal.
    Returns:
      A Model with the same variables, config.model.scales replaced, named ``name@r1,r2``.
    Raises:
      InputError: not one radius per subnetwork.
      ConfigError: radii that `config.validate` refuses (outside (0, 1), duplicates).
    """
    radii = tuple(float(s) for s in scales)
    if len(radii) != len(model.scales):
        raise InputError(f"model {model.name!r} has {len(model.scales)} scales "
                         f"{model.scales}; got {len(radii)} radii {radii}")
    config = validate(dataclasses.replace(
        model.config, model=dataclasses.replace(model.config.model, scales=radii)))
    return Model(config, model.variables, f"{model.name}@{','.join(f'{r:g}' for r in radii)}")


def average_models(models: Sequence[Model], *, name: str = "average") -> Model:
    """The uniform weight average of models of one architecture (a "model soup",
    Wortsman et al. 2022): every parameter and BatchNorm statistic is the mean of the
    models' values.

    Meant for models fine-tuned from one another (one lineage, so one loss basin); the
    average of unrelated models is a valid model that predicts badly. The config is the
    last model's.

    Args:
      models: one or more models whose configs describe the same parameters and patch
        radii (`config.same_parameters`).
      name: the result's name.
    Raises:
      InputError: no models, or models of other architectures or radii.
    """
    models = list(models)
    if not models:
        raise InputError("average_models needs at least one model")
    last = models[-1]
    for m in models[:-1]:
        if not same_parameters(m.config.model, last.config.model):  # radii included
            raise InputError(f"cannot average model {m.name!r} with {last.name!r}: their "
                             "architectures or patch radii differ")

    def mean(*leaves):
        total = sum(np.asarray(leaf, np.float64) for leaf in leaves)
        return (total / len(leaves)).astype(np.asarray(leaves[0]).dtype)

    return Model(last.config, jax.tree.map(mean, *[m.variables for m in models]), name)


def load_model(path: str | os.PathLike, *, which: str = "best") -> Model:
    """Loads a run folder written by training (or an exported model folder).

    Args:
      path: the folder holding ``config.json`` and ``checkpoints/``.
      which: "best" (lowest validation RMSE; falls back to "last") or "last".
    Raises:
      CheckpointError: the folder is missing, incomplete or from another model version.
    """
    config = checkpoints.read_run_config(path)
    like = jax.eval_shape(lambda: nets.init(jax.random.key(0), config.model))
    variables, _ = checkpoints.restore_variables(path, like, which=which)
    return Model(config, variables, os.path.basename(os.path.normpath(path)))


@dataclasses.dataclass(frozen=True)
class Prediction:
    """Per-query-point outputs of `predict_cloud`.

    Attributes:
      normals: (M, 3) float32 unit normals (unoriented).
      scale_weights: (M, S) float32 softmax gate weights (ones for one scale).
      selected_scale: (M,) int32 index of the scale whose normal was taken.
      point_logits: (M, S, K) float32 main-plane logits, when ground truth was given.
      plane_labels: (M, S, K) float32 LPFC labels, when ground truth was given.
    """

    normals: np.ndarray
    scale_weights: np.ndarray
    selected_scale: np.ndarray
    point_logits: np.ndarray | None = None
    plane_labels: np.ndarray | None = None


# Query positions per random-number block: block b of a query (positions 128 b ... 128 b
# + 127) draws its patch subsets from ``np.random.default_rng([seed, b])``.
BLOCK = 128
# Patches per network call (sampled together by the background thread) ...
DEFAULT_BATCH_SIZE = 64
# ... and per chunk inside the call (nets.apply's chunk_size) for wide networks, whose
# (batch, K, width) activations overflow the cache: on the 2-core CPU the paper's widths (1024)
# ran 2.1-2.2x faster in chunks of 8 (`bench/throughput.py`, layout 64/8 vs 64/64); the CPU
# preset's (256) ran 5-19% slower, and predicting a 100k-point cloud 20% slower, so it is
# not chunked.
INFERENCE_CHUNK = 8
CHUNK_FROM_WIDTH = 512
# Neighbours of the PCA normal used at isolated points (see `predict_cloud`).
FALLBACK_NEIGHBOURS = 10


def inference_chunk(model_config) -> int | None:
    """The chunk_size `predict_cloud` uses for a model: INFERENCE_CHUNK for wide ones."""
    widest = max(model_config.stn_point_widths[-1], model_config.point_widths_2[-1])
    return INFERENCE_CHUNK if widest >= CHUNK_FROM_WIDTH else None


@functools.lru_cache(maxsize=16)
def _forward(model_config, with_logits: bool):
    """One compiled inference function per (model config, logits wanted); static shapes."""

    def run(variables, patches):
        normal, extras = nets.apply(variables, patches, config=model_config,
                                    chunk_size=inference_chunk(model_config))
        out = (normal, extras["scale_weights"], extras["selected_scale"])
        return out + (extras["point_logits"],) if with_logits else out

    return jax.jit(run)


def block_batches(sampler: PatchSampler, query: np.ndarray, *, batch_size: int, seed: int,
                  block_start: int = 0, with_labels: bool = False,
                  ) -> Iterator[tuple[int, np.ndarray, np.ndarray | None]]:
    """The patches of a query in fixed-size batches, sampled block by block.

    Position ``i`` of `query` lies in block ``block_start + i // BLOCK``, whose patches
    are cut with ``np.random.default_rng([seed, block])``: a position's patch depends on
    (seed, its block's centres) only, not on `batch_size` nor on where the query was
    split (split at multiples of BLOCK and pass the chunk's first block). With knn patches
    a point's patch depends on (seed, the point) alone, whatever the query.

    Args:
      sampler: the cloud's `PatchSampler`.
      query: (M,) int64 centre indices.
      batch_size: patches per yielded batch.
      seed: non-negative seed.
      block_start: the block number of ``query[0]``.
      with_labels: also cut LPFC labels (the sampler needs normals).
    Yields:
      (count, (batch_size, S, K, 3) float32 patches, (batch_size, S, K) float32 labels or
      None): the first `count` rows are real, the last batch is padded by repeating rows.
    """
    pending: list[tuple[np.ndarray, np.ndarray | None]] = []
    held = 0

    def joined() -> tuple[np.ndarray, np.ndarray | None]:
        patches = np.concatenate([p for p, _ in pending])
        labels = np.concatenate([y for _, y in pending]) if with_labels else None
        return patches, labels

    for i, offset in enumerate(range(0, query.size, BLOCK)):
        # knn patches draw from (salt, centre) alone (sampling.point_keys): one generator
        # state for every block makes a point's patch depend on (seed, point) only.
        rng = np.random.default_rng(seed if sampler.neighbours is not None
                                    else [seed, block_start + i])
        centres = query[offset:offset + BLOCK]
        if with_labels:
            b = sampler.sample(centres, rng)
            pending.append((b.patches, b.plane_labels))
        else:
            pending.append((sampler.patches(centres, rng), None))
        held += centres.size
        while held >= batch_size:
            patches, labels = joined()
            yield batch_size, patches[:batch_size], None if labels is None else labels[:batch_size]
            held -= batch_size
            pending = [(patches[batch_size:], None if labels is None else labels[batch_size:])]
    if held:
        patches, labels = joined()
        pad = batch_size - held
        patches = np.pad(patches, [(0, pad)] + [(0, 0)] * 3, mode="edge")
        if labels is not None:
            labels = np.pad(labels, [(0, pad)] + [(0, 0)] * 2, mode="edge")
        yield held, patches, labels


def _check_int(value: Any, what: str, least: int, name: Any) -> int:
    if isinstance(value, bool) or int(value) != value or value < least:
        raise InputError(f"{what} must be an integer >= {least}, got {value}", path=name)
    return int(value)


def predict_cloud(model: Model, points: np.ndarray, query_indices: np.ndarray | None = None, *,
                  batch_size: int = DEFAULT_BATCH_SIZE, seed: int = 0,
                  normals: np.ndarray | None = None,
                  progress: bool | tqdm = False, name: str | None = None,
                  block_start: int = 0,
                  sampler: PatchSampler | None = None) -> Prediction:
    """Predicts normals at `query_indices` of a cloud (all points when None).

    The one prediction loop of the package: patches are cut block by block (see
    `block_batches`: results depend on `seed` and the query order only, not on
    `batch_size`) by a background sampler thread while the network runs; the last batch
    is padded so the network compiles once.

    Args:
      model: a loaded or random `Model`.
      points: (N, 3) float coordinates (any units: radii are relative to the bbox).
      query_indices: (M,) int indices of the points to estimate, or None for all.
      batch_size: patches per network call (>= 1).
      seed: seed of the random patch subsets (>= 0).
      normals: (N, 3) ground-truth normals; when given, main-plane logits and LPFC labels
        are returned too.
      progress: show a progress bar with points/s; or a tqdm bar to advance (left open,
        so that one bar spans several calls).
      name: the cloud's name, for messages.
      block_start: the block number of the query's first position (>= 0): a query split
        at multiples of BLOCK, each part predicted with its first block, gives the result
        of the whole query.
      sampler: a `PatchSampler` of these points (and of `normals` when given) with the
        model's scales and K, to reuse its trees across calls; built when None.
    Returns:
      a `Prediction`.
    Raises:
      InputError: bad points, indices or arguments; a sampler that does not fit.
    """
    batch_size = _check_int(batch_size, "batch_size", 1, name)
    seed = _check_int(seed, "seed", 0, name)
    block_start = _check_int(block_start, "block_start", 0, name)
    mc = model.config.model
    with_plane = normals is not None
    if sampler is None:
        sampler = PatchSampler.for_model(model.config, points, normals, name=name)
    elif (not np.allclose(sampler.scales, mc.scales, rtol=1e-9, atol=0)
          or sampler.num_points != mc.num_points or sampler.num_cloud_points != len(points)
          or (with_plane and not sampler.has_normals)):
        raise InputError("the sampler given does not fit this model and cloud (scales, K, "
                         "point count or normals differ)", path=name)
    n = sampler.num_cloud_points
    query = np.arange(n) if query_indices is None else np.asarray(query_indices)
    if query.ndim != 1 or query.size == 0:
        raise InputError(f"query_indices must be a non-empty 1-D index array, got shape "
                         f"{query.shape}", path=name)
    forward = _forward(mc, with_plane)
    variables = jax.device_put(model.variables)
    batches = block_batches(sampler, query, batch_size=batch_size, seed=seed,
                            block_start=block_start, with_labels=with_plane)
    outs: dict[str, list[np.ndarray]] = {"n": [], "w": [], "s": [], "l": [], "y": []}
    own_bar = not isinstance(progress, tqdm)
    bar = tqdm(total=query.size, unit="pt", disable=not progress, desc=name or "predict",
               leave=False) if own_bar else progress
    with prefetch(batches, size=2) as stream:
        for count, patches, labels in stream:
            got = jax.device_get(forward(variables, patches))
            for key, value in zip("nwsl", got, strict=False):
                outs[key].append(value[:count])
            if with_plane:
                outs["y"].append(labels[:count])
            bar.update(count)
    if own_bar:
        bar.close()
    cat = {k: np.concatenate(v) if v else None for k, v in outs.items()}
    # A ball holding only its centre (an isolated point: the cloud is sparser than the
    # patch radius) gives an all-zero patch and no normal: use the PCA normal of the
    # point's nearest neighbours there instead.
    isolated = ~(np.linalg.norm(cat["n"], axis=1) > 0.5)
    if isolated.any():
        if n < 3:
            raise InputError(f"the cloud has {n} points and {int(isolated.sum())} of them "
                             f"are isolated: a normal needs at least 3 points", path=name)
        cat["n"][isolated] = baselines.pca_normals(
            np.asarray(points), query[isolated], k=min(n, FALLBACK_NEIGHBOURS), source=name)
    return Prediction(cat["n"].astype(np.float32), cat["w"].astype(np.float32),
                      cat["s"].astype(np.int32), cat["l"], cat["y"])

