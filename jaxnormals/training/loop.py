"""The training loop: `train_and_evaluate(config, workdir)` trains a config into a run
folder, resumably, with validation, checkpoints and a metrics log.

    summary = train_and_evaluate(config, "runs/my-run")  # the whole run, resumable

One loop over global steps, ``for step, batch in zip(range(start + 1, total + 1),
batches)`` (flax's examples/imagenet shape): the batches run on across epochs, the epoch is
derived from the step (`progress.Schedule`), and validation with the "last" and "best"
checkpoints follows the steps that end an epoch (`Schedule.validation_due`).
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import os
import re
import signal
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec
from scipy.spatial import cKDTree
from tqdm.auto import tqdm

from jaxnormals import checkpoints, distributed, nets
from jaxnormals.checkpoints import RunPaths
from jaxnormals.config import HEAD_FIELDS, Config, same_network, same_parameters, validate
from jaxnormals.datasets import pcpnet
from jaxnormals.errors import CheckpointError, ConfigError, JaxNormalsError
from jaxnormals.inference import Model, denoising, run_network
from jaxnormals.io.pcpnet import PCPNetShape
from jaxnormals.metrics import rmse_deg
from jaxnormals.sampling import PatchBatch, PatchSampler, TrainBatches, prefetch
from jaxnormals.training.progress import LoopState, Schedule
from jaxnormals.training.step import (
    TrainState,
    batch_sharding,
    create_train_state,
    data_mesh,
    device_batch,
    make_train_step,
    to_global,
)
from jaxnormals.training.stopping import Checkpointer, Interrupted, StopSignals


class TrainingDiverged(JaxNormalsError):
    """The loss became NaN or infinite; the last good checkpoint is intact."""


# --- data --------------------------------------------------------------------------------


def resolve_data_dir(config: Config) -> Path:
    """The dataset folder: config.data.data_dir, or the built-in benchmark (made on first use)."""
    if config.data.data_dir is None:
        from jaxnormals.datasets.builtin import ensure_builtin

        return Path(ensure_builtin())
    path = Path(config.data.data_dir)
    if not path.is_dir():
        raise ConfigError(f"data folder {path} does not exist (data.data_dir / --data)")
    return path


def projected_copies(config: Config, clouds: Sequence[PCPNetShape]) -> list[PCPNetShape]:
    """A copy of each cloud whose name matches `data.projected_match`, named
    ``<name>@projected``, with every point moved onto the PCA plane of its
    `data.projected_neighbours` nearest points (the denoised view's cloud,
    `inference.denoising.projected_cloud`) and its normals, unchanged, as the targets; none
    when the match is empty. Points stay float32 (N, 3), in the cloud's units."""
    d = config.data
    if not d.projected_match:
        return []
    pattern = re.compile(d.projected_match)
    chosen = [c for c in clouds if pattern.search(c.name)]
    copies = []
    for cloud in tqdm(chosen, desc="projected copies", unit="cloud", leave=False,
                      disable=not chosen or jax.process_index() != 0):
        points = np.asarray(cloud.points, np.float64)
        projected = denoising.projected_cloud(points, cKDTree(points), d.projected_neighbours,
                                              name=cloud.name)
        copies.append(dataclasses.replace(cloud, name=f"{cloud.name}@projected",
                                          points=projected.astype(np.float32), pidx=None))
    return copies


def make_samplers(config: Config, clouds) -> list[PatchSampler]:
    """One PatchSampler per cloud with the model's scales, K and neighbourhood rule."""
    return [PatchSampler.for_model(config, c.points, c.normals, name=c.name) for c in clouds]


def validation_rmse(model: Model, clouds, *, points_per_cloud: int, seed: int = 0) -> float:
    """Mean over validation clouds of the angle RMSE (degrees) at their first .pidx points."""
    values = []
    for cloud in clouds:
        query = cloud.pidx if cloud.pidx is not None else np.arange(len(cloud.points))
        if points_per_cloud > 0:
            query = query[:points_per_cloud]
        pred = run_network(model, cloud.points, query, seed=seed, name=cloud.name)
        values.append(rmse_deg(pred.normals, cloud.normals[query]))
    return float(np.mean(values))


# --- initialisation and the metrics log --------------------------------------------------


def _init_from_runs(config: Config, runs: Sequence[str], fresh: dict[str, Any]) -> dict[str, Any]:
    """Initial variables from earlier runs: one single-scale run per scale (stacked into the
    multi-scale model, the gate fresh), or one run with as many scales (fine-tuning, e.g.
    from the shipped weights: every variable restored), or one multi-scale run with fewer
    (its scales come first; `nets.add_scales` grows the others from its last one). The
    scales of that one run may differ from config's: patches are in radius units, so
    subnetwork s trained at radius r_s starts fine-tuning at config's r_s; likewise its K
    and neighbourhood rule may differ (the parameter tree does not depend on
    config.PATCH_FIELDS). So may its normal head
    (config.HEAD_FIELDS): the variables both trees hold are restored, the others keep their
    `fresh` values (a weighted fit's residual starts at zero, so the model starts at the
    fit of the restored classifier)."""
    scales = config.model.scales
    if len(runs) == 1 and len(scales) > 1:
        run_config = checkpoints.read_run_config(runs[0])
        rm = run_config.model
        if 1 < rm.num_scales < len(scales) and _same_but_head(rm, config.model):
            # Scales added to a trained multi-scale model (nets.add_scales); same_network
            # leaves the scales and neighbour counts out (config.PATCH_FIELDS).
            return _graft(nets.add_scales(_restore_own_tree(runs[0], rm), len(scales)), fresh)
        if rm.num_scales != len(scales) or not _same_but_head(rm, config.model):
            fewer = " (or 2 or more, which grow it)" if len(scales) > 2 else ""
            raise ConfigError(f"--init-from {runs[0]}: one run initialises a {len(scales)}-scale "
                              f"model only when it has {len(scales)} scales{fewer} (it has "
                              f"{rm.scales}) and its widths and options equal this config's; "
                              f"compare {runs[0]}/config.json, or give one single-scale run "
                              f"per scale")
        if same_network(rm, config.model):
            return checkpoints.restore_variables(runs[0], fresh)[0]
        return _graft(_restore_own_tree(runs[0], rm), fresh)
    singles = []
    for s, (scale, run) in enumerate(zip(scales, runs, strict=True)):
        run_config = checkpoints.read_run_config(run)
        rm = run_config.model
        if rm.num_scales != 1 or not math.isclose(rm.scales[0], scale):
            raise ConfigError(f"--init-from {run} was trained at scales {rm.scales}, but scale "
                              f"{scale} needs a single-scale run at exactly that scale")
        if not _same_but_head(rm, config.model):
            raise ConfigError(f"--init-from {run}: its model widths/options differ from this "
                              f"config's (compare {run}/config.json)")
        fresh_single = {name: {"scales": jax.tree.map(lambda x, s=s: x[s:s + 1], tree["scales"])}
                        for name, tree in fresh.items() if "scales" in tree}
        singles.append(_graft(_restore_own_tree(run, rm), fresh_single))
    return nets.stack_subnetworks(singles, fresh)


def _same_but_head(run_model, model) -> bool:
    """`same_network` up to the normal head (config.HEAD_FIELDS)."""
    heads = {field: getattr(model, field) for field in HEAD_FIELDS}
    return same_network(dataclasses.replace(run_model, **heads), model)


def _restore_own_tree(run: str, run_model) -> dict[str, Any]:
    """A run's variables in its own parameter tree (its config's)."""
    like = jax.eval_shape(lambda: nets.init(jax.random.key(0), run_model))
    return checkpoints.restore_variables(run, like)[0]


def _graft(restored: Any, fresh: Any) -> Any:
    """`fresh`'s tree with each leaf that `restored` holds at the same path and shape taken
    from it; leaves only one of them holds keep `fresh`'s value or are dropped."""
    if isinstance(fresh, dict):
        return {key: _graft(restored[key], value)
                if isinstance(restored, dict) and key in restored else value
                for key, value in fresh.items()}
    return restored if np.shape(restored) == np.shape(fresh) else fresh


def _log(path: Path, record: dict[str, Any]) -> None:
    """Appends one JSON line to the metrics log (process 0's job in a multi-process run)."""
    if jax.process_index() != 0:
        return
    with open(path, "a") as f:
        f.write(json.dumps(record) + "\n")


# --- the loop ----------------------------------------------------------------------------


def train_and_evaluate(config: Config, workdir: str | os.PathLike, *, resume: bool = False,
                       progress: bool = True) -> dict[str, Any]:
    """Trains `config` into the run folder `workdir`; returns a summary dict.

    Validates the config and the data before anything compiles. Each epoch ends with the
    validation RMSE, a "last" checkpoint and, when it improved, a "best" one;
    `train.checkpoint_every_minutes` saves "last" between them too. `resume` continues
    from the last checkpoint exactly (step, optimizer state, data order). SIGINT (Ctrl-C)
    or SIGTERM stops at the next step boundary with a checkpoint saved and raises
    `Interrupted`. A non-finite loss stops with TrainingDiverged.

    With several processes (`distributed.initialize` first), every process runs this
    with the same config and `workdir` (a folder they all see); each samples only its
    devices' rows of every batch (`data.batch_shards`, by default the process count: the
    run equals a one-process run with the same value), the gradients are averaged over
    every device by the jitted step, process 0 writes the header and the log, orbax saves
    from every process together, and stops and time-based saves are agreed on at every step.

    Returns:
      {"workdir", "steps", "epochs" (completed), "wall_s", "val_rmse" (the newest, or
      None), "best_val_rmse", "final_state" (the TrainState)}.
    Raises:
      RunFolderBusy: another live process trains in `workdir` (its lock, see
        `checkpoints.run_lock`).
      ConfigError, InputError, CheckpointError: bad config, data or run folder, before
        anything compiles.
    """
    config = validate(config)
    paths = RunPaths(workdir)
    with checkpoints.run_lock(paths.root, process_index=jax.process_index()), \
            StopSignals(paths.last) as stop:
        return _train(config, paths, resume=resume, progress=progress, stop=stop)


def batch_shards(config: Config) -> int:
    """`data.batch_shards` resolved: its value, or for 0 this run's process count (a divisor
    of the batch size)."""
    return config.data.batch_shards or math.gcd(jax.process_count(), config.train.batch_size)


def train_batches(samplers: Sequence[PatchSampler], config: Config, schedule: Schedule, *,
                  start_step: int, rows: tuple[int, int] | None = None) -> Iterator[PatchBatch]:
    """The device fields (`device_batch`) of the run's batches from step `start_step` on,
    epoch after epoch up to `schedule.total_steps`: batch i of the result is the one an
    uninterrupted run takes at step ``start_step + i + 1``; only its `rows` (this process's,
    `distributed.mesh_rows`) when given."""
    t, d = config.train, config.data
    first = schedule.epochs_completed(start_step)

    def batches():
        for epoch in itertools.count(first):
            start = start_step - epoch * schedule.steps_per_epoch if epoch == first else 0
            yield from TrainBatches(samplers, patches_per_shape=d.patches_per_shape,
                                    batch_size=t.batch_size, seed=t.seed, epoch=epoch,
                                    start_batch=start, shards=batch_shards(config),
                                    rows=rows)

    count = max(schedule.total_steps - start_step, 0)
    return (device_batch(b) for b in itertools.islice(batches(), count))


def _train(config: Config, paths: RunPaths, *, resume: bool, progress: bool,
           stop: StopSignals) -> dict[str, Any]:
    """The body of `train_and_evaluate`, holding the run folder's lock."""
    t, d = config.train, config.data
    data_dir = resolve_data_dir(config)
    train_clouds = pcpnet.load_split(data_dir, d.train_list)
    train_clouds += projected_copies(config, train_clouds)
    val_clouds = pcpnet.load_split(data_dir, d.val_list) if d.val_list else []
    samplers = make_samplers(config, train_clouds)
    schedule = Schedule.of(config, num_shapes=len(samplers))

    has_checkpoint = bool(checkpoints.complete_steps(paths.last))
    if has_checkpoint and not resume:
        raise ConfigError(f"{paths.root} already holds checkpoints: pass --resume to "
                          f"continue it, or choose another --workdir")
    saved = None
    if resume and paths.config.is_file():
        saved = checkpoints.read_run_config(paths.root)
        if not same_parameters(saved.model, config.model):
            raise ConfigError(f"--resume: the model in {paths.config} differs from this "
                              f"config; resume with the same config")
    if d.batch_shards == 0:  # the process count, or what the run being resumed used
        shards = (saved.data.batch_shards if saved is not None and saved.data.batch_shards
                  else batch_shards(config))
        config = dataclasses.replace(config, data=dataclasses.replace(d, batch_shards=shards))
        d = config.data

    mesh = data_mesh()
    if t.batch_size % mesh.size:
        raise ConfigError(f"train.batch_size {t.batch_size} must be divisible by the "
                          f"{mesh.size} devices")
    rng = jax.random.key(t.seed)
    state = create_train_state(config, rng, total_steps=schedule.total_steps)
    if t.init_from and not has_checkpoint:
        variables = _init_from_runs(config, t.init_from, state.variables)
        state = create_train_state(config, rng, total_steps=schedule.total_steps,
                                   variables=variables)
    if jax.process_index() == 0:
        checkpoints.write_run_header(paths.root, config)
    saver = Checkpointer(paths, schedule, every_minutes=t.checkpoint_every_minutes)
    loop = LoopState()
    if resume and has_checkpoint:
        restored = saver.restore({"variables": state.variables, "opt_state": state.opt_state})
        if restored is None:
            raise CheckpointError(f"{paths.last} holds no complete checkpoint to resume")
        items, meta = restored
        loop = LoopState.from_meta(meta, schedule, where=str(paths.last))
        state = TrainState(step=jnp.asarray(loop.step, jnp.int32),
                           params=items["variables"]["params"],
                           batch_stats=items["variables"]["batch_stats"],
                           opt_state=items["opt_state"])

    state = jax.device_put(state, NamedSharding(mesh, PartitionSpec()))
    step_fn = make_train_step(config, total_steps=schedule.total_steps, mesh=mesh)
    in_sharding = batch_sharding(mesh)
    rows = distributed.mesh_rows(in_sharding, t.batch_size)

    start_time = time.time()
    bar = tqdm(total=schedule.total_steps, initial=loop.step, unit="step",
               disable=not progress or jax.process_index() != 0, dynamic_ncols=True,
               desc=config.name)
    interval = _Interval(t.batch_size)

    def validate_and_save(state, loop: LoopState) -> LoopState:
        """The pending validation, "best" if it improved, "last", and a stop or not."""
        loop = _validate(config, state, val_clouds, loop, schedule, saver, paths, start_time)
        saver.save(state, loop)
        if loop.val_rmse is not None and distributed.is_main():
            bar.write(f"epoch {schedule.epochs_completed(loop.step)} (step {loop.step}): "
                      f"validation RMSE {loop.val_rmse:.2f} deg")
        if not schedule.finished(loop.step):
            saver.at_step_boundary(state, loop, stop)  # a signal during validation or a save
        return loop

    stop.deferring = True
    try:
        if loop.validation_pending:  # saved between an epoch's last step and its validation
            loop = validate_and_save(state, loop)
        with prefetch(train_batches(samplers, config, schedule, start_step=loop.step,
                                    rows=rows), size=d.prefetch) as stream:
            steps = range(loop.step + 1, schedule.total_steps + 1)
            for step, batch in zip(steps, stream, strict=True):
                state, metrics = step_fn(state, to_global(batch, in_sharding, t.batch_size))
                loop = loop.after_step(step, schedule)
                interval.add(metrics)
                if step % t.log_every_steps == 0 or schedule.finished(step):
                    record = interval.flush(step, schedule.epoch_of_step(step))
                    _log(paths.metrics, record)
                    bar.set_postfix(loss=f"{record['loss']:.4f}",
                                    normal=f"{record['normal']:.4f}",
                                    plane=f"{record['plane']:.4f}",
                                    pps=f"{record['patches_per_s']:.0f}", refresh=False)
                    if record["nonfinite"] > 0:
                        raise TrainingDiverged(
                            f"loss became NaN/inf at step {step} (epoch "
                            f"{schedule.epoch_of_step(step)}); those updates were skipped "
                            f"and the last checkpoint in {paths.last} is intact. Lower "
                            f"train.learning_rate or set train.grad_clip")
                bar.update(1)
                if not schedule.finished(step):
                    saver.at_step_boundary(state, loop, stop)
                if loop.validation_pending:
                    loop = validate_and_save(state, loop)
    except KeyboardInterrupt:
        if stop.forced:  # a second signal: no waiting; the previous checkpoint stays
            raise
        signum = stop.signum or signal.SIGINT  # or a KeyboardInterrupt from elsewhere
        if saver.saved_step != loop.step:
            if distributed.is_main():
                bar.write(f"{signal.Signals(signum).name} at step {loop.step}: saving a "
                          f"checkpoint to {paths.last}")
            saver.save(state, loop)
        raise Interrupted(signum, loop.step, paths.last) from None
    finally:
        bar.close()
    return {"workdir": str(paths.root), "steps": loop.step,
            "epochs": schedule.epochs_completed(loop.step), "wall_s": time.time() - start_time,
            "val_rmse": loop.val_rmse, "best_val_rmse": loop.best_val_rmse,
            "final_state": state}


class _Interval:
    """The step metrics since the last log line (moved to the host once per interval)."""

    def __init__(self, batch_size: int):
        self.batch_size = batch_size
        self.pending: list[dict[str, Any]] = []
        self.start = time.time()

    def add(self, metrics: dict[str, Any]) -> None:
        self.pending.append(metrics)

    def flush(self, step: int, epoch: int) -> dict[str, Any]:
        """The metrics log record of the interval (means; `nonfinite` summed), then a new
        interval."""
        stacked = jax.device_get(self.pending)
        record = {k: float(np.mean([m[k] for m in stacked])) for k in stacked[0]}
        record["nonfinite"] = float(np.sum([m["nonfinite"] for m in stacked]))
        elapsed = max(time.time() - self.start, 1e-9)
        record.update(step=step, epoch=epoch,
                      patches_per_s=len(self.pending) * self.batch_size / elapsed)
        self.pending, self.start = [], time.time()
        return record


def _validate(config: Config, state: TrainState, val_clouds, loop: LoopState,
              schedule: Schedule, saver: Checkpointer, paths: RunPaths,
              start_time: float) -> LoopState:
    """The pending validation: its RMSE, "best" when it improved, an epoch line in the
    metrics log. Without a validation list, only marks it done."""
    if not val_clouds:
        return loop.validated(None, schedule)
    model = Model(config, jax.device_get(state.variables))
    val = distributed.broadcast_float(
        validation_rmse(model, val_clouds, points_per_cloud=config.data.val_points_per_cloud))
    improved = loop.improves(val)
    loop = loop.validated(val, schedule)
    if improved:
        saver.save(state, loop, best=True)
    epochs = schedule.epochs_completed(loop.step)
    _log(paths.metrics, {"epochs_completed": epochs, "step": loop.step, "val_rmse": val,
                         "wall_s": time.time() - start_time})
    return loop
