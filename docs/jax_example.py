"""The pure JAX path: a params pytree and patches in, normals out; jit- and vmap-able.

Run: python docs/jax_example.py   (uses the shipped weights; a random tiny model if absent)
"""

import jax
import jax.numpy as jnp
import numpy as np

from jaxnormals import nets
from jaxnormals.config import Config, ModelConfig
from jaxnormals.errors import CheckpointError
from jaxnormals.inference import load_default_model, random_model

try:
    model = load_default_model()          # or jaxnormals.inference.load_model("runs/cpu")
except CheckpointError:                   # no shipped weights: a random tiny model
    model = random_model(Config(model=ModelConfig(
        num_points=64, stn_point_widths=(16, 32), stn_fc_widths=(32,),
        point_widths_1=(16, 16), point_widths_2=(32, 64), classifier_widths=(32, 16),
        head_widths=(32,), gate_widths=(32,))))

variables = model.variables               # {"params": ..., "batch_stats": ...}, a pytree
cfg = model.config.model                  # static: scales S, points per patch K, widths


@jax.jit
def predict(variables, patches):
    """(B, S, K, 3) patches in the unit ball -> (B, 3) unit normals (sign arbitrary)."""
    normals, extras = nets.apply(variables, patches, config=cfg)
    return normals


# Patches of a unit sphere, cut on the host by the same sampler as training.
rng = np.random.default_rng(0)
points = rng.normal(size=(20_000, 3))
points /= np.linalg.norm(points, axis=1, keepdims=True)
sampler = model.sampler(points)          # a PatchSampler with the model's scales and K
centres = np.arange(64)
patches = sampler.patches(centres, rng)   # (64, S, K, 3) float32
normals = predict(variables, jnp.asarray(patches))
print("normals", normals.shape, "|n| =", float(jnp.linalg.norm(normals, axis=-1).mean()))

# vmap over a leading axis, e.g. several clouds' batches at once: (C, B, S, K, 3) -> (C, B, 3).
stacked = jnp.stack([patches[:32], patches[32:]])
batched = jax.vmap(predict, in_axes=(None, 0))(variables, stacked)
assert jnp.allclose(batched.reshape(-1, 3), normals, atol=1e-5)

# Angle to the true normal (the centre point itself, on a unit sphere), sign-invariant.
cos = jnp.abs(jnp.sum(normals * points[centres], axis=-1))
print(f"model {model.name}: mean unoriented angle error "
      f"{float(jnp.degrees(jnp.arccos(jnp.clip(cos, 0, 1))).mean()):.1f} deg")
