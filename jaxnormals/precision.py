"""bfloat16 products with float32 accumulation, forward and backward: mixed-precision training.

    y = rounded_dot(x, kernel, dtype)   # operands rounded to dtype, float32 (..., W) out
    y = bf16_matmul(x, kernel)          # bf16 products with a bf16-laid-out gradient
    nn.Dense(width, dot_general=bf16_dot_general)   # the same inside a flax Dense

Both operands are rounded to bfloat16 and the products accumulate in float32, as JAX's
default precision for float32 matmuls on a TPU. Everything around the products (bias,
BatchNorm, activations, the parameters and the optimizer) stays float32.

Why a custom gradient: autodiff of ``dot(bf16, bf16, preferred_element_type=f32)`` gives
backward products on mixed or transposed operands, which XLA:CPU upcasts to float32 (its
bf16 kernels, on AMX, take only an untransposed (M, K) x (K, N)). Here the input gradient
is ``ct @ kernel^T`` with the small kernel transposed in memory first, so it runs on the
bf16 kernel; the kernel gradient ``x^T @ ct`` contracts over the M rows, which would need
the large (M, C) activation transposed in memory (slower on this machine than the product
it saves), so it stays a float32 product on the saved float32 input. Figures:
`bench/README.md`, "Mixed-precision training".
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp


def rounded_dot(x: jnp.ndarray, kernel: jnp.ndarray, dtype: Any) -> jnp.ndarray:
    """x (..., C) @ kernel (C, W) with both rounded to `dtype`, as a float32 (..., W).

    For bfloat16 this is also the fast product on the CPU: XLA's bf16 x bf16 -> bf16 dot
    is much slower than bf16 x bf16 -> f32 on the network's shapes (the figures:
    `bench/xla_cpu_flags.py`, `bench/README.md`, "Figures behind constants").
    """
    return jnp.dot(x.astype(dtype), kernel.astype(dtype), preferred_element_type=jnp.float32)


def _transposed_in_memory(a: jnp.ndarray) -> jnp.ndarray:
    """a.T of a 2-D array as a row-major copy. The barrier keeps XLA from folding the
    transpose back into the product's dimension numbers (which sends it to float32)."""
    return jax.lax.optimization_barrier(a.T.reshape(-1)).reshape(a.shape[1], a.shape[0])


@jax.custom_vjp
def bf16_matmul(x: jnp.ndarray, kernel: jnp.ndarray) -> jnp.ndarray:
    """x (..., C) @ kernel (C, W) on bfloat16-rounded operands, float32 result (..., W)."""
    return rounded_dot(x, kernel, jnp.bfloat16)


def _forward(x, kernel):
    return bf16_matmul(x, kernel), (x, kernel)


def _backward(residuals, ct):
    x, kernel = residuals
    flat_ct = ct.reshape(-1, ct.shape[-1])
    kernel_t = _transposed_in_memory(kernel.astype(jnp.bfloat16))  # (W, C)
    dx = rounded_dot(flat_ct, kernel_t, jnp.bfloat16)
    dkernel = jax.lax.dot_general(x.reshape(-1, x.shape[-1]).astype(jnp.float32),
                                  flat_ct.astype(jnp.float32), (((0,), (0,)), ((), ())))
    return dx.reshape(x.shape).astype(x.dtype), dkernel.astype(kernel.dtype)


bf16_matmul.defvjp(_forward, _backward)


def bf16_dot_general(lhs: jnp.ndarray, rhs: jnp.ndarray, dimension_numbers: Any,
                     precision: Any = None, preferred_element_type: Any = None) -> jnp.ndarray:
    """`bf16_matmul` with `lax.dot_general`'s signature, for ``nn.Dense(dot_general=...)``:
    only a Dense layer's contraction (lhs's last axis with rhs's first, no batch axes)."""
    del precision, preferred_element_type
    if tuple(map(tuple, dimension_numbers[0])) != ((lhs.ndim - 1,), (0,)) or any(
            dimension_numbers[1]) or rhs.ndim != 2:
        raise ValueError(f"bf16_dot_general takes a Dense layer's product, got "
                         f"{lhs.shape} x {rhs.shape} with {dimension_numbers}")
    return bf16_matmul(lhs, rhs)
