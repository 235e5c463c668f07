"""The inference layer: a model and everything done with it.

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

Reproducibility: the query is cut into blocks of ``BLOCK`` consecutive positions and block
``b`` draws its random patch subsets from ``np.random.default_rng([seed, b])``, so the result
depends only on ``seed`` and the query order, not on ``batch_size`` nor on where a query is
split (see `block_batches`); knn patches depend on (seed, the point) alone.

Memory: the cloud and its cKDTree (O(N)), the (M, ...) outputs, and O(batch_size * S * K)
of patches in flight; nothing of size N * K is ever allocated.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
from collections.abc import Iterator, Sequence
from importlib import resources
from pathlib import Path
from typing import Any

import jax
import numpy as np
from flax import struct
from tqdm.auto import tqdm

from jaxnormals import baselines, checkpoints, nets
from jaxnormals.checks import check_cloud, check_indices, check_int
from jaxnormals.config import Config, same_parameters, validate
from jaxnormals.errors import CheckpointError, InputError
from jaxnormals.sampling import PatchSampler, prefetch

# Query positions per random-number block: block b of a query (positions 128 b ... 128 b
# + 127) draws its patch subsets from ``np.random.default_rng([seed, b])``.
BLOCK = 128
# Patches per network call (sampled together by the background thread) ...
DEFAULT_BATCH_SIZE = 64
# ... and per chunk inside the call (nets.apply's chunk_size) for wide networks only: their
# (batch, K, width) activations overflow the cache, narrow ones fit it and run slower in
# chunks (the figures: bench/README.md, "Figures behind constants").
INFERENCE_CHUNK = 8
CHUNK_FROM_WIDTH = 512
# Neighbours of the PCA normal used at isolated points (see `predict`).
FALLBACK_NEIGHBOURS = 10
# A patch should hold at least this many distinct points: fewer and the network sees
# a handful of resampled points (`neighbourhood_summary` warns).
MIN_PATCH_POINTS = 32


# --- the model -----------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Model:
    """A model ready to use: its resolved config and its variables pytree."""

    config: Config
    variables: dict[str, Any]
    name: str = "model"

    @property
    def scales(self) -> tuple[float, ...]:
        return self.config.model.scales

    def sampler(self, points: np.ndarray, normals: np.ndarray | None = None, *,
                radius: float | None = None, neighbours: int | None = None,
                name: str | os.PathLike | None = None) -> PatchSampler:
        """This model's `PatchSampler` of a cloud: its scales, K, LPFC thresholds and
        neighbourhood rule, or the rule that `radius` or `neighbours` give the first scale
        (see `PatchSampler.for_model`)."""
        return PatchSampler.for_model(self.config, points, normals, radius=radius,
                                      neighbours=neighbours, name=name)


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
    return dataclasses.replace(load_model(path), name="default")


def resolve_model(model: Model | str | os.PathLike | None) -> Model:
    """A `Model` from a Model, a run-folder path, or None (the shipped weights)."""
    if model is None:
        return load_default_model()
    if isinstance(model, Model):
        return model
    if isinstance(model, str | os.PathLike):
        return load_model(model)
    raise TypeError(f"model must be a Model, a run-folder path or None, got {type(model)}")


# --- prediction ----------------------------------------------------------------------------


@struct.dataclass
class Prediction:
    """Per-query-point outputs of `predict` (a pytree: the jitted network returns one).

    Attributes:
      normals: (M, 3) float32 unit normals (unoriented).
      scale_weights: (M, S) float32 softmax gate weights (ones for one scale).
      selected_scale: (M,) int32 index of the scale whose normal was taken.
      point_logits: (M, S, K) float32 main-plane logits, when ground truth was given.
      plane_labels: (M, S, K) float32 LPFC labels, when ground truth was given.
      patches: (M, S, K, 3) float32 the patches the network saw, when asked for.
    """

    normals: Any
    scale_weights: Any
    selected_scale: Any
    point_logits: Any = None
    plane_labels: Any = None
    patches: Any = None


def inference_chunk(model_config) -> int | None:
    """The chunk_size `predict` uses for a model: INFERENCE_CHUNK for wide ones."""
    widest = max(model_config.stn_point_widths[-1], model_config.point_widths_2[-1])
    return INFERENCE_CHUNK if widest >= CHUNK_FROM_WIDTH else None


@functools.lru_cache(maxsize=16)
def _forward(model_config, with_logits: bool):
    """One compiled network per (model config, logits wanted): patches -> Prediction."""
    chunk = inference_chunk(model_config)

    def run(variables, patches) -> Prediction:
        normals, extras = nets.apply(variables, patches, config=model_config, chunk_size=chunk)
        return Prediction(normals=normals, scale_weights=extras["scale_weights"],
                          selected_scale=extras["selected_scale"],
                          point_logits=extras["point_logits"] if with_logits else None)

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


def predict(model: Model, points: np.ndarray, query_indices: np.ndarray | None = None, *,
            normals: np.ndarray | None = None, batch_size: int = DEFAULT_BATCH_SIZE,
            seed: int = 0, keep_patches: bool = False, progress: bool | tqdm = False,
            name: str | None = None, block_start: int = 0,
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
      normals: (N, 3) ground-truth normals; when given, main-plane logits and LPFC labels
        are returned too.
      batch_size: patches per network call (>= 1).
      seed: seed of the random patch subsets (>= 0).
      keep_patches: also return the (M, S, K, 3) patches (for pictures: M small).
      progress: show a progress bar with points/s; or a tqdm bar to advance (left open,
        so that one bar spans several calls).
      name: the cloud's name, for messages.
      block_start: the block number of the query's first position (>= 0): a query split
        at multiples of BLOCK, each part predicted with its first block, gives the result
        of the whole query.
      sampler: ``model.sampler(points, normals)`` made earlier, to reuse its trees across
        calls; built when None.
    Returns:
      a `Prediction` of NumPy arrays.
    Raises:
      InputError: bad points, indices or arguments; a sampler that does not fit.
    """
    batch_size = check_int(batch_size, "batch_size", 1, name=name)
    seed = check_int(seed, "seed", 0, name=name)
    block_start = check_int(block_start, "block_start", 0, name=name)
    mc = model.config.model
    with_plane = normals is not None
    if sampler is None:
        sampler = model.sampler(points, normals, name=name)
    elif (not np.allclose(sampler.scales, mc.scales, rtol=1e-9, atol=0)
          or sampler.num_points != mc.num_points or sampler.num_cloud_points != len(points)
          or (with_plane and not sampler.has_normals)):
        raise InputError("the sampler given does not fit this model and cloud (scales, K, "
                         "point count or normals differ)", path=name)
    n = sampler.num_cloud_points
    query = np.arange(n) if query_indices is None else check_indices(
        query_indices, n, what="query_indices", allow_empty=False, name=name)
    forward = _forward(mc, with_plane)
    variables = jax.device_put(model.variables)
    batches = block_batches(sampler, query, batch_size=batch_size, seed=seed,
                            block_start=block_start, with_labels=with_plane)
    parts: list[Prediction] = []
    own_bar = not isinstance(progress, tqdm)
    bar = tqdm(total=query.size, unit="pt", disable=not progress, desc=name or "predict",
               leave=False) if own_bar else progress
    with prefetch(batches, size=2) as stream:
        for count, patches, labels in stream:
            part = jax.device_get(forward(variables, patches)).replace(
                plane_labels=labels, patches=patches if keep_patches else None)
            parts.append(jax.tree.map(lambda a, count=count: a[:count], part))
            bar.update(count)
    if own_bar:
        bar.close()
    pred = jax.tree.map(lambda *a: np.concatenate(a), *parts)
    # A ball holding only its centre (an isolated point: the cloud is sparser than the
    # patch radius) gives an all-zero patch and no normal: use the PCA normal of the
    # point's nearest neighbours there instead.
    isolated = ~(np.linalg.norm(pred.normals, axis=1) > 0.5)
    if isolated.any():
        if n < 3:
            raise InputError(f"the cloud has {n} points and {int(isolated.sum())} of them "
                             f"are isolated: a normal needs at least 3 points", path=name)
        pred.normals[isolated] = baselines.pca_normals(
            np.asarray(points), query[isolated], k=min(n, FALLBACK_NEIGHBOURS), source=name)
    return pred.replace(normals=pred.normals.astype(np.float32),
                        scale_weights=pred.scale_weights.astype(np.float32),
                        selected_scale=pred.selected_scale.astype(np.int32))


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
    BLOCK), each chunk by `predict` with its first block number and one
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
      InputError: bad points (see `checks.check_cloud` with ``plane=True``), indices or
        arguments.
    """
    check_cloud(points, name=name, plane=True)
    check_int(batch_size, "batch_size", 1, name=name)
    check_int(seed, "seed", 0, name=name)
    if radius is not None and not (isinstance(radius, int | float) and 0 < radius < math.inf):
        raise InputError(f"radius must be a finite number > 0, got {radius}", path=name)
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
        out[part] = predict(
            model, points, query[part], batch_size=batch_size, seed=seed,
            progress=bar, name=label, block_start=start // BLOCK, sampler=sampler).normals
    bar.close()
    return out
