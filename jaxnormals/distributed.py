"""Several processes on JAX's own distribution: start-up, shares of the work, gathers.

    distributed.initialize(coordinator="host0:1234", num_processes=2, process_id=0)
    lo, hi = distributed.process_rows(n, align=BLOCK)     # this process's share of n rows
    everything = distributed.gather_rows(mine)             # every share, in process order
    mesh = distributed.data_mesh()                         # every device of every process
    batch = distributed.to_global(my_rows, distributed.batch_sharding(mesh), B)

`initialize` calls `jax.distributed.initialize` (before any other JAX call); every later
exchange goes through JAX's multi-host utilities (`jax.experimental.multihost_utils`, i.e.
the collectives of the backend: Gloo on CPU, NCCL on GPU), never through sockets or files of
our own. With one process every function here is the identity and no collective runs.

Layer: foundations (imports JAX, NumPy and `errors` only), so that any layer may use it.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence

import jax
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxnormals.errors import ConfigError, InputError

__all__ = ["ENV_NUM_PROCESSES", "ENV_PROCESS_ID", "agree_max", "assign_files",
           "batch_sharding", "broadcast_float", "data_mesh", "gather_rows", "initialize",
           "is_main", "mesh_rows", "process_rows", "to_global"]

# Read by `initialize` when the arguments are not given (JAX itself reads
# JAX_COORDINATOR_ADDRESS, and detects SLURM, Open MPI, Kubernetes and TPU pods).
ENV_NUM_PROCESSES = "JAX_NUM_PROCESSES"
ENV_PROCESS_ID = "JAX_PROCESS_ID"


def _env_int(environ: Mapping[str, str], name: str) -> int | None:
    text = environ.get(name)
    if text is None or not text.strip():
        return None
    try:
        return int(text)
    except ValueError:
        raise InputError(f"environment variable {name}={text!r} is not an integer") from None


def initialize(coordinator: str | None = None, num_processes: int | None = None,
               process_id: int | None = None, *,
               environ: Mapping[str, str] | None = None) -> bool:
    """Joins this process to a multi-process JAX run (`jax.distributed.initialize`).

    Must run before any JAX computation (and before ``jax.devices()``). An argument left
    None comes from the environment: `ENV_NUM_PROCESSES`, `ENV_PROCESS_ID`, JAX's own
    ``JAX_COORDINATOR_ADDRESS``; what is still missing JAX detects on a cluster (SLURM,
    Open MPI, Kubernetes, TPU pods). On CPU the cross-process collectives are Gloo's
    (JAX's default ``jax_cpu_collectives_implementation``).

    Args:
      coordinator: ``host:port`` of process 0 (every process names the same one).
      num_processes: the number of processes (>= 1).
      process_id: this process's index in [0, num_processes).
      environ: the environment to read (default ``os.environ``).
    Returns:
      True when this call initialised the run; False when it was initialised already.
    Raises:
      InputError: bad numbers, or nothing to start from (no arguments, no cluster found).
    """
    if jax.distributed.is_initialized():
        return False
    env = os.environ if environ is None else environ
    if num_processes is None:
        num_processes = _env_int(env, ENV_NUM_PROCESSES)
    if process_id is None:
        process_id = _env_int(env, ENV_PROCESS_ID)
    if num_processes is not None and num_processes < 1:
        raise InputError(f"--num-processes must be >= 1, got {num_processes}")
    if process_id is not None and not (
            0 <= process_id < (num_processes if num_processes is not None else process_id + 1)):
        raise InputError(f"--process-id must be in [0, --num-processes), got {process_id} "
                         f"of {num_processes}")
    if coordinator is not None and (":" not in coordinator
                                    or not coordinator.rsplit(":", 1)[1].isdigit()):
        raise InputError(f"--coordinator must be host:port, got {coordinator!r}")
    try:
        jax.distributed.initialize(coordinator_address=coordinator,
                                   num_processes=num_processes, process_id=process_id)
    except ValueError as e:  # JAX: nothing given and no cluster detected
        raise InputError(f"cannot start the distributed run: {e}; give --coordinator "
                         f"HOST:PORT, --num-processes and --process-id (or run under "
                         f"SLURM / Open MPI)") from None
    return True


def is_main() -> bool:
    """Whether this is process 0 (the one that prints and writes gathered results)."""
    return jax.process_index() == 0


def process_rows(n: int, *, align: int = 1, index: int | None = None,
                 count: int | None = None) -> tuple[int, int]:
    """This process's contiguous share ``[start, stop)`` of ``n`` rows.

    The rows are cut into ``ceil(n / align)`` groups of `align` (the last may be short)
    and the groups shared out as evenly as possible in process order, so every ``start``
    is a multiple of `align` and the shares of processes 0, 1, ... tile ``[0, n)``.

    Args:
      n: the number of rows (>= 0).
      align: rows per indivisible group (>= 1), e.g. the prediction's random-number BLOCK.
      index, count: this process's index and the process count (default: JAX's).
    Returns:
      (start, stop) with 0 <= start <= stop <= n.
    """
    index = jax.process_index() if index is None else int(index)
    count = jax.process_count() if count is None else int(count)
    if n < 0 or align < 1 or not 0 <= index < count:
        raise InputError(f"process_rows: need n >= 0, align >= 1, 0 <= index < count; got "
                         f"n={n}, align={align}, index={index}, count={count}")
    groups = -(-n // align)
    first, last = groups * index // count, groups * (index + 1) // count
    return min(n, first * align), min(n, last * align)


def gather_rows(local: np.ndarray) -> np.ndarray:
    """Every process's `local` rows, concatenated in process order, on every process.

    Bit-exact for any dtype (the rows travel as bytes, so float64 stays float64 without
    JAX's x64 mode). Every process must call it, with arrays of equal ``shape[1:]`` and
    dtype; their row counts may differ (shorter ones are padded for the all-gather).

    Args:
      local: (m_p, ...) this process's rows.
    Returns:
      (sum of m_p, ...) of local's dtype.
    """
    local = np.ascontiguousarray(local)
    if jax.process_count() == 1:
        return local
    counts = np.asarray(multihost_utils.process_allgather(np.array([local.shape[0]], np.int32)))
    counts = counts.reshape(-1).astype(np.int64)
    width = int(np.prod(local.shape[1:], dtype=np.int64)) * local.dtype.itemsize
    most = int(counts.max())
    if most == 0 or width == 0:
        return np.zeros((int(counts.sum()), *local.shape[1:]), local.dtype)
    raw = np.zeros((most, width), np.uint8)
    # explicit width: reshape(0, -1) of an empty share would raise
    raw[:local.shape[0]] = local.reshape(local.shape[0], width // local.dtype.itemsize
                                         ).view(np.uint8)
    every = np.asarray(multihost_utils.process_allgather(raw))  # (P, most, width)
    joined = np.concatenate([every[p, :c] for p, c in enumerate(counts)])
    return np.ascontiguousarray(joined).view(local.dtype).reshape(-1, *local.shape[1:])


def assign_files(sizes: Sequence[int], count: int | None = None) -> list[int]:
    """The process that handles each file: largest first, each to the least-loaded one.

    Deterministic from the sizes alone (ties go to the earlier file and the lower
    process), so every process computes the same assignment.

    Args:
      sizes: each file's size (bytes, or any measure of work).
      count: the number of processes (default: JAX's).
    Returns:
      one process index per file.
    """
    count = jax.process_count() if count is None else int(count)
    load = [0] * count
    owner = [0] * len(sizes)
    for i in sorted(range(len(sizes)), key=lambda i: (-int(sizes[i]), i)):
        p = min(range(count), key=lambda p: (load[p], p))
        owner[i] = p
        load[p] += max(int(sizes[i]), 1)
    return owner


def agree_max(values: Sequence[float]) -> np.ndarray:
    """The element-wise maximum of `values` over every process (one small all-gather);
    `values` themselves when there is one process. Lets every process of a run take the
    same decision (stop, save) at the same step.

    Args:
      values: (V,) numbers, exactly representable in float32 (flags, signal numbers).
    Returns:
      (V,) float32.
    """
    values = np.asarray(values, np.float32)
    if jax.process_count() == 1:
        return values
    return np.asarray(multihost_utils.process_allgather(values)).max(axis=0)


def broadcast_float(value: float) -> float:
    """Process 0's `value` on every process (bit-exact; itself with one process): a
    decision taken on it, such as saving the best checkpoint, is then the same everywhere
    even if the processes' own computations differ in the last bit."""
    if jax.process_count() == 1:
        return value
    bits = np.array([value], np.float64).view(np.int32)  # float64 travels as two int32
    return float(np.asarray(multihost_utils.broadcast_one_to_all(bits), np.int32)
                 .view(np.float64)[0])


# --- the training mesh ------------------------------------------------------------------


def data_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A 1-D mesh with axis "data" over the given devices (default: every device of every
    process, in JAX's order, which keeps each process's devices together)."""
    devices = list(jax.devices() if devices is None else devices)
    return Mesh(np.array(devices), ("data",))


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Leading (batch) axis split over the mesh's "data" axis."""
    return NamedSharding(mesh, PartitionSpec("data"))


def mesh_rows(sharding: NamedSharding, batch_size: int) -> tuple[int, int]:
    """The rows ``[start, stop)`` of a global batch that this process's devices hold.

    Raises:
      ConfigError: they are not one contiguous range (a mesh whose devices of one
        process are not consecutive).
    """
    if jax.process_count() == 1:
        return 0, batch_size
    spans = {idx[0].indices(batch_size)[:2] for idx in
             sharding.addressable_devices_indices_map((batch_size,)).values()}
    start, stop = min(a for a, _ in spans), max(b for _, b in spans)
    if sum(b - a for a, b in spans) != stop - start:
        raise ConfigError("this process's devices do not hold consecutive rows of the batch; "
                          "build the mesh with each process's devices together")
    return start, stop


def to_global(batch, sharding: NamedSharding, batch_size: int):
    """Moves this process's rows of a host batch (a pytree of (m, ...) arrays) to the
    devices, as global (batch_size, ...) arrays split on the batch axis
    (`jax.make_array_from_process_local_data`).

    Args:
      batch: the rows `mesh_rows` names (every row with one process).
      sharding: the batch's sharding over the global mesh.
      batch_size: the global batch size B.
    """
    if jax.process_count() == 1:
        return jax.device_put(batch, sharding)
    return jax.tree.map(lambda x: jax.make_array_from_process_local_data(
        sharding, x, (batch_size, *x.shape[1:])), batch)
