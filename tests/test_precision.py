"""Mixed-precision products: bf16 operands, float32 accumulation, forward and backward."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnormals.precision import bf16_dot_general, bf16_matmul


def _rounded(a):
    return np.asarray(jnp.asarray(a).astype(jnp.bfloat16).astype(jnp.float32), np.float64)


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
    np.testing.assert_allclose(y, _rounded(x) @ _rounded(kernel), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(dx, _rounded(ct) @ _rounded(kernel).T, rtol=1e-5, atol=1e-5)
    want_dk = np.einsum("bkc,bkw->cw", np.asarray(x, np.float64), np.asarray(ct, np.float64))
    np.testing.assert_allclose(dkernel, want_dk, rtol=1e-5, atol=1e-4)


def test_close_to_float32_within_bf16_rounding(operands):
    x, kernel, ct = operands
    y, vjp = jax.vjp(bf16_matmul, x, kernel)
    y32, vjp32 = jax.vjp(jnp.matmul, x, kernel)
    for got, want in zip((y, *vjp(ct)), (y32, *vjp32(ct)), strict=True):
        relative = np.linalg.norm(got - want) / np.linalg.norm(want)
        assert relative < 1e-2  # bf16 has an 8-bit significand: ~0.3% per product


def test_inside_a_flax_dense_layer(operands):
    x, _, _ = operands
    dense = nn.Dense(16, dot_general=bf16_dot_general)
    variables = dense.init(jax.random.key(0), x)
    y = dense.apply(variables, x)
    p = variables["params"]
    np.testing.assert_allclose(y, _rounded(x) @ _rounded(p["kernel"]) + np.asarray(p["bias"]),
                               rtol=1e-5, atol=1e-5)


def test_refuses_what_is_not_a_dense_contraction():
    a, b = jnp.ones((4, 5)), jnp.ones((4, 6))
    with pytest.raises(ValueError, match="Dense layer"):
        bf16_dot_general(a, b, (((0,), (0,)), ((), ())))
