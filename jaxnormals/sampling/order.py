"""The training order: the shuffled (shape, centre) pairs of an epoch and its batches,
reproducible from (seed, epoch) alone and resumable at any batch."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator, Sequence

import numpy as np

from jaxnormals.errors import InputError
from jaxnormals.sampling.patches import PatchBatch, PatchSampler


def _epoch_seed(seed: int, epoch: int, *key: int) -> np.random.SeedSequence:
    if seed < 0 or epoch < 0:
        raise InputError(f"seed and epoch must be >= 0, got seed={seed}, epoch={epoch}")
    return np.random.SeedSequence(int(seed), spawn_key=(int(epoch), *key))


def epoch_center_indices(cloud_sizes: Sequence[int], *, patches_per_shape: int, seed: int,
                         epoch: int) -> tuple[np.ndarray, np.ndarray]:
    """The shuffled (shape, centre) pairs of one training epoch.

    Draws ``patches_per_shape`` random centres per shape (without replacement, or with
    replacement when the cloud has fewer points), then shuffles all pairs together so
    shapes mix in every batch. A pure function of its arguments.

    Args:
      cloud_sizes: N of each shape.
      patches_per_shape: centres per shape per epoch (PCPNet: 1000).
      seed: non-negative run seed.
      epoch: non-negative epoch number.
    Returns:
      shape_ids (T,) int64 and center_indices (T,) int64, T = shapes * patches_per_shape.
    """
    if patches_per_shape < 1:
        raise InputError(f"patches_per_shape must be >= 1, got {patches_per_shape}")
    rng = np.random.default_rng(_epoch_seed(seed, epoch, 0))
    shape_ids, centres = [], []
    for sid, n in enumerate(cloud_sizes):
        centres.append(rng.choice(int(n), size=patches_per_shape,
                                  replace=int(n) < patches_per_shape))
        shape_ids.append(np.full(patches_per_shape, sid, dtype=np.int64))
    if not centres:
        raise InputError("no shapes to sample")
    shape_ids_a = np.concatenate(shape_ids)
    centres_a = np.concatenate(centres).astype(np.int64)
    perm = rng.permutation(shape_ids_a.size)
    return shape_ids_a[perm], centres_a[perm]


def _rows_of(batch: PatchBatch, rows: slice) -> PatchBatch:
    """The given rows of every field of a host batch (None fields stay None)."""
    return PatchBatch(**{f.name: None if getattr(batch, f.name) is None
                         else getattr(batch, f.name)[rows] for f in dataclasses.fields(batch)})


def _concat_batch(parts: list[tuple[np.ndarray, PatchBatch]], size: int) -> PatchBatch:
    """Scatters per-shape sub-batches (positions, batch) back into one batch of ``size``."""
    fields = {}
    for f in dataclasses.fields(PatchBatch):
        first = getattr(parts[0][1], f.name)
        if first is None:
            fields[f.name] = None
            continue
        arr = np.empty((size, *first.shape[1:]), dtype=first.dtype)
        for pos, part in parts:
            arr[pos] = getattr(part, f.name)
        fields[f.name] = arr
    return PatchBatch(**fields)


class TrainBatches:
    """The batches of one training epoch over several clouds, reproducible.

    The order comes from :func:`epoch_center_indices` (seeded by ``(seed, epoch)``);
    batch b's random patch subsets come from a generator seeded by ``(seed, epoch, b)``,
    so ``start_batch=j`` yields exactly the batches j, j+1, ... of a run from 0 without
    sampling the skipped ones. The last partial batch is dropped.

    Several processes: with ``shards=G`` each batch is cut into G equal row shards, shard
    j drawn from its own generator ``(seed, epoch, b, j)``, and ``rows=(start, stop)``
    yields those rows only, sampling only the shards they touch: G processes taking one
    shard each together feed exactly the batches one process makes with ``shards=G``.

    Args:
      samplers: one :class:`PatchSampler` per shape, all with the same scales count and
        K, and all with or all without normals.
      patches_per_shape: centres per shape per epoch.
      batch_size: B.
      seed: non-negative run seed.
      epoch: non-negative epoch number.
      start_batch: the first batch to yield (resuming mid-epoch).
      shards: G >= 1, a divisor of B: generators per batch (1: one, as before shards).
      rows: (start, stop), the rows of each batch to yield (default: all B).
    Yields:
      :class:`PatchBatch` of exactly ``stop - start`` (default B) patches; ``shape_ids``
      index ``samplers``.
    """

    def __init__(self, samplers: Sequence[PatchSampler], *, patches_per_shape: int,
                 batch_size: int, seed: int, epoch: int, start_batch: int = 0,
                 shards: int = 1, rows: tuple[int, int] | None = None):
        self.samplers = list(samplers)
        if not self.samplers:
            raise InputError("TrainBatches needs at least one sampler")
        if batch_size < 1:
            raise InputError(f"batch_size must be >= 1, got {batch_size}")
        layouts = {(len(s.scales), s.num_points, s.has_normals) for s in self.samplers}
        if len(layouts) != 1:
            raise InputError("samplers disagree on (number of scales, num_points, "
                             f"has normals): {sorted(layouts)}")
        self.batch_size = int(batch_size)
        self.seed, self.epoch = int(seed), int(epoch)
        self.shape_ids, self.center_indices = epoch_center_indices(
            [s.num_cloud_points for s in self.samplers],
            patches_per_shape=patches_per_shape, seed=seed, epoch=epoch)
        if not 0 <= start_batch <= self.num_batches:
            raise InputError(f"start_batch {start_batch} outside [0, {self.num_batches}]")
        self.start_batch = int(start_batch)
        if shards < 1 or batch_size % shards:
            raise InputError(f"shards must be a divisor of batch_size {batch_size}, got "
                             f"{shards}")
        self.shards = int(shards)
        rows = (0, self.batch_size) if rows is None else (int(rows[0]), int(rows[1]))
        if not 0 <= rows[0] < rows[1] <= self.batch_size:
            raise InputError(f"rows {rows} outside [0, {self.batch_size}] or empty")
        self.rows = rows

    @property
    def num_batches(self) -> int:
        """Full batches in the epoch (the partial tail is dropped)."""
        return self.shape_ids.size // self.batch_size

    def __len__(self) -> int:
        """Batches this iterator yields (from ``start_batch`` on)."""
        return self.num_batches - self.start_batch

    def batch(self, b: int) -> PatchBatch:
        """Batch number b of the epoch (0-based), built on its own.

        Groups the batch's entries per shape, samples each group with its shape's
        sampler, and restores the shuffled order.
        """
        if not 0 <= b < self.num_batches:
            raise InputError(f"batch {b} outside [0, {self.num_batches})")
        width = self.batch_size // self.shards
        start, stop = self.rows
        first, last = start // width, -(-stop // width)
        parts = []
        for j in range(first, last):
            key = (1, b) if self.shards == 1 else (2, b, j)
            offset = b * self.batch_size + j * width
            sids = self.shape_ids[offset:offset + width]
            cids = self.center_indices[offset:offset + width]
            rng = np.random.default_rng(_epoch_seed(self.seed, self.epoch, *key))
            for sid in np.unique(sids):
                pos = np.flatnonzero(sids == sid)
                part = self.samplers[sid].sample(cids[pos], rng)
                parts.append((pos + (j - first) * width,
                              part.replace(shape_ids=np.full(pos.size, sid, np.int32))))
        batch = _concat_batch(parts, (last - first) * width)
        cut = slice(start - first * width, stop - first * width)
        if (cut.start, cut.stop) == (0, (last - first) * width):
            return batch
        return _rows_of(batch, cut)

    def __iter__(self) -> Iterator[PatchBatch]:
        for b in range(self.start_batch, self.num_batches):
            yield self.batch(b)
