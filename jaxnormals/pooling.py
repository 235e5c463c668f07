"""Max pooling over a patch's points fused with the layer before it, and chunked maps.

`extreme_over_points(x, kernel, take_max)` is max_k (or, per channel, min_k) of x_k @ kernel
computed a few patches at a time (the (chunk, K, W) product stays in cache and the (B, K, W)
one is never formed), with a custom gradient: d(max_k z_k) reaches only the arg-max row, so
the backward pass gathers and scatters W rows per patch instead of multiplying two (B K, W)
matrices. The network's train-mode pooled layers (`nets._pooled_dense_bn_train`) are built
on it; `chunked` also runs inference in cache-sized chunks (`nets.apply(chunk_size=...)`).
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxnormals import precision

# Patches per step of the fused pooled layer's loop: a (4, 500, 1024) float32 block is 8 MB,
# which stays in cache where 8 patches do not (the figure: bench/README.md).
POOL_CHUNK = 4


def _blocks(chunk: int, *arrays) -> list[jnp.ndarray]:
    """Each (B, ...) array as (ceil(B / chunk), chunk, ...) blocks, zero-padded at the end."""
    pad = -arrays[0].shape[0] % chunk
    return [jnp.pad(a, ((0, pad),) + ((0, 0),) * (a.ndim - 1)).reshape(-1, chunk, *a.shape[1:])
            for a in arrays]


def chunked(fn, chunk: int, *arrays):
    """lax.map of fn over `chunk`-row blocks of arrays; per-row results un-blocked to (B, ...)."""
    batch = arrays[0].shape[0]
    out = jax.lax.map(lambda xs: fn(*xs), _blocks(chunk, *arrays))
    return jax.tree.map(lambda a: a.reshape(-1, *a.shape[2:])[:batch], out)


@functools.partial(jax.custom_vjp, nondiff_argnums=(3, 4))
def extreme_over_points(x: jnp.ndarray, kernel: jnp.ndarray, take_max: jnp.ndarray,
                        chunk: int, product_dtype: Any = jnp.float32) -> jnp.ndarray:
    """max_k (where take_max) or min_k (elsewhere) of x @ kernel: x (B, K, C), kernel (C, W),
    take_max (W,) bool (not differentiated) -> (B, W) float32. The product's operands are
    rounded to `product_dtype` (bfloat16: bf16 x bf16 -> float32); the gradient is x's dtype."""
    return _extreme_and_rows(x, kernel, take_max, chunk, product_dtype)[0]


def _extreme_and_rows(x, kernel, take_max, chunk, product_dtype):
    kernel = kernel.astype(product_dtype)

    def block(xb):
        z = precision.rounded_dot(xb, kernel, product_dtype)
        extreme = jnp.where(take_max, z.max(1), z.min(1))
        # The first row holding it, as a plain min-reduction: XLA:CPU's variadic
        # argmax/argmin reductions are several times slower than the matmul itself.
        rows = jnp.arange(z.shape[1], dtype=jnp.int32)[None, :, None]
        first = jnp.min(jnp.where(z == extreme[:, None], rows, z.shape[1]), axis=1)
        return extreme, first

    return chunked(block, chunk, x)


def _extreme_fwd(x, kernel, take_max, chunk, product_dtype):
    extreme, rows = _extreme_and_rows(x, kernel, take_max, chunk, product_dtype)
    return extreme, (x, kernel, take_max, rows)


def _extreme_bwd(chunk, product_dtype, residuals, grad):
    """Only the extreme row of each (patch, channel) receives gradient: dW gathers those rows
    of x, dx scatter-adds g w_j into them; no (B, K, W) array is formed."""
    del chunk, product_dtype
    x, kernel, take_max, rows = residuals
    batch, k, c = x.shape
    flat_x = x.reshape(batch * k, c)
    flat_rows = (rows + (jnp.arange(batch, dtype=jnp.int32) * k)[:, None]).reshape(-1)
    g = grad.astype(x.dtype)  # (B, W)
    picked = jnp.take(flat_x, flat_rows, axis=0).reshape(batch, -1, c)  # (B, W, C)
    dkernel = jnp.einsum("bjc,bj->cj", picked, g)
    updates = (g[:, :, None] * kernel.T[None]).reshape(-1, c)
    dx = jnp.zeros_like(flat_x).at[flat_rows].add(updates).reshape(x.shape)
    return dx, dkernel.astype(kernel.dtype), np.zeros(take_max.shape, jax.dtypes.float0)


extreme_over_points.defvjp(_extreme_fwd, _extreme_bwd)
