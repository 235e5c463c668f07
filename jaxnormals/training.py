"""Training: the train state, the jitted step, validation, and the loop with checkpoints.

    state = create_train_state(config, jax.random.key(0))
    step = make_train_step(config)                      # (state, batch) -> (state, metrics)
    summary = train_and_evaluate(config, "runs/my-run")  # the whole run, resumable

The step is one pure function, jitted once with the state donated; data parallelism is
`jit` with shardings over a 1-D device mesh (batch split on the "data" axis, parameters
replicated), so the same code runs on one CPU, on N devices, on a GPU, and across processes
started with `distributed.initialize` (each process samples and feeds only the rows of its
devices, `TrainBatches(rows=...)`; the step's gradient mean spans every process).

The loop stops cleanly: SIGINT (Ctrl-C) and SIGTERM (how cluster schedulers stop jobs) are
acted on at the next step boundary, where the "last" checkpoint is saved at the exact step
and `Interrupted` is raised; `train.checkpoint_every_minutes` also saves it mid-epoch.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from tqdm.auto import tqdm

from jaxnormals import checkpoints, distributed, nets
from jaxnormals.config import Config, same_network, same_parameters, validate
from jaxnormals.datasets import pcpnet
from jaxnormals.errors import CheckpointError, ConfigError, JaxNormalsError
from jaxnormals.inference import Model, predict
from jaxnormals.losses import multitask_loss
from jaxnormals.metrics import rmse_deg
from jaxnormals.sampling import PatchBatch, PatchSampler, TrainBatches, prefetch

# The mesh helpers live in `distributed`; these names are kept for callers of this module.
data_mesh, batch_sharding = distributed.data_mesh, distributed.batch_sharding


class TrainingDiverged(JaxNormalsError):
    """The loss became NaN or infinite; the last good checkpoint is intact."""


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


@struct.dataclass
class TrainState:
    """Everything the step updates. ``step`` counts optimizer steps taken."""

    step: jnp.ndarray
    params: Any
    batch_stats: Any
    opt_state: Any

    @property
    def variables(self) -> dict[str, Any]:
        return {"params": self.params, "batch_stats": self.batch_stats}


def make_optimizer(config: Config, *, total_steps: int) -> optax.GradientTransformation:
    """The optax chain of config.train (SGD + momentum as the paper, or Adam/AdamW)."""
    t = config.train
    lr: Any = t.learning_rate
    if t.lr_schedule == "cosine":
        lr = optax.cosine_decay_schedule(t.learning_rate, max(total_steps, 1))
    if t.optimizer == "sgd":
        opt = optax.sgd(lr, momentum=t.momentum or None)
    elif t.optimizer == "adam":
        opt = optax.adam(lr)
    else:
        opt = optax.adamw(lr, weight_decay=t.weight_decay)
    parts = []
    if t.grad_clip > 0:
        parts.append(optax.clip_by_global_norm(t.grad_clip))
    if t.weight_decay > 0 and t.optimizer != "adamw":
        parts.append(optax.add_decayed_weights(t.weight_decay))
    return optax.chain(*parts, opt)


def create_train_state(config: Config, rng: jax.Array, *, total_steps: int = 1,
                       variables: dict[str, Any] | None = None) -> TrainState:
    """A fresh train state (or one starting from given model `variables`)."""
    if variables is None:
        variables = nets.init(rng, config.model)
    opt = make_optimizer(config, total_steps=total_steps)
    return TrainState(step=jnp.zeros((), jnp.int32), params=variables["params"],
                      batch_stats=variables["batch_stats"],
                      opt_state=opt.init(variables["params"]))


def device_batch(batch: PatchBatch) -> PatchBatch:
    """The fields the step reads; the rest stays on the host (less to transfer)."""
    return PatchBatch(patches=batch.patches, normals=batch.normals,
                      plane_labels=batch.plane_labels)


def train_step_fn(config: Config, *, total_steps: int = 1):
    """The pure (un-jitted) step ``(state, batch) -> (state, metrics)``.

    A step whose loss or gradients are not finite changes nothing (parameters, BatchNorm
    statistics and optimizer state are kept) and reports ``nonfinite = 1``.
    """
    opt = make_optimizer(config, total_steps=total_steps)
    t = config.train

    def step(state: TrainState, batch: PatchBatch):
        def loss_fn(params):
            _, extras = nets.apply({"params": params, "batch_stats": state.batch_stats},
                                   batch.patches, config=config.model, train=True)
            loss, stats = multitask_loss(extras, batch, normal_kind=t.normal_loss,
                                         plane_weight=t.plane_loss_weight)
            return loss, (stats, extras["batch_stats"])

        (loss, (stats, batch_stats)), grads = jax.value_and_grad(loss_fn, has_aux=True)(
            state.params)
        updates, opt_state = opt.update(grads, state.opt_state, state.params)
        new = TrainState(step=state.step + 1, params=optax.apply_updates(state.params, updates),
                         batch_stats=batch_stats, opt_state=opt_state)
        grad_norm = optax.tree.norm(grads)
        finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm)
        # The step count still advances: it counts batches consumed, which resume relies on.
        new = jax.tree.map(lambda a, b: jnp.where(finite, a, b), new,
                           state.replace(step=new.step))
        metrics = dict(stats, grad_norm=grad_norm, nonfinite=1.0 - finite.astype(jnp.float32))
        return new, metrics

    return step


def make_train_step(config: Config, *, total_steps: int = 1, mesh: Mesh | None = None):
    """`train_step_fn` jitted once, state donated; with `mesh`, the batch is split on "data"."""
    step = train_step_fn(config, total_steps=total_steps)
    if mesh is None:
        return jax.jit(step, donate_argnums=0)
    replicated = NamedSharding(mesh, PartitionSpec())
    return jax.jit(step, donate_argnums=0, in_shardings=(replicated, batch_sharding(mesh)),
                   out_shardings=(replicated, replicated))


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
        pred = predict(model, cloud.points, query, seed=seed, name=cloud.name)
        values.append(rmse_deg(pred.normals, cloud.normals[query]))
    return float(np.mean(values))


# --- the loop ----------------------------------------------------------------------------


def _init_from_runs(config: Config, runs: Sequence[str], fresh: dict[str, Any]) -> dict[str, Any]:
    """Initial variables from earlier runs: one single-scale run per scale (stacked into the
    multi-scale model, the gate fresh), or one run with as many scales (fine-tuning, e.g.
    from the shipped weights: every variable restored). The scales of that one run may
    differ from config's: patches are in radius units, so subnetwork s trained at radius
    r_s starts fine-tuning at config's r_s; likewise its K and neighbourhood rule may differ
    (the parameter tree does not depend on config.PATCH_FIELDS)."""
    scales = config.model.scales
    if len(runs) == 1 and len(scales) > 1:
        run_config = checkpoints.read_run_config(runs[0])
        rm = run_config.model
        if rm.num_scales != len(scales) or not same_network(rm, config.model):
            raise ConfigError(f"--init-from {runs[0]}: one run initialises a {len(scales)}-scale "
                              f"model only when it has {len(scales)} scales (it has "
                              f"{rm.scales}) and its widths and options equal this config's; "
                              f"compare {runs[0]}/config.json, or give one single-scale run "
                              f"per scale")
        return checkpoints.restore_variables(runs[0], fresh)[0]
    singles = []
    for scale, run in zip(scales, runs, strict=True):
        run_config = checkpoints.read_run_config(run)
        rm = run_config.model
        if rm.num_scales != 1 or not math.isclose(rm.scales[0], scale):
            raise ConfigError(f"--init-from {run} was trained at scales {rm.scales}, but scale "
                              f"{scale} needs a single-scale run at exactly that scale")
        if not same_network(rm, config.model):
            raise ConfigError(f"--init-from {run}: its model widths/options differ from this "
                              f"config's (compare {run}/config.json)")
        like = jax.eval_shape(lambda rm=rm: nets.init(jax.random.key(0), rm))
        singles.append(checkpoints.restore_variables(run, like)[0])
    return nets.stack_subnetworks(singles, fresh)


def _log(path: Path, record: dict[str, Any]) -> None:
    """Appends one JSON line to the metrics log (process 0's job in a multi-process run)."""
    if jax.process_index() != 0:
        return
    with open(path, "a") as f:
        f.write(json.dumps(record) + "\n")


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
    from every process together, and stops and time-based saves are agreed on at every
    step.

    Raises:
      RunFolderBusy: another live process trains in `workdir` (its lock, see
        `checkpoints.run_lock`).
      ConfigError, InputError, CheckpointError: bad config, data or run folder, before
        anything compiles.
    """
    config = validate(config)
    last_dir = checkpoints.run_paths(workdir)["last"]
    with checkpoints.run_lock(workdir, process_index=jax.process_index()), \
            StopSignals(last_dir) as stop:
        return _train(config, workdir, resume=resume, progress=progress, stop=stop)


def _train(config: Config, workdir: str | os.PathLike, *, resume: bool, progress: bool,
           stop: StopSignals) -> dict[str, Any]:
    """The body of `train_and_evaluate`, holding the run folder's lock."""
    t, d = config.train, config.data
    paths = checkpoints.run_paths(workdir)
    data_dir = resolve_data_dir(config)
    train_clouds = pcpnet.load_split(data_dir, d.train_list)
    val_clouds = pcpnet.load_split(data_dir, d.val_list) if d.val_list else []
    samplers = make_samplers(config, train_clouds)
    steps_per_epoch = len(samplers) * d.patches_per_shape // t.batch_size
    if steps_per_epoch == 0:
        raise ConfigError(f"batch_size {t.batch_size} is larger than an epoch "
                          f"({len(samplers)} shapes x {d.patches_per_shape} patches)")
    total_steps = steps_per_epoch * t.epochs
    if t.max_steps:
        total_steps = min(total_steps, t.max_steps)

    has_checkpoint = bool(checkpoints.complete_steps(paths["last"]))
    if has_checkpoint and not resume:
        raise ConfigError(f"{paths['root']} already holds checkpoints: pass --resume to "
                          f"continue it, or choose another --workdir")
    saved = None
    if resume and paths["config"].is_file():
        saved = checkpoints.read_run_config(workdir)
        if not same_parameters(saved.model, config.model):
            raise ConfigError(f"--resume: the model in {paths['config']} differs from this "
                              f"config; resume with the same config")
    if d.batch_shards == 0:  # the process count, or what the run being resumed used
        shards = (saved.data.batch_shards if saved is not None and saved.data.batch_shards
                  else math.gcd(jax.process_count(), t.batch_size))
        config = dataclasses.replace(config, data=dataclasses.replace(d, batch_shards=shards))
        d = config.data

    mesh = data_mesh()
    if t.batch_size % mesh.size:
        raise ConfigError(f"train.batch_size {t.batch_size} must be divisible by the "
                          f"{mesh.size} devices")
    rows = distributed.mesh_rows(batch_sharding(mesh), t.batch_size)
    rng = jax.random.key(t.seed)
    state = create_train_state(config, rng, total_steps=total_steps)
    if t.init_from and not has_checkpoint:
        variables = _init_from_runs(config, t.init_from, state.variables)
        state = create_train_state(config, rng, total_steps=total_steps, variables=variables)
    if jax.process_index() == 0:
        checkpoints.write_run_header(workdir, config)
    last_mgr = checkpoints.manager(paths["last"], max_to_keep=2)
    best_mgr = checkpoints.manager(paths["best"], max_to_keep=1)
    meta = {"epoch": 0, "next_batch": 0, "best_val_rmse": None, "val_history": []}
    if resume and has_checkpoint:
        restored = checkpoints.restore(
            last_mgr, {"variables": state.variables, "opt_state": state.opt_state})
        if restored is None:
            raise CheckpointError(f"{paths['last']} holds no complete checkpoint to resume")
        items, meta = restored
        state = TrainState(step=jnp.asarray(meta["step"], jnp.int32),
                           params=items["variables"]["params"],
                           batch_stats=items["variables"]["batch_stats"],
                           opt_state=items["opt_state"])

    replicated = NamedSharding(mesh, PartitionSpec())
    state = jax.device_put(state, replicated)
    step_fn = make_train_step(config, total_steps=total_steps, mesh=mesh)
    in_sharding = batch_sharding(mesh)

    # The newest "last" checkpoint, and when this process saved or restored it.
    last_saved = {"step": int(state.step) if has_checkpoint else -1, "time": time.monotonic()}

    def save(mgr, state, meta):
        host = jax.device_get(state)
        checkpoints.save(mgr, int(host.step),
                         {"variables": host.variables, "opt_state": host.opt_state},
                         dict(meta, step=int(host.step)))
        if mgr is last_mgr:
            last_saved.update(step=int(host.step), time=time.monotonic())

    def stop_or_save(state, meta, step):
        """At a step boundary: raise Interrupted on a pending signal (the except clause
        below saves), or save "last" when train.checkpoint_every_minutes have passed."""
        due = step != last_saved["step"] and checkpoint_due(
            time.monotonic(), last_saved["time"], t.checkpoint_every_minutes)
        signum, due = distributed.agree_max([stop.signum or 0, due])
        if signum:
            stop.signum = int(signum)
            raise KeyboardInterrupt
        if due:
            save(last_mgr, state, meta)

    start_time = time.time()
    step = int(state.step)
    bar = tqdm(total=total_steps, initial=step, unit="step",
               disable=not progress or jax.process_index() != 0, dynamic_ncols=True,
               desc=config.name)
    pending: list[dict[str, Any]] = []
    interval_start, interval_steps = time.time(), 0
    epoch = meta["epoch"]
    stop.deferring = True
    try:
        while epoch < t.epochs and step < total_steps:
            batches = TrainBatches(samplers, patches_per_shape=d.patches_per_shape,
                                   batch_size=t.batch_size, seed=t.seed, epoch=epoch,
                                   start_batch=meta["next_batch"], shards=d.batch_shards,
                                   rows=rows)
            with prefetch((device_batch(b) for b in batches), size=d.prefetch) as stream:
                for i, batch in enumerate(stream, start=meta["next_batch"]):
                    state, metrics = step_fn(state, distributed.to_global(batch, in_sharding,
                                                              t.batch_size))
                    step += 1
                    interval_steps += 1
                    meta = dict(meta, next_batch=i + 1)
                    pending.append(metrics)
                    if step % t.log_every_steps == 0 or step == total_steps:
                        record = _flush(pending, step, epoch, interval_start, interval_steps,
                                        t.batch_size)
                        pending, interval_start, interval_steps = [], time.time(), 0
                        _log(paths["metrics"], record)
                        bar.set_postfix(loss=f"{record['loss']:.4f}",
                                        normal=f"{record['normal']:.4f}",
                                        plane=f"{record['plane']:.4f}",
                                        pps=f"{record['patches_per_s']:.0f}", refresh=False)
                        if record["nonfinite"] > 0:
                            raise TrainingDiverged(
                                f"loss became NaN/inf at step {step} (epoch {epoch}); those "
                                f"updates were skipped and the last checkpoint in "
                                f"{paths['last']} is intact. Lower train.learning_rate or "
                                f"set train.grad_clip")
                    bar.update(1)
                    if step >= total_steps:
                        break
                    stop_or_save(state, meta, step)
            epoch_done = meta["next_batch"] >= batches.num_batches
            if epoch_done:
                epoch += 1
                meta = dict(meta, epoch=epoch, next_batch=0)
            finished = step >= total_steps or epoch >= t.epochs
            if finished or (epoch_done and epoch % t.checkpoint_every_epochs == 0):
                meta = _end_of_epoch(config, state, val_clouds, meta, epoch, step,
                                     best_mgr, save, paths, start_time)
                save(last_mgr, state, meta)
                if meta["val_history"] and distributed.is_main():
                    val = meta["val_history"][-1]["val_rmse"]
                    bar.write(f"epoch {epoch} (step {step}): validation RMSE {val:.2f} deg")
                if not finished:
                    stop_or_save(state, meta, step)  # a signal during validation or a save
    except KeyboardInterrupt:
        if stop.forced:  # a second signal: no waiting; the previous checkpoint stays
            raise
        signum = stop.signum or signal.SIGINT  # or a KeyboardInterrupt from elsewhere
        if last_saved["step"] != step:
            if distributed.is_main():
                bar.write(f"{signal.Signals(signum).name} at step {step}: saving a "
                          f"checkpoint to {paths['last']}")
            save(last_mgr, state, meta)
        raise Interrupted(signum, step, paths["last"]) from None
    finally:
        bar.close()
    history = meta["val_history"]
    return {"workdir": str(paths["root"]), "steps": step, "epochs": epoch,
            "wall_s": time.time() - start_time,
            "val_rmse": history[-1]["val_rmse"] if history else None,
            "best_val_rmse": meta["best_val_rmse"], "final_state": state}


def _flush(pending, step, epoch, interval_start, interval_steps, batch_size) -> dict[str, Any]:
    """Means of the pending step metrics (one host transfer per log interval)."""
    stacked = jax.device_get(pending)
    record = {k: float(np.mean([m[k] for m in stacked])) for k in stacked[0]}
    record["nonfinite"] = float(np.sum([m["nonfinite"] for m in stacked]))
    elapsed = max(time.time() - interval_start, 1e-9)
    record.update(step=step, epoch=epoch, patches_per_s=interval_steps * batch_size / elapsed)
    return record


def _end_of_epoch(config, state, val_clouds, meta, epoch, step, best_mgr, save, paths,
                  start_time) -> dict[str, Any]:
    """Validation RMSE, the best checkpoint, and an epoch line in the metrics log."""
    if not val_clouds:
        return meta
    model = Model(config, jax.device_get(state.variables))
    val = distributed.broadcast_float(
        validation_rmse(model, val_clouds, points_per_cloud=config.data.val_points_per_cloud))
    history = [*meta["val_history"], {"epochs_completed": epoch, "step": step, "val_rmse": val}]
    best = meta["best_val_rmse"]
    meta = dict(meta, val_history=history)
    if best is None or val < best:
        meta = dict(meta, best_val_rmse=val)
        save(best_mgr, state, meta)
    _log(paths["metrics"], {"epochs_completed": epoch, "step": step, "val_rmse": val,
                            "wall_s": time.time() - start_time})
    return meta
