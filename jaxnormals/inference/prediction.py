"""The batched network loop, `run_network`: a model, a cloud and query points in, a
`Prediction` out (the network at every query point; `stages.cloud_normals` is the
whole-cloud prediction around it).

Reproducibility: the query is cut into blocks of ``BLOCK`` consecutive positions and block
``b`` draws its random patch subsets from ``np.random.default_rng([seed, b])``, so the result
depends only on ``seed`` and the query order, not on ``batch_size`` nor on where a query is
split (see `block_batches`); knn patches depend on (seed, the point) alone, so they are cut
in the cKDTree's spatial order (`tree_order`, faster) and the rows put back.

Devices: each network call is split over `jax.local_devices()` (a 1-D mesh, the batch on
its "data" axis, the weights replicated), so one process uses every local GPU or CPU device.
`batch_size` is per device: every device runs the same program on batches of the same shape
whatever their number, and each patch's normal is computed alone, so a query gives the same
bits on one device as on several, in one process or across processes. (Splitting one batch
over more devices would not: XLA's CPU kernels may block a sum differently for a shorter
matrix, a rounding-level change that depends on the CPU.)

Memory: the cloud and its cKDTree (O(N)), the (M, ...) outputs, and O(batch_size * S * K)
of patches in flight; nothing of size N * K is ever allocated.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Iterator, Sequence
from typing import Any

import jax
import numpy as np
from flax import struct
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from tqdm.auto import tqdm

from jaxnormals import baselines, nets
from jaxnormals.checks import check_indices, check_int
from jaxnormals.config import (
    INFERENCE_DTYPES,
    InferenceConfig,
    check_inference_fits,
    validate_inference,
)
from jaxnormals.errors import ConfigError, InputError
from jaxnormals.inference.models import Model
from jaxnormals.options import DEFAULT_BATCH_SIZE
from jaxnormals.sampling import PatchSampler, prefetch, tree_order

# Query positions per random-number block: block b of a query (positions 128 b ... 128 b
# + 127) draws its patch subsets from ``np.random.default_rng([seed, b])``.
BLOCK = 128
# Patches per chunk inside a network call (nets.apply's chunk_size) for wide networks only: their
# (batch, K, width) activations overflow the cache, narrow ones fit it and run slower in
# chunks (the figures: bench/README.md, "Figures behind constants").
INFERENCE_CHUNK = 8
CHUNK_FROM_WIDTH = 512
# Neighbours of the PCA normal used at isolated points (see `run_network`).
FALLBACK_NEIGHBOURS = 10
# /proc/cpuinfo flags of CPUs whose bf16 matmuls XLA runs fast (AMX tiles, AVX512-BF16).
FAST_BF16_CPU_FLAGS = ("amx_bf16", "avx512_bf16")


@struct.dataclass
class Prediction:
    """Per-query-point outputs of `run_network` (a pytree: the jitted network returns one).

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


def fast_bf16(platform: str | None = None, cpu_flags: str | None = None) -> bool:
    """Whether bf16 matmuls are fast here: any GPU or TPU, or a CPU with a flag of
    FAST_BF16_CPU_FLAGS (read from /proc/cpuinfo unless `cpu_flags` is given; False where
    it cannot be read)."""
    platform = jax.default_backend() if platform is None else platform
    if platform != "cpu":
        return True
    flags = set((_cpu_flags() if cpu_flags is None else cpu_flags).split())
    return any(flag in flags for flag in FAST_BF16_CPU_FLAGS)


@functools.cache
def _cpu_flags() -> str:
    """The first 'flags' line of /proc/cpuinfo ('' where it cannot be read), read once."""
    try:
        with open("/proc/cpuinfo") as f:
            return next((line for line in f if line.startswith("flags")), "")
    except OSError:
        return ""


def compute_dtype(model: Model, dtype: str | None = None) -> str:
    """The network's compute dtype for prediction: `dtype` or the model's
    ``inference.dtype`` ("model": its ``model.dtype``; "auto": bfloat16 when `fast_bf16`,
    else float32; bench/README.md has the measurements behind it)."""
    requested = model.config.inference.dtype if dtype is None else dtype
    if requested not in INFERENCE_DTYPES:
        raise InputError(f"dtype must be one of {INFERENCE_DTYPES}, got {requested!r}")
    if requested == "model":
        return model.config.model.dtype
    if requested == "auto":
        return "bfloat16" if fast_bf16() else "float32"
    return requested


def inference_chunk(model_config) -> int | None:
    """The chunk_size `run_network` uses for a model: INFERENCE_CHUNK for wide ones."""
    widest = max(model_config.stn_point_widths[-1], model_config.point_widths_2[-1])
    return INFERENCE_CHUNK if widest >= CHUNK_FROM_WIDTH else None


@dataclasses.dataclass(frozen=True)
class FrameKey:
    """The frame settings a compiled network depends on, in canonical form (hashable:
    part of `_forward`'s cache key). One frame: every other field at its default."""

    flips: int = 1
    scales: tuple[int, ...] = ()
    min_weight: float = 0.0
    neighbours: tuple[int, ...] = ()

    @classmethod
    def of(cls, settings: InferenceConfig) -> FrameKey:
        """The key of ``settings.frame_flips``, ``frame_scales``, ``frame_min_weight`` and
        ``frame_neighbours`` (scales and counts sorted, duplicates dropped)."""
        if settings.frame_flips != 4:
            return cls(flips=int(settings.frame_flips))
        return cls(flips=4, scales=tuple(sorted({int(s) for s in settings.frame_scales})),
                   min_weight=float(settings.frame_min_weight),
                   neighbours=tuple(sorted({int(c) for c in settings.frame_neighbours})))


@functools.lru_cache(maxsize=16)
def _forward(model_config, with_logits: bool, distinct_points: tuple[int, ...],
             frames: FrameKey = FrameKey()):
    """One compiled network per (model config, logits wanted, the patches' distinct point
    counts, `PatchSampler.distinct_points`, the frame settings): patches -> Prediction."""
    chunk = inference_chunk(model_config)
    if frames.flips == 4:
        network = functools.partial(nets.apply_over_frames, frame_scales=frames.scales or None,
                                    min_weight=frames.min_weight, with_logits=with_logits,
                                    neighbour_counts=frames.neighbours)
    else:
        network = nets.apply

    def run(variables, patches) -> Prediction:
        normals, extras = network(variables, patches, config=model_config, chunk_size=chunk,
                                  distinct_points=distinct_points)
        return Prediction(normals=normals, scale_weights=extras["scale_weights"],
                          selected_scale=extras["selected_scale"],
                          point_logits=extras["point_logits"] if with_logits else None)

    return jax.jit(run)


def _placement(devices) -> tuple[NamedSharding | None, NamedSharding | None]:
    """(batch, replicated) shardings over `devices`, or (None, None) for one device."""
    devices = list(devices)
    if len(devices) == 1:
        return None, None
    mesh = Mesh(np.array(devices), ("data",))
    return NamedSharding(mesh, PartitionSpec("data")), NamedSharding(mesh, PartitionSpec())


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
        rng = np.random.default_rng(seed if sampler.neighbourhood == "knn"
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


def run_network(model: Model, points: np.ndarray, query_indices: np.ndarray | None = None, *,
                normals: np.ndarray | None = None, batch_size: int = DEFAULT_BATCH_SIZE,
                seed: int = 0, keep_patches: bool = False, progress: bool | tqdm = False,
                name: str | None = None, block_start: int = 0,
                sampler: PatchSampler | None = None,
                devices: Sequence[jax.Device] | None = None,
                settings: InferenceConfig | None = None) -> Prediction:
    """Predicts normals at `query_indices` of a cloud (all points when None).

    The one network loop of the package: patches are cut block by block (see
    `block_batches`: results depend on `seed` and the query order only, not on
    `batch_size`) by a background sampler thread while the network runs; the last batch
    is padded so the network compiles once.

    Args:
      model: a loaded or random `Model`.
      points: (N, 3) float coordinates (any units: radii are relative to the bbox).
      query_indices: (M,) int indices of the points to estimate, or None for all.
      normals: (N, 3) ground-truth normals; when given, main-plane logits and LPFC labels
        are returned too.
      batch_size: patches per device per network call (>= 1).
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
      devices: the devices each call is split over (default ``jax.local_devices()``), each
        taking `batch_size` patches.
      settings: the inference settings, of which the network reads ``dtype`` (its compute
        dtype, see `compute_dtype`) and the ``frame_*`` fields (``frame_flips`` 4: the
        mean over each patch's four right-handed PCA frames, `nets.apply_over_frames`, of
        the scales ``frame_scales`` names, where the solver frame's gate gives them more
        than ``frame_min_weight``, at each of ``frame_neighbours``); None: the model's
        ``config.inference``. Build one with ``dataclasses.replace`` of that, or
        `PredictOptions.inference` (the prediction stages pass theirs).
    Returns:
      a `Prediction` of NumPy arrays.
    Raises:
      InputError: bad points, indices or arguments; a sampler that does not fit.
    """
    batch_size = check_int(batch_size, "batch_size", 1, name=name)
    seed = check_int(seed, "seed", 0, name=name)
    block_start = check_int(block_start, "block_start", 0, name=name)
    settings = model.config.inference if settings is None else settings
    mc = dataclasses.replace(model.config.model, dtype=compute_dtype(model, settings.dtype))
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
    try:
        validate_inference(settings)
        check_inference_fits(settings, mc)
    except ConfigError as exc:
        raise InputError(str(exc), path=name) from None
    forward = _forward(mc, with_plane, sampler.distinct_points, FrameKey.of(settings))
    rows, replicated = _placement(jax.local_devices() if devices is None else devices)
    if rows is not None:
        batch_size *= rows.mesh.size
    variables = jax.device_put(model.variables, replicated)
    # A knn patch depends on (seed, its centre) alone: cut the patches in the tree's
    # spatial order (faster neighbour queries and gathers, `tree_order`), then put the rows
    # back in query order.
    order = tree_order(sampler.tree, query, rank=sampler.leaf_rank) \
        if sampler.neighbourhood == "knn" else None
    batches = block_batches(sampler, query if order is None else query[order],
                            batch_size=batch_size, seed=seed, block_start=block_start,
                            with_labels=with_plane)
    parts: list[Prediction] = []
    own_bar = not isinstance(progress, tqdm)
    bar = tqdm(total=query.size, unit="pt", disable=not progress, desc=name or "predict",
               leave=False) if own_bar else progress
    with prefetch(batches, size=2) as stream:
        for count, patches, labels in stream:
            on_devices = patches if rows is None else jax.device_put(patches, rows)
            part = jax.device_get(forward(variables, on_devices)).replace(
                plane_labels=labels, patches=patches if keep_patches else None)
            parts.append(jax.tree.map(lambda a, count=count: a[:count], part))
            bar.update(count)
    if own_bar:
        bar.close()
    pred = jax.tree.map(lambda *a: np.concatenate(a), *parts)
    if order is not None:
        inverse = np.empty_like(order)
        inverse[order] = np.arange(order.size)
        pred = jax.tree.map(lambda a: a[inverse], pred)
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
