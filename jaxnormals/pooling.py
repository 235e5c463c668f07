"""Max pooling over a patch's points fused with the layer before it, and chunked maps.

`max_min_over_points(x, kernel)` is max_k and min_k of x_k @ kernel computed a few patches at
a time (the (chunk, K, W) product stays in cache and the (B, K, W) one is never formed), with
a custom gradient: d(max_k z_k) reaches only the arg-max row, so the backward pass gathers
and scatters 2 W rows per patch instead of multiplying two (B K, W) matrices. The network's
train-mode pooled layers (`nets._pooled_dense_bn_train`) are built on it; `chunked` also
runs inference in cache-sized chunks (`nets.apply(chunk_size=...)`).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

# Patches per step of the fused pooled layer's loop: on the 2-core CPU, 4 ran the forward of
# the paper's 128 -> 1024 layer 1.2x faster than 8 (its (4, 500, 1024) block is 8 MB).
POOL_CHUNK = 4


def blocks(chunk: int, *arrays) -> list[jnp.ndarray]:
    """Each (B, ...) array as (ceil(B / chunk), chunk, ...) blocks, zero-padded at the end."""
    pad = -arrays[0].shape[0] % chunk
    return [jnp.pad(a, ((0, pad),) + ((0, 0),) * (a.ndim - 1)).reshape(-1, chunk, *a.shape[1:])
            for a in arrays]


def chunked(fn, chunk: int, *arrays):
    """lax.map of fn over `chunk`-row blocks of arrays; per-row results un-blocked to (B, ...)."""
    batch = arrays[0].shape[0]
    out = jax.lax.map(lambda xs: fn(*xs), blocks(chunk, *arrays))
    return jax.tree.map(lambda a: a.reshape(-1, *a.shape[2:])[:batch], out)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def max_min_over_points(x: jnp.ndarray, kernel: jnp.ndarray, chunk: int):
    """(max_k, min_k) of x @ kernel for x (B, K, C), kernel (C, W): two (B, W) arrays."""
    zmax, zmin, _, _ = _max_min_and_args(x, kernel, chunk)
    return zmax, zmin


def _max_min_and_args(x, kernel, chunk):
    def block(xb):
        z = xb @ kernel
        zmax, zmin = z.max(1), z.min(1)
        # First index of the extreme, as a plain min-reduction: XLA:CPU's variadic
        # argmax/argmin reductions are several times slower than the matmul itself.
        rows = jnp.arange(z.shape[1], dtype=jnp.int32)[None, :, None]
        first = lambda hit: jnp.min(jnp.where(hit, rows, z.shape[1]), axis=1)  # noqa: E731
        return zmax, zmin, first(z == zmax[:, None]), first(z == zmin[:, None])

    return chunked(block, chunk, x)


def _max_min_fwd(x, kernel, chunk):
    zmax, zmin, imax, imin = _max_min_and_args(x, kernel, chunk)
    return (zmax, zmin), (x, kernel, imax, imin)


def _max_min_bwd(chunk, residuals, grads):
    """Only the arg-max / arg-min row of each (patch, channel) receives gradient: dW gathers
    those rows of x, dx scatter-adds g w_j into them; no (B, K, W) array is formed."""
    del chunk
    x, kernel, imax, imin = residuals
    batch, k, c = x.shape
    flat_x = x.reshape(batch * k, c)
    offsets = (jnp.arange(batch, dtype=jnp.int32) * k)[:, None]
    rows = jnp.concatenate([imax + offsets, imin + offsets], axis=1).reshape(-1)  # (B*2W,)
    g = jnp.concatenate(grads, axis=1).astype(x.dtype)  # (B, 2W)
    picked = jnp.take(flat_x, rows, axis=0).reshape(batch, -1, c)  # (B, 2W, C)
    dkernel = jnp.einsum("bjc,bj->cj", picked, g)
    dkernel = dkernel[:, :kernel.shape[1]] + dkernel[:, kernel.shape[1]:]
    updates = (g[:, :, None] * jnp.concatenate([kernel.T, kernel.T])[None]).reshape(-1, c)
    dx = jnp.zeros_like(flat_x).at[rows].add(updates).reshape(x.shape)
    return dx, dkernel.astype(kernel.dtype)


max_min_over_points.defvjp(_max_min_fwd, _max_min_bwd)
