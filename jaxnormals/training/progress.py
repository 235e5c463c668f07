"""Where a run stands: its length (`Schedule`) and the loop state saved with every
checkpoint (`LoopState`: the step, the validations, the best one).

The epoch is derived from the step, as in flax's examples/imagenet loop: after `step`
optimizer steps, ``step // steps_per_epoch`` epochs are complete and the next batch is
number ``step % steps_per_epoch`` of the epoch in progress. Every step consumes one batch
(a non-finite step too), so the step alone says where the data order resumes.

A checkpoint's JSON meta keeps the format of earlier versions, which it is read back from:

    {"epoch": E, "next_batch": B, "best_val_rmse": R | null,
     "val_history": [{"epochs_completed": E, "step": S, "val_rmse": R}, ...], "step": S}

with ``S = E * steps_per_epoch + B``. ``B = steps_per_epoch`` marks a checkpoint saved
after an epoch's last step but before its validation (a stop at that step boundary); the
resumed run validates first.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from jaxnormals.config import Config
from jaxnormals.errors import ConfigError


@dataclasses.dataclass(frozen=True)
class Schedule:
    """The length of a run, fixed by the config and the training list.

    Attributes:
      steps_per_epoch: full batches per epoch (shapes x data.patches_per_shape // batch).
      total_steps: the steps of the run: train.epochs epochs, or train.max_steps if fewer.
      validate_every_epochs: train.checkpoint_every_epochs; validation and the "last" and
        "best" checkpoints follow every such epoch, and the end of the run.
    """

    steps_per_epoch: int
    total_steps: int
    validate_every_epochs: int = 1

    @classmethod
    def of(cls, config: Config, *, num_shapes: int) -> Schedule:
        """The schedule of `config` over `num_shapes` training shapes.

        Raises:
          ConfigError: the batch is larger than an epoch.
        """
        t, d = config.train, config.data
        steps_per_epoch = num_shapes * d.patches_per_shape // t.batch_size
        if steps_per_epoch == 0:
            raise ConfigError(f"batch_size {t.batch_size} is larger than an epoch "
                              f"({num_shapes} shapes x {d.patches_per_shape} patches)")
        total_steps = steps_per_epoch * t.epochs
        if t.max_steps:
            total_steps = min(total_steps, t.max_steps)
        return cls(steps_per_epoch, total_steps, t.checkpoint_every_epochs)

    def epochs_completed(self, step: int) -> int:
        """Whole epochs done after `step` steps."""
        return step // self.steps_per_epoch

    def epoch_of_step(self, step: int) -> int:
        """The 0-based epoch the `step`-th step (1-based) belongs to, as the log records it."""
        return (step - 1) // self.steps_per_epoch

    def finished(self, step: int) -> bool:
        return step >= self.total_steps

    def validation_due(self, step: int) -> bool:
        """Whether validation and the "last"/"best" checkpoints follow the `step`-th step:
        at the end of the run and at the end of every validate_every_epochs-th epoch."""
        if self.finished(step):
            return True
        return (step > 0 and step % self.steps_per_epoch == 0
                and self.epochs_completed(step) % self.validate_every_epochs == 0)


@dataclasses.dataclass(frozen=True)
class Validation:
    """One validation of the run: the mean angle RMSE (degrees) after `step` steps."""

    epochs_completed: int
    step: int
    val_rmse: float

    def to_json(self) -> dict[str, Any]:
        return {"epochs_completed": self.epochs_completed, "step": self.step,
                "val_rmse": self.val_rmse}


@dataclasses.dataclass(frozen=True)
class LoopState:
    """The training loop's state beside the train state (saved as the checkpoint's meta).

    Attributes:
      step: optimizer steps done (= batches consumed).
      validations: every validation so far, oldest first.
      best_val_rmse: the lowest validation RMSE so far (degrees), None before the first.
      validation_pending: the step ended an epoch whose validation and checkpoints are
        still to be done (a stop at that step boundary saves before validating).
    """

    step: int = 0
    validations: tuple[Validation, ...] = ()
    best_val_rmse: float | None = None
    validation_pending: bool = False

    def after_step(self, step: int, schedule: Schedule) -> LoopState:
        """The state after the `step`-th step; validation pending when one follows it."""
        return dataclasses.replace(self, step=step,
                                   validation_pending=schedule.validation_due(step))

    def improves(self, val_rmse: float) -> bool:
        """Whether a validation RMSE of `val_rmse` would be the best so far (strictly lower)."""
        return self.best_val_rmse is None or val_rmse < self.best_val_rmse

    def validated(self, val_rmse: float | None, schedule: Schedule) -> LoopState:
        """The state once the pending validation is done; `val_rmse` None when the run has
        no validation list (nothing is recorded)."""
        if val_rmse is None:
            return dataclasses.replace(self, validation_pending=False)
        record = Validation(schedule.epochs_completed(self.step), self.step, val_rmse)
        return dataclasses.replace(
            self, validations=(*self.validations, record), validation_pending=False,
            best_val_rmse=val_rmse if self.improves(val_rmse) else self.best_val_rmse)

    @property
    def val_rmse(self) -> float | None:
        """The newest validation RMSE, None before the first."""
        return self.validations[-1].val_rmse if self.validations else None

    def to_meta(self, schedule: Schedule) -> dict[str, Any]:
        """The checkpoint's JSON meta (the format of the module docstring)."""
        epoch, batch = divmod(self.step, schedule.steps_per_epoch)
        if self.validation_pending and batch == 0 and epoch > 0:
            epoch, batch = epoch - 1, schedule.steps_per_epoch
        return {"epoch": epoch, "next_batch": batch, "best_val_rmse": self.best_val_rmse,
                "val_history": [v.to_json() for v in self.validations], "step": self.step}

    @classmethod
    def from_meta(cls, meta: dict[str, Any], schedule: Schedule, *, where: str = "") -> LoopState:
        """The loop state of a checkpoint's meta, written by this version or an earlier one.

        Raises:
          ConfigError: the checkpoint's position does not fit this schedule's epochs
            (train.batch_size, data.patches_per_shape or the training list changed).
        """
        step, epoch, batch = int(meta["step"]), int(meta["epoch"]), int(meta["next_batch"])
        spe = schedule.steps_per_epoch
        if epoch * spe + batch != step or not 0 <= batch <= spe:
            raise ConfigError(
                f"--resume: the checkpoint {where} is at step {step}, epoch {epoch} batch "
                f"{batch}, which does not fit epochs of {spe} steps (train.batch_size, "
                f"data.patches_per_shape or the training list changed); resume with the "
                f"run's config")
        validations = tuple(Validation(int(v["epochs_completed"]), int(v["step"]),
                                       float(v["val_rmse"]))
                            for v in meta.get("val_history", ()))
        best = meta.get("best_val_rmse")
        return cls(step=step, validations=validations,
                   best_val_rmse=None if best is None else float(best),
                   validation_pending=batch == spe and schedule.validation_due(step))
