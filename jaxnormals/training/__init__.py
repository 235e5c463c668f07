"""Training: the train state and the jitted step, the loop with validation and
checkpoints, and clean stops.

    state = create_train_state(config, jax.random.key(0))
    step = make_train_step(config)                      # (state, batch) -> (state, metrics)
    summary = train_and_evaluate(config, "runs/my-run")  # the whole run, resumable

Modules, one job each:

- `step`: `TrainState`, the optimizer, the pure step and its jit with shardings over a
  1-D device mesh, host batches to the devices.
- `progress`: where a run stands. `Schedule` (epoch length, total steps, when validation
  follows) and `LoopState` (step, validations, best), the checkpoint meta; the epoch is
  derived from the step.
- `stopping`: SIGINT/SIGTERM to `Interrupted` at a step boundary, the "last"/"best"
  checkpoints and their cadence (`Checkpointer`), decisions agreed across processes.
- `loop`: `train_and_evaluate`: data, initialisation from earlier runs, the loop over
  global steps, validation, the metrics log.
"""

from jaxnormals import distributed
from jaxnormals.config import validate  # noqa: F401 - kept importable from here
from jaxnormals.training.loop import (
    TrainingDiverged,
    _init_from_runs,  # noqa: F401 - used by the tests
    make_samplers,
    resolve_data_dir,
    train_and_evaluate,
    train_batches,
    validation_rmse,
)
from jaxnormals.training.progress import LoopState, Schedule, Validation
from jaxnormals.training.step import (
    TrainState,
    batch_sharding,
    create_train_state,
    data_mesh,
    device_batch,
    make_optimizer,
    make_train_step,
    to_global,
    train_step_fn,
)
from jaxnormals.training.stopping import (
    Checkpointer,
    Interrupted,
    StopSignals,
    checkpoint_due,
)

# The name this module gave the cross-process agreement before it moved to `distributed`.
agree_across_processes = distributed.agree_max

__all__ = [
    "Checkpointer", "Interrupted", "LoopState", "Schedule", "StopSignals", "TrainState",
    "TrainingDiverged", "Validation", "agree_across_processes", "batch_sharding",
    "checkpoint_due", "create_train_state", "data_mesh", "device_batch",
    "make_optimizer", "make_samplers", "make_train_step", "resolve_data_dir", "to_global",
    "train_and_evaluate", "train_batches", "train_step_fn", "validation_rmse",
]
