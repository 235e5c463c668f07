"""Mixed-precision products: bf16 operands, float32 accumulation, forward and backward."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnormals.precision import bf16_dot_general, bf16_matmul

U32 = 2.0**-24  # float32's unit roundoff


def _rounded(a):
    return np.asarray(jnp.asarray(a).astype(jnp.bfloat16).astype(jnp.float32), np.float64)


def _assert_float32_sum_of(got, a, b, *, extra=0.0):
    """`got` (float32) is a @ b (float64 operands, each product exact in float32) summed in
    float32 in any order: within n u sum_k |a_k b_k| of the exact value (n terms, Higham's
    gamma_n bound; it holds whatever the order, blocking or FMAs), plus `extra`."""
    n = a.shape[-1]
    exact = a @ b
    bound = 1.01 * n * U32 * (np.abs(a) @ np.abs(b)) + extra
    assert np.all(np.abs(np.asarray(got, np.float64) - exact) <= bound)


@pytest.fixture
def operands():
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(3, 40, 24)), jnp.float32)
    kernel = jnp.asarray(rng.normal(size=(24, 16)), jnp.float32)
    ct = jnp.asarray(rng.normal(size=(3, 40, 16)), jnp.float32)
    return x, kernel, ct


def test_value_and_gradients_are_the_bf16_rounded_products(operands):
    """y = x~ k~, dx = ct~ k~^T (both operands rounded), dk = x^T ct in float32."""
    x, kernel, ct = operands
    y, vjp = jax.vjp(bf16_matmul, x, kernel)
    dx, dkernel = vjp(ct)
    assert (y.dtype, dx.dtype, dkernel.dtype) == (jnp.float32,) * 3
    assert (y.shape, dx.shape, dkernel.shape) == ((3, 40, 16), x.shape, kernel.shape)
    # bf16 x bf16 products have 16-bit significands, exact in float32: only the sums round.
    _assert_float32_sum_of(y, _rounded(x), _rounded(kernel))
    _assert_float32_sum_of(dx, _rounded(ct), _rounded(kernel).T)
    # dk in float32: each product rounds once too (u |x ct|), then the 120-term sum.
    xs = np.asarray(x, np.float64).reshape(-1, x.shape[-1]).T
    cts = np.asarray(ct, np.float64).reshape(-1, ct.shape[-1])
    _assert_float32_sum_of(dkernel, xs, cts, extra=U32 * (np.abs(xs) @ np.abs(cts)))
    # ... and the bound is tight enough to tell the rounded operands from the exact ones.
    assert np.abs(np.asarray(y, np.float64) - np.asarray(x, np.float64) @ kernel).max() > (
        1.01 * x.shape[-1] * U32 * (np.abs(_rounded(x)) @ np.abs(_rounded(kernel)))).max()


def test_close_to_float32_within_bf16_rounding(operands):
    x, kernel, ct = operands
    y, vjp = jax.vjp(bf16_matmul, x, kernel)
    y32, vjp32 = jax.vjp(jnp.matmul, x, kernel)
    for got, want in zip((y, *vjp(ct)), (y32, *vjp32(ct)), strict=True):
        relative = np.linalg.norm(got - want) / np.linalg.norm(want)
        # bf16 keeps 8 significant bits (rounding 2^-9 = 0.2% per operand): ~0.3% per
        # product, ~0.4% over these fixed operands' sums; float32 accumulation moves that
        # by ~1e-6 on any machine, far inside the bound.
        assert relative < 1e-2


def test_inside_a_flax_dense_layer(operands):
    x, _, _ = operands
    dense = nn.Dense(16, dot_general=bf16_dot_general)
    variables = dense.init(jax.random.key(0), x)
    y = dense.apply(variables, x)
    p = variables["params"]
    # The bf16 product, then the bias added in float32: one more rounding, u |y|.
    product = _rounded(x) @ _rounded(p["kernel"])
    _assert_float32_sum_of(np.asarray(y, np.float64) - np.asarray(p["bias"]), _rounded(x),
                           _rounded(p["kernel"]),
                           extra=2 * U32 * np.abs(product + np.asarray(p["bias"])))


def test_refuses_what_is_not_a_dense_contraction():
    a, b = jnp.ones((4, 5)), jnp.ones((4, 6))
    with pytest.raises(ValueError, match="Dense layer"):
        bf16_dot_general(a, b, (((0,), (0,)), ((), ())))
