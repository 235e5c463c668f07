"""The multi-task loss: symmetries, exact values, gradients and shape checks."""

import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from jaxnormals import nets
from jaxnormals.losses import multitask_loss, normal_loss, plane_loss
from tests.conftest import tiny_model_config


def _unit(rng, *shape):
    v = rng.normal(size=(*shape, 3))
    return (v / np.linalg.norm(v, axis=-1, keepdims=True)).astype(np.float32)


@pytest.mark.parametrize("kind", ["euclidean", "squared"])
def test_normal_loss_sign_symmetry_and_zero(kind):
    rng = np.random.default_rng(0)
    pred, true = _unit(rng, 50), _unit(rng, 50)
    np.testing.assert_allclose(normal_loss(pred, true, kind=kind),
                               normal_loss(-pred, true, kind=kind), atol=1e-6)
    np.testing.assert_allclose(normal_loss(pred, true, kind=kind),
                               normal_loss(pred, -true, kind=kind), atol=1e-6)
    np.testing.assert_allclose(normal_loss(true, true, kind=kind), 0.0, atol=1e-7)
    np.testing.assert_allclose(normal_loss(-true, true, kind=kind), 0.0, atol=1e-7)


def test_normal_loss_value_by_hand():
    # 90 degrees apart: |n - t| = |n + t| = sqrt(2).
    loss = normal_loss(jnp.array([[1.0, 0, 0]]), jnp.array([[0, 1.0, 0]]))
    np.testing.assert_allclose(loss, [np.sqrt(2)], rtol=1e-6)
    # 60 degrees: |n - t| = 2 sin(30) = 1, squared = 1.
    t = jnp.array([[np.cos(np.pi / 3), np.sin(np.pi / 3), 0.0]])
    np.testing.assert_allclose(normal_loss(jnp.array([[1.0, 0, 0]]), t, kind="squared"), [1.0],
                               rtol=1e-6)


def test_gradients_match_finite_differences():
    rng = np.random.default_rng(1)
    pred = jnp.asarray(_unit(rng, 4).astype(np.float64) * 0.7)
    true = jnp.asarray(_unit(rng, 4).astype(np.float64))
    with jax.enable_x64(True):
        check_grads(lambda p: jnp.sum(normal_loss(p, true)), (pred,), order=1, modes=["rev"])
        check_grads(lambda p: jnp.sum(normal_loss(p, true, kind="squared")), (pred,), order=2)
        logits = jnp.asarray(rng.normal(size=(3, 7)) * 3)
        labels = jnp.asarray((rng.random((3, 7)) < 0.5).astype(np.float64))
        check_grads(lambda x: jnp.sum(plane_loss(x, labels)), (logits,), order=2)


def test_bce_value_and_saturation():
    logits = jnp.array([[0.0, 2.0, -1e4, 1e4]])
    labels = jnp.array([[1.0, 0.0, 0.0, 0.0]])
    expected = np.mean([np.log(2), np.log1p(np.exp(2.0)), 0.0, 1e4])
    np.testing.assert_allclose(plane_loss(logits, labels), [expected], rtol=1e-5)
    grad = jax.grad(lambda x: jnp.sum(plane_loss(x, labels)))(logits)
    assert np.all(np.isfinite(grad))


def test_multiscale_formula_by_hand():
    rng = np.random.default_rng(2)
    b, s, k = 4, 3, 5
    scale_normals = _unit(rng, b, s)
    weights = jax.nn.softmax(jnp.asarray(rng.normal(size=(b, s)).astype(np.float32)))
    logits = rng.normal(size=(b, s, k)).astype(np.float32)
    labels = (rng.random((b, s, k)) < 0.5).astype(np.float32)
    normals = _unit(rng, b)
    extras = {"scale_normals": jnp.asarray(scale_normals), "point_logits": jnp.asarray(logits),
              "scale_weights": weights, "selected_scale": jnp.argmax(weights, axis=1)}
    batch = types.SimpleNamespace(normals=jnp.asarray(normals), plane_labels=jnp.asarray(labels))
    loss, stats = multitask_loss(extras, batch)

    w = np.asarray(weights)
    ln = np.minimum(np.linalg.norm(scale_normals - normals[:, None], axis=-1),
                    np.linalg.norm(scale_normals + normals[:, None], axis=-1))
    p = 1 / (1 + np.exp(-logits))
    bce = -(labels * np.log(p) + (1 - labels) * np.log(1 - p))
    expected = np.mean(np.sum(w * ln, 1)) + np.mean(np.sum(bce.mean(-1), 1) / s)
    np.testing.assert_allclose(loss, expected, rtol=1e-5)
    np.testing.assert_allclose(stats["normal"] + stats["plane"], expected, rtol=1e-5)
    loss0, stats0 = multitask_loss(extras, batch, plane_weight=0.0)
    np.testing.assert_allclose(loss0, stats0["normal"], rtol=1e-6)
    assert set(stats) >= {"loss", "normal", "plane", "selected_normal", "plane_accuracy"}
    # The scales' own losses, not weighted by the gate, added with their weight.
    np.testing.assert_allclose(stats["per_scale"], np.mean(ln), rtol=1e-5)
    loss_s, _ = multitask_loss(extras, batch, scale_weight=0.5)
    np.testing.assert_allclose(loss_s, expected + 0.5 * np.mean(ln), rtol=1e-5)


def test_shape_errors_name_the_argument():
    extras = {"scale_normals": jnp.zeros((4, 1, 3)), "point_logits": jnp.zeros((4, 1, 8)),
              "scale_weights": jnp.ones((4, 1)), "selected_scale": jnp.zeros(4, jnp.int32)}
    bad = types.SimpleNamespace(normals=jnp.zeros((4, 2)), plane_labels=jnp.zeros((4, 1, 8)))
    with pytest.raises(AssertionError, match="batch.normals"):
        multitask_loss(extras, bad)
    bad = types.SimpleNamespace(normals=jnp.zeros((4, 3)), plane_labels=jnp.zeros((4, 8)))
    with pytest.raises(AssertionError, match="plane_labels"):
        multitask_loss(extras, bad)


def test_finite_gradients_on_degenerate_patch():
    """All points at the centre: the whole model + loss still has finite gradients."""
    config = tiny_model_config()
    variables = nets.init(jax.random.key(0), config)
    patches = jnp.zeros((4, 1, config.num_points, 3))
    batch = types.SimpleNamespace(normals=jnp.tile(jnp.array([[0.0, 0, 1]]), (4, 1)),
                                  plane_labels=jnp.ones((4, 1, config.num_points)))

    def loss_fn(params):
        _, extras = nets.apply({"params": params, "batch_stats": variables["batch_stats"]},
                               patches, config=config, train=True)
        return multitask_loss(extras, batch)[0]

    loss, grads = jax.jit(jax.value_and_grad(loss_fn))(variables["params"])
    assert np.isfinite(loss)
    assert all(np.all(np.isfinite(g)) for g in jax.tree.leaves(grads))


def test_plane_loss_is_exact_and_has_finite_gradients_at_extreme_logits():
    """BCE from logits +-1e30 to 0 against float64 by hand: each float32 term is within a
    few roundings (2^-24 relative) of its value, hence so is their mean (rtol 1e-5); the
    gradient (sigmoid(x) - y) / 8 likewise (atol 1e-6 on values <= 1/8)."""
    logits = jnp.array([[-1e30, -1e4, -30.0, 0.0, 30.0, 1e4, 1e30, 1e30]], jnp.float32)
    labels = jnp.array([[0.0, 1.0, 0.0, 1.0, 1.0, 0.0, 1.0, 0.0]], jnp.float32)
    loss = plane_loss(logits, labels)
    # Hand-computed BCE: log(1 + exp(-x)) for label 1, log(1 + exp(x)) for label 0.
    x, y = np.asarray(logits, np.float64), np.asarray(labels, np.float64)
    truth = np.mean(np.logaddexp(0, -x) * y + np.logaddexp(0, x) * (1 - y))
    np.testing.assert_allclose(float(loss[0]), truth, rtol=1e-5)
    g = jax.grad(lambda z: jnp.sum(plane_loss(z, labels)))(logits)
    assert all(np.isfinite(g).ravel())
    sigmoid = 0.5 * (1 + np.tanh(x / 2))
    np.testing.assert_allclose(g, (sigmoid - y) / x.shape[-1], atol=1e-6)


def test_normal_loss_gradient_is_finite_at_a_perfect_or_flipped_prediction():
    t = jnp.array([[0.0, 0.6, 0.8], [1.0, 0.0, 0.0]], jnp.float32)
    for pred in (t, -t, jnp.zeros_like(t)):
        for kind in ("euclidean", "squared"):
            g = jax.grad(lambda p, kind=kind: jnp.sum(normal_loss(p, t, kind=kind)))(pred)
            assert np.isfinite(g).all(), kind
