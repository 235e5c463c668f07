"""The train state and the jitted step: the optimizer, the pure step, its shardings, and
host batches moved to the devices.

    state = create_train_state(config, jax.random.key(0))
    step = make_train_step(config)                      # (state, batch) -> (state, metrics)

The step is one pure function, jitted once with the state donated; data parallelism is
`jit` with shardings over a 1-D device mesh (batch split on the "data" axis, parameters
replicated), so the same code runs on one CPU, on N devices, on a GPU, and across processes
started with `distributed.initialize` (each process samples and feeds only the rows of its
devices, `TrainBatches(rows=...)`; the step's gradient mean spans every process).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxnormals import nets
from jaxnormals.config import Config
from jaxnormals.distributed import batch_sharding, data_mesh, to_global  # noqa: F401 (re-exported)
from jaxnormals.losses import multitask_loss
from jaxnormals.sampling import PatchBatch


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
        frame_signs = None
        if t.frame_flips:  # a function of the seed and step alone, so a resumed run repeats it
            key = jax.random.fold_in(jax.random.key(t.seed), state.step)
            which = jax.random.randint(key, batch.patches.shape[:2], 0, len(nets.FRAME_FLIPS))
            frame_signs = jnp.asarray(nets.FRAME_FLIPS)[which]

        def loss_fn(params):
            _, extras = nets.apply({"params": params, "batch_stats": state.batch_stats},
                                   batch.patches, config=config.model, train=True,
                                   frame_signs=frame_signs)
            loss, stats = multitask_loss(extras, batch, normal_kind=t.normal_loss,
                                         plane_weight=t.plane_loss_weight,
                                         scale_weight=t.scale_loss_weight)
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
