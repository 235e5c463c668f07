"""Performance rewrites compute the same function: BatchNorm folded into Dense at inference.

The truth is the unfolded computation written out by hand in NumPy (Dense, then
BatchNorm with running statistics, then ReLU), and flax's own unfolded layers.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnormals import nets
from jaxnormals.config import ModelConfig
from jaxnormals.sampling import PatchBatch

TINY = ModelConfig(scales=(0.05,), num_points=32, stn_point_widths=(8, 16), stn_fc_widths=(16,),
                   point_widths_1=(8, 8), point_widths_2=(8, 16), classifier_widths=(16, 8),
                   head_widths=(16,), gate_widths=(16,))


def _random_stats(variables, seed):
    """Non-trivial BatchNorm running means (any sign) and variances (positive)."""
    rng = np.random.default_rng(seed)
    stats = jax.tree_util.tree_map_with_path(
        lambda path, x: jnp.asarray(
            rng.uniform(0.2, 3.0, x.shape) if path[-1].key == "var" else rng.normal(size=x.shape),
            x.dtype),
        variables["batch_stats"])
    params = jax.tree.map(lambda x: x + 0.1 * jnp.asarray(rng.normal(size=x.shape), x.dtype),
                          variables["params"])
    return {"params": params, "batch_stats": stats}


def _numpy_mlp(variables, x, n_layers, last_activation):
    p, s = variables["params"], variables["batch_stats"]
    for i in range(n_layers):
        d, bn, st = p[f"Dense_{i}"], p[f"BatchNorm_{i}"], s[f"BatchNorm_{i}"]
        x = x @ np.asarray(d["kernel"], np.float64) + np.asarray(d["bias"])
        x = ((x - np.asarray(st["mean"])) / np.sqrt(np.asarray(st["var"]) + 1e-5)
             * np.asarray(bn["scale"]) + np.asarray(bn["bias"]))
        if last_activation or i < n_layers - 1:
            x = np.maximum(x, 0)
    return x


@pytest.mark.parametrize("last_activation", [True, False])
def test_folded_shared_mlp_equals_unfolded(last_activation):
    x = jnp.asarray(np.random.default_rng(0).normal(size=(4, 32, 3)), jnp.float32)
    folded = nets.SharedMLP((16, 8, 24), last_activation=last_activation)
    plain = nets.SharedMLP((16, 8, 24), last_activation=last_activation, fold_batchnorm=False)
    variables = _random_stats(folded.init(jax.random.key(0), x, False), seed=1)
    got = jax.jit(lambda v, x: folded.apply(v, x, False))(variables, x)
    ref_flax = plain.apply(variables, x, False)
    ref_np = _numpy_mlp(variables, np.asarray(x, np.float64), 3, last_activation)
    np.testing.assert_allclose(np.asarray(got), ref_np, atol=1e-5, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(got), np.asarray(ref_flax), atol=1e-5, rtol=1e-5)
    # Train mode is untouched by the flag (batch statistics, same updates).
    (a, ua) = folded.apply(variables, x, True, mutable=["batch_stats"])
    (b, ub) = plain.apply(variables, x, True, mutable=["batch_stats"])
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    jax.tree.map(lambda u, v: np.testing.assert_array_equal(np.asarray(u), np.asarray(v)), ua, ub)


@pytest.mark.parametrize("last_activation", [True, False])
@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
def test_folded_pooled_layer_is_the_max_of_the_per_point_layer(last_activation, dtype):
    """In inference the pooled layer adds its bias and applies ReLU after the max over points
    (nets.SharedMLP): bit-identical to the max of the per-point layer's outputs."""
    x = jnp.asarray(np.random.default_rng(2).normal(size=(4, 32, 3)), jnp.float32)
    pooled = nets.SharedMLP((16, 24), dtype, last_activation=last_activation, pool_max=True)
    per_point = nets.SharedMLP((16, 24), dtype, last_activation=last_activation)
    variables = _random_stats(pooled.init(jax.random.key(0), x, False), seed=3)
    got = jax.jit(lambda v, x: pooled.apply(v, x, False))(variables, x)
    want = jnp.max(jax.jit(lambda v, x: per_point.apply(v, x, False))(variables, x), axis=-2)
    assert got.shape == (4, 24) and got.dtype == dtype
    np.testing.assert_array_equal(np.asarray(got, np.float32), np.asarray(want, np.float32))
    ref_np = _numpy_mlp(variables, np.asarray(x, np.float64), 2, last_activation).max(axis=-2)
    tolerance = 1e-5 if dtype == jnp.float32 else 0.05
    np.testing.assert_allclose(np.asarray(got, np.float32), ref_np, atol=tolerance, rtol=tolerance)


def test_folding_keeps_the_parameter_tree():
    x = jnp.zeros((2, 5, 3), jnp.float32)
    a = nets.SharedMLP((4, 6)).init(jax.random.key(0), x, False)
    b = nets.SharedMLP((4, 6), fold_batchnorm=False).init(jax.random.key(0), x, False)
    assert jax.tree.structure(a) == jax.tree.structure(b)
    assert sorted(a["params"]) == ["BatchNorm_0", "BatchNorm_1", "Dense_0", "Dense_1"]


def test_full_model_inference_matches_train_mode_on_its_own_statistics():
    """Eval with running stats set to one batch's statistics (momentum 0) = train mode.

    Train-mode BatchNorm normalises by the batch's mean and biased variance, so after one
    update with momentum 0 the running statistics are exactly those, and the folded eval
    path on the same batch must reproduce the train-mode outputs.
    """
    config = dataclasses.replace(TINY, bn_momentum=0.0)
    rng = np.random.default_rng(3)
    patches = rng.normal(size=(8, 1, config.num_points, 3)).astype(np.float32)
    patches /= np.linalg.norm(patches, axis=-1, keepdims=True).max(axis=-2, keepdims=True)
    variables = _random_stats(nets.init(jax.random.key(0), config), seed=4)
    train_normal, extras = nets.apply(variables, patches, config=config, train=True)
    # The running stats after one momentum-0 update are the batch statistics of every layer
    # (Flax's BatchNorm stores the biased variance), but each layer's input depended on the
    # previous layers' batch normalisation, which eval mode now reproduces exactly.
    updated = {"params": variables["params"], "batch_stats": extras["batch_stats"]}
    eval_normal, eval_extras = nets.apply(updated, patches, config=config)
    np.testing.assert_allclose(np.asarray(eval_normal), np.asarray(train_normal), atol=1e-4)
    np.testing.assert_allclose(np.asarray(eval_extras["point_logits"]),
                               np.asarray(extras["point_logits"]), atol=1e-4)


@pytest.mark.parametrize("chunk", [1, 3, 8, 64])
def test_chunked_inference_equals_one_pass(chunk):
    """nets.apply(chunk_size=C) = one pass, for every output, with a ragged last chunk."""
    config = dataclasses.replace(TINY, scales=(0.03, 0.05), pca_frame=True)
    variables = _random_stats(nets.init(jax.random.key(0), config), seed=5)
    patches = np.random.default_rng(6).normal(size=(10, 2, config.num_points, 3))
    patches = jnp.asarray(patches / 3, jnp.float32)
    whole = nets.apply(variables, patches, config=config)
    chunked = jax.jit(lambda v, p: nets.apply(v, p, config=config, chunk_size=chunk))(
        variables, patches)
    assert jax.tree.structure(whole) == jax.tree.structure(chunked)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(np.asarray(a), np.asarray(b),
                                                         atol=2e-5, rtol=1e-5), whole, chunked)
    assert chunked[0].shape == (10, 3)


def test_chunked_apply_refuses_train_mode():
    variables = nets.init(jax.random.key(0), TINY)
    patches = jnp.zeros((4, 1, TINY.num_points, 3))
    with pytest.raises(ValueError, match="chunk_size is for inference"):
        nets.apply(variables, patches, config=TINY, train=True, chunk_size=2)


def _negate_some_gammas(variables):
    """BatchNorm scales of both signs: the fused pooling then needs the min as well."""
    return jax.tree_util.tree_map_with_path(
        lambda path, x: x * jnp.where(jnp.arange(x.shape[-1]) % 3 == 0, -1.5, 1.0)
        if path[-1].key == "scale" else x, variables)


@pytest.mark.parametrize("relu", [True, False])
@pytest.mark.parametrize("duplicates", [False, True])
def test_fused_pooled_layer_equals_textbook_in_train_mode(relu, duplicates):
    """max-pooled Dense + BatchNorm(batch stats) [+ ReLU]: outputs, running statistics and
    gradients (parameters and input) equal the unfused flax layers. 11 patches: not a
    multiple of the chunk. Duplicated points tie at the max; their parameter gradient is
    the same however a tie is split."""
    rng = np.random.default_rng(7)
    x = rng.normal(size=(11, 40, 5)).astype(np.float32)
    if duplicates:
        x[:, 20:] = x[:, :20]
    x = jnp.asarray(x)
    fused = nets.SharedMLP((8, 16, 24), last_activation=relu, pool_max=True)
    plain = nets.SharedMLP((8, 16, 24), last_activation=relu, pool_max=True, fuse_pool=False)
    variables = _negate_some_gammas(_random_stats(fused.init(jax.random.key(0), x, False), 8))
    weights = jnp.asarray(rng.normal(size=(11, 24)), jnp.float32)

    def loss(params, x, module):
        y, updates = module.apply({"params": params, "batch_stats": variables["batch_stats"]},
                                  x, True, mutable=["batch_stats"])
        return jnp.sum(jnp.tanh(y) * weights), (y, updates)

    grad = jax.grad(loss, argnums=(0, 1), has_aux=True)
    (gp_f, gx_f), (y_f, u_f) = grad(variables["params"], x, fused)
    (gp_p, gx_p), (y_p, u_p) = grad(variables["params"], x, plain)
    assert y_f.shape == (11, 24)
    np.testing.assert_allclose(np.asarray(y_f), np.asarray(y_p), atol=1e-5, rtol=1e-5)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(np.asarray(a), np.asarray(b),
                                                         atol=1e-5, rtol=1e-5), u_f, u_p)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(np.asarray(a), np.asarray(b),
                                                         atol=1e-5, rtol=1e-4), gp_f, gp_p)
    if not duplicates:  # ties split differently between identical rows; their sum agrees
        np.testing.assert_allclose(np.asarray(gx_f), np.asarray(gx_p), atol=1e-5, rtol=1e-4)
    np.testing.assert_allclose(np.asarray(gx_f.sum(axis=1)), np.asarray(gx_p.sum(axis=1)),
                               atol=1e-4, rtol=1e-4)


# The default run keeps one variant; the other two take minutes to compile on 2 cores.
@pytest.mark.parametrize("extra", [
    pytest.param({}, marks=pytest.mark.slow),
    {"feature_transform": True, "plane_classifier": False},
    pytest.param({"pca_frame": True, "scales": (0.03, 0.05)}, marks=pytest.mark.slow)])
def test_fused_pooling_model_step_equals_textbook(extra):
    """The whole model's train-mode loss gradient with fused pooling = without."""
    from jaxnormals import losses

    base = dataclasses.replace(TINY, **extra)
    textbook = dataclasses.replace(base, fused_pooling=False)
    variables = _negate_some_gammas(_random_stats(nets.init(jax.random.key(0), base), seed=9))
    rng = np.random.default_rng(10)
    patches = rng.normal(size=(6, base.num_scales, base.num_points, 3)).astype(np.float32) / 3
    normals = rng.normal(size=(6, 3)).astype(np.float32)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    labels = (rng.random((6, base.num_scales, base.num_points)) < 0.5).astype(np.float32)

    def loss(params, config):
        normal, extras = nets.apply({"params": params, "batch_stats": variables["batch_stats"]},
                                    patches, config=config, train=True)
        batch = PatchBatch(patches=patches, normals=normals, plane_labels=labels)
        value, _ = losses.multitask_loss(extras, batch)
        return value, extras["batch_stats"]

    (l_f, s_f), g_f = jax.value_and_grad(loss, has_aux=True)(variables["params"], base)
    (l_t, s_t), g_t = jax.value_and_grad(loss, has_aux=True)(variables["params"], textbook)
    np.testing.assert_allclose(float(l_f), float(l_t), rtol=1e-5)

    def close(a, b):
        # float32 round-off (the variance from Cov(x) vs from z), amplified by train-mode
        # BatchNorm over 6 patches in the head: relative to each leaf's largest entry. (A
        # Dense bias before a BatchNorm has gradient 0: its entries are round-off, ~3e-6.)
        a, b = np.asarray(a), np.asarray(b)
        assert np.max(np.abs(a - b)) <= 3e-4 * np.max(np.abs(b)) + 1e-5

    jax.tree.map(close, g_f, g_t)
    jax.tree.map(close, s_f, s_t)


@pytest.mark.parametrize("chunk", [1, 3, 4, 16])
def test_extreme_over_points_and_its_gradient(chunk):
    """Values and vector-Jacobian products equal jnp.max / jnp.min of the full product."""
    from jaxnormals import pooling

    rng = np.random.default_rng(11)
    x = jnp.asarray(rng.normal(size=(7, 30, 5)), jnp.float32)
    kernel = jnp.asarray(rng.normal(size=(5, 9)), jnp.float32)
    take_max = jnp.asarray([True, False, True, True, False, False, True, False, True])
    g = jnp.asarray(rng.normal(size=(7, 9)), jnp.float32)

    def textbook(x, kernel):
        z = x @ kernel
        return jnp.where(take_max, z.max(axis=1), z.min(axis=1))

    got, vjp = jax.vjp(lambda x, k: pooling.extreme_over_points(x, k, take_max, chunk),
                       x, kernel)
    want, vjp_ref = jax.vjp(textbook, x, kernel)
    assert got.shape == (7, 9)
    for a, b in zip((got, *vjp(g)), (want, *vjp_ref(g)), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-5, rtol=1e-5)
