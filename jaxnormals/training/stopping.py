"""When a run stops and when it saves: SIGINT/SIGTERM turned into `Interrupted` at a step
boundary, the "last" and "best" checkpoints and their cadence (`Checkpointer`), and the
decisions every process of a multi-process run must take alike.

SIGINT (Ctrl-C) and SIGTERM (how cluster schedulers stop jobs) are acted on at the next
step boundary, where the "last" checkpoint is saved at the exact step and `Interrupted`
is raised; `train.checkpoint_every_minutes` also saves it mid-epoch.
"""

from __future__ import annotations

import signal
import threading
import time
from pathlib import Path
from typing import Any

import jax

from jaxnormals import checkpoints, distributed
from jaxnormals.checkpoints import RunPaths
from jaxnormals.training.progress import LoopState, Schedule


class Interrupted(KeyboardInterrupt):
    """Training stopped by SIGINT (Ctrl-C) or SIGTERM.

    A KeyboardInterrupt, so code that handles Ctrl-C handles it too.

    Attributes:
      signum: the signal (signal.SIGINT or signal.SIGTERM).
      step: the optimizer steps done, which the checkpoint saved in `checkpoint_dir`
        holds; None when the run stopped without saving (before its first step, or at
        once on a second signal).
      checkpoint_dir: the folder of the run's "last" checkpoints.
    """

    def __init__(self, signum: int, step: int | None, checkpoint_dir: Path):
        self.signum, self.step, self.checkpoint_dir = signum, step, checkpoint_dir
        name = signal.Signals(signum).name
        if step is None:
            text = (f"stopped by {name} without saving; --resume continues from the newest "
                    f"checkpoint in {checkpoint_dir}, if there is one")
        else:
            text = (f"stopped by {name} at step {step}: checkpoint saved in {checkpoint_dir}; "
                    f"continue with --resume")
        super().__init__(text)


class StopSignals:
    """A context that turns SIGINT and SIGTERM into `Interrupted`, restoring the previous
    handlers on exit.

    While `deferring` is False a signal raises Interrupted (nothing saved) at once. The
    training loop sets it: a signal is then only recorded in `signum` and the loop acts on
    it at the next step boundary, where the state, the data position and the checkpoint
    agree (an exception raised between a step and its bookkeeping would save a state that
    resumes one batch off). A second signal while one is pending raises at once and sets
    `forced` (press Ctrl-C twice to stop without waiting for the save). Off the main
    thread, where Python cannot install handlers, it does nothing.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self, checkpoint_dir: Path):
        self.checkpoint_dir = checkpoint_dir
        self.signum: int | None = None
        self.deferring = False
        self.forced = False
        self._previous: dict[int, Any] = {}

    def _handle(self, signum: int, frame) -> None:
        if self.deferring and self.signum is None:
            self.signum = signum
            return
        self.signum, self.forced = signum, True
        raise Interrupted(signum, None, self.checkpoint_dir)

    def __enter__(self) -> StopSignals:
        if threading.current_thread() is threading.main_thread():
            self._previous = {s: signal.signal(s, self._handle) for s in self.SIGNALS}
        return self

    def __exit__(self, *exc) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, handler)
        self._previous = {}


def checkpoint_due(now_s: float, saved_s: float, every_minutes: float) -> bool:
    """Whether a time-based checkpoint is due (`train.checkpoint_every_minutes`).

    Args:
      now_s: the time now, seconds of a monotonic clock.
      saved_s: when the last checkpoint was saved (or the run started), same clock.
      every_minutes: the interval in minutes; 0 = never.
    """
    return every_minutes > 0 and now_s - saved_s >= 60.0 * every_minutes


class Checkpointer:
    """The run's "last" checkpoints (the newest two kept) and its "best" one, and when
    "last" was saved.

    Each checkpoint holds the model variables, the optimizer state and the loop state's
    meta (`LoopState.to_meta`). Saves are synchronous: training goes on once written.

    Args:
      paths: the run folder.
      schedule: the run's schedule (the meta's epoch and batch come from it).
      every_minutes: train.checkpoint_every_minutes; 0 = "last" only at validations and
        stops.
    """

    def __init__(self, paths: RunPaths, schedule: Schedule, *, every_minutes: float):
        self.paths, self.schedule, self.every_minutes = paths, schedule, every_minutes
        self.last = checkpoints.manager(paths.last, max_to_keep=2)
        self.best = checkpoints.manager(paths.best, max_to_keep=1)
        self.saved_step = -1  # the step of the newest "last" (-1: none yet)
        self.saved_time = time.monotonic()  # when this process saved or restored it

    def restore(self, likes: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]] | None:
        """The newest "last" checkpoint's items shaped like `likes`, and its meta."""
        restored = checkpoints.restore(self.last, likes)
        if restored is not None:
            self.saved_step, self.saved_time = int(restored[1]["step"]), time.monotonic()
        return restored

    def save(self, state: Any, loop: LoopState, *, best: bool = False) -> None:
        """Saves the train state `state` and `loop`'s meta as "last" (or "best")."""
        host = jax.device_get(state)
        checkpoints.save(self.best if best else self.last, loop.step,
                         {"variables": host.variables, "opt_state": host.opt_state},
                         loop.to_meta(self.schedule))
        if not best:
            self.saved_step, self.saved_time = loop.step, time.monotonic()

    def at_step_boundary(self, state: Any, loop: LoopState, stop: StopSignals) -> None:
        """Between two steps: raise KeyboardInterrupt on a pending signal (the loop then
        saves and raises `Interrupted`), or save "last" when train.checkpoint_every_minutes
        have passed. Every process takes the same decision (`distributed.agree_max`)."""
        due = loop.step != self.saved_step and checkpoint_due(
            time.monotonic(), self.saved_time, self.every_minutes)
        signum, due = distributed.agree_max([stop.signum or 0, due])
        if signum:
            stop.signum = int(signum)
            raise KeyboardInterrupt
        if due:
            self.save(state, loop)
