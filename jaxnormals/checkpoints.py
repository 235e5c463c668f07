"""Run folders and checkpoints (orbax).

A run folder holds everything needed to rebuild and use a model:

    RUN/config.json            the resolved Config (JSON, never pickled)
    RUN/checkpoints/last/STEP  the latest train states (orbax; the newest two kept)
    RUN/checkpoints/best/STEP  the train state with the lowest validation RMSE
    RUN/metrics.jsonl          one JSON object per logged step / epoch
    RUN/lock                   held (flock) by the training process using the folder

Orbax writes each checkpoint into a temporary folder and renames it when complete, so a
process killed mid-save leaves the previous checkpoint intact and restorable. `run_lock`
keeps a second training process out of a folder in use; the kernel releases the lock when
its holder dies, however it dies.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import fcntl
import json
import os
import shutil
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import jax
import orbax.checkpoint as ocp
from orbax.checkpoint.path import step as ocp_step

from jaxnormals import config as config_lib
from jaxnormals.errors import CheckpointError, ConfigError, InputError
from jaxnormals.io import atomic_write

# Bumped when a change makes old checkpoints unreadable by this code.
FORMAT_VERSION = 1
CONFIG_FILE = "config.json"
INFO_FILE = "model_info.json"
LOCK_FILE = "lock"
METRICS_FILE = "metrics.jsonl"
CHECKPOINT_KINDS = ("last", "best")


class RunFolderBusy(CheckpointError):
    """Another live process holds the run folder's lock (`run_lock`)."""


@dataclasses.dataclass(frozen=True)
class RunPaths:
    """The fixed layout of a run folder (the module docstring lists it).

    Attributes:
      root: the run folder.
    """

    root: Path

    def __post_init__(self):
        object.__setattr__(self, "root", Path(self.root))

    @property
    def config(self) -> Path:
        return self.root / CONFIG_FILE

    @property
    def info(self) -> Path:
        return self.root / INFO_FILE

    @property
    def last(self) -> Path:
        """The folder of the latest train states."""
        return self.checkpoints("last")

    @property
    def best(self) -> Path:
        """The folder of the train state with the lowest validation RMSE."""
        return self.checkpoints("best")

    @property
    def metrics(self) -> Path:
        return self.root / METRICS_FILE

    def checkpoints(self, which: str) -> Path:
        """The checkpoint folder `which` ("last" or "best")."""
        if which not in CHECKPOINT_KINDS:
            raise ValueError(f"which must be one of {CHECKPOINT_KINDS}, got {which!r}")
        return self.root / "checkpoints" / which


@contextlib.contextmanager
def run_lock(run_dir: str | os.PathLike, *, process_index: int = 0) -> Iterator[Path]:
    """Holds the run folder's lock for the duration of the ``with`` block.

    An exclusive ``flock`` on ``RUN/lock`` (created with the folder if needed), kept on an
    open file: the kernel drops it when the file is closed or the process dies (SIGKILL
    included), so a killed run never leaves the folder stuck. The holder writes
    "PID HOST" into the file for the refusal message. The file itself stays behind
    (harmless: only the lock on it counts).

    Args:
      run_dir: the run folder.
      process_index: this process's index in a multi-process run; process 0 takes
        ``RUN/lock`` (which a second run refuses on), process i > 0 ``RUN/lock.process<i>``,
        so the processes of one run do not refuse one another.
    Yields:
      the lock file's path.
    Raises:
      RunFolderBusy: another live process holds the lock; the message names the folder
        and the holder's PID and host.
      CheckpointError: the folder or the lock file cannot be created, or the filesystem
        does not support locks.
    """
    root = Path(run_dir)
    path = root / (LOCK_FILE if process_index == 0 else f"{LOCK_FILE}.process{process_index}")
    try:
        root.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as e:
        raise CheckpointError(f"cannot create the lock file {path}: {e.strerror or e}") from e
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 200, 0).decode(errors="replace").split()
            who = (f"process {holder[0]}" + (f" on {holder[1]}" if len(holder) > 1 else "")
                   if holder else "another process")
            raise RunFolderBusy(f"run folder {root} is in use by {who} (it holds {path}); "
                                f"wait for it to end, stop it, or choose another "
                                f"--workdir") from None
        except OSError as e:
            raise CheckpointError(f"cannot lock {path}: {e.strerror or e} (a filesystem "
                                  f"without file locks?)") from e
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()} {socket.gethostname()}\n".encode(), 0)
        yield path
    finally:
        os.close(fd)


def write_run_header(run_dir: str | os.PathLike, config: config_lib.Config) -> None:
    """Writes config.json and model_info.json (format version) into a run folder."""
    paths = RunPaths(run_dir)
    try:
        paths.root.mkdir(parents=True, exist_ok=True)
        config_lib.save_json(config, paths.config)
        info = {"format_version": FORMAT_VERSION, "package": "jaxnormals"}
        atomic_write(paths.info, (json.dumps(info) + "\n").encode())
    except (OSError, InputError) as e:
        reason = e.strerror or e if isinstance(e, OSError) else e
        raise CheckpointError(f"cannot write the run folder {paths.root}: {reason}") from e


def read_run_config(run_dir: str | os.PathLike) -> config_lib.Config:
    """The Config of a run folder; CheckpointError if missing, unreadable or incompatible."""
    paths = RunPaths(run_dir)
    if not paths.root.is_dir():
        raise CheckpointError(f"checkpoint folder {paths.root} does not exist")
    if not paths.config.is_file():
        raise CheckpointError(f"{paths.root} is not a jaxnormals run folder: "
                              f"{CONFIG_FILE} is missing")
    if paths.info.is_file():
        try:
            version = json.loads(paths.info.read_text()).get("format_version")
        except json.JSONDecodeError as e:
            raise CheckpointError(f"{paths.info} is not valid JSON: {e}") from None
        if version != FORMAT_VERSION:
            raise CheckpointError(
                f"{paths.root} was written by checkpoint format {version}; this jaxnormals "
                f"reads format {FORMAT_VERSION}: retrain, or use the matching version")
    try:
        return config_lib.load_json(paths.config)
    except (json.JSONDecodeError, ConfigError, TypeError) as e:
        raise CheckpointError(f"{paths.config} is not a config of this jaxnormals "
                              f"version: {e}") from None


def manager(directory: Path, *, max_to_keep: int) -> ocp.CheckpointManager:
    """A synchronous orbax manager (saves finish before training goes on)."""
    # cleanup_tmp_directories removes the half-written folders of a save that was killed.
    options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True,
                                           enable_async_checkpointing=False,
                                           cleanup_tmp_directories=True)
    return ocp.CheckpointManager(directory.absolute(), options=options)


def complete_steps(directory: Path) -> list[int]:
    """Steps of the finished checkpoints in `directory` (orbax renames a folder to its
    step number only once the save is complete; killed saves leave *-tmp-* folders)."""
    if not directory.is_dir():
        return []
    return sorted(int(p.name) for p in directory.iterdir() if p.name.isdigit())


def save(mgr: ocp.CheckpointManager, step: int, items: dict[str, Any],
         meta: dict[str, Any]) -> None:
    """Saves named pytrees (e.g. "variables", "opt_state") and a JSON `meta` dict at `step`.

    Raises:
      CheckpointError: the folder cannot be written (disk full, read-only); the previous
        checkpoint is left intact and the failed save's temporary folder is removed.
    """
    args = {name: ocp.args.StandardSave(tree) for name, tree in items.items()}
    threads_before = set(threading.enumerate())
    try:
        if step in mgr.all_steps():
            mgr.delete(step)
        mgr.save(step, args=ocp.args.Composite(meta=ocp.args.JsonSave(meta), **args))
        mgr.wait_until_finished()
    except OSError as e:
        _clean_up_failed_save(mgr, step, threads_before)
        raise CheckpointError(
            f"cannot write checkpoint {mgr.directory}/{step}: {e.strerror or e} (disk full or "
            f"read-only run folder?); the previous checkpoint ({mgr.latest_step()}) is "
            f"intact") from e


def _clean_up_failed_save(mgr: ocp.CheckpointManager, step: int,
                          threads_before: set[threading.Thread], timeout_s: float = 30.0) -> None:
    """Waits for the writer threads of a failed save, then deletes its temporary folder.

    When one item of a save fails, orbax raises at once but its other writers go on filling
    ``STEP.orbax-checkpoint-tmp`` for a while; a later save or cleanup deleting that folder
    would race them ("Directory not empty").
    """
    deadline = time.monotonic() + timeout_s
    with contextlib.suppress(Exception):
        mgr.wait_until_finished()
    for thread in set(threading.enumerate()) - threads_before:
        # orbax's per-save writers (_SignalingThread); its long-lived asyncio pool is not one.
        if type(thread).__name__ == "_SignalingThread":
            thread.join(max(0.0, deadline - time.monotonic()))
    for tmp in Path(mgr.directory).glob(f"{step}{ocp_step.TMP_DIR_SUFFIX}*"):
        while True:
            try:
                shutil.rmtree(tmp)
                break
            except FileNotFoundError:
                break
            except OSError as e:  # a read-only folder stays as it is; a busy one is retried
                if e.errno != errno.ENOTEMPTY or time.monotonic() > deadline:
                    break
                time.sleep(0.05)


def restore(mgr: ocp.CheckpointManager, likes: dict[str, Any], *, step: int | None = None
            ) -> tuple[dict[str, Any], dict[str, Any]] | None:
    """Restores the named pytrees shaped like `likes`, and the meta dict; None if no checkpoint.

    Every array is restored whole onto this process's first local device, whatever the
    devices and processes of the run that saved it (with several processes, orbax would
    otherwise fall back to the saved device, which another process cannot address).
    """
    step = mgr.latest_step() if step is None else step
    if step is None:
        return None
    device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])

    def target(leaf):
        return jax.ShapeDtypeStruct(leaf.shape, leaf.dtype, sharding=device)

    args = {name: ocp.args.StandardRestore(jax.tree.map(target, like))
            for name, like in likes.items()}
    try:
        out = mgr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore(), **args))
    except (ValueError, KeyError, FileNotFoundError, TypeError) as e:
        raise CheckpointError(f"checkpoint {mgr.directory}/{step} does not match this model "
                              f"(different widths or scales?): {e}") from None
    return {name: out[name] for name in likes}, out["meta"]


def restore_variables(run_dir: str | os.PathLike, like: dict[str, Any], *,
                      which: str = "best") -> tuple[dict[str, Any], dict[str, Any]]:
    """Restores the model variables {"params", "batch_stats"} of a run folder.

    Args:
      run_dir: a run folder written by training (or an exported model folder).
      like: variables of the same model (from `nets.init`) giving shapes and dtypes.
      which: "best" (falls back to "last" when no best exists) or "last".
    Returns:
      (variables, meta) of the checkpoint.
    """
    paths = RunPaths(run_dir)
    for kind in ((which, "last") if which == "best" else (which,)):
        if not paths.checkpoints(kind).is_dir():
            continue
        mgr = manager(paths.checkpoints(kind), max_to_keep=2)
        restored = restore(mgr, {"variables": like})
        if restored is not None:
            return restored[0]["variables"], restored[1]
    raise CheckpointError(f"{paths.root} has no complete checkpoint under checkpoints/ "
                          f"(training never saved one, or it was deleted)")
