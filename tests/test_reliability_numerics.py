"""Numerical safety: degenerate clouds through the sampler and the networks, scale
invariance, and NaN-free values and gradients at zero and saturation.

The model is an untrained `inference.random_model` of configs/tiny.py (K = 64, one scale):
its normals are arbitrary but must be finite unit vectors, and -- since radii are
fractions of the bounding-box diagonal -- must not change when the cloud is scaled and
translated (with the same seed the same random patch subsets are drawn).
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial import cKDTree

from jaxnormals import config as config_lib
from jaxnormals import geometry, inference, losses, predict
from jaxnormals.errors import InputError
from jaxnormals.sampling import PatchSampler

ROOT = Path(__file__).resolve().parents[1]
BATCH = 32  # one compiled batch size for every prediction in this file


@pytest.fixture(scope="module")
def model():
    config = config_lib.load_preset(ROOT / "configs" / "tiny.py")
    return inference.random_model(config, seed=3)


def plane_cloud(n: int, seed: int = 0) -> np.ndarray:
    """(n, 3) float64 points on a tilted noisy plane in the unit cube."""
    rng = np.random.default_rng(seed)
    uv = rng.uniform(-1, 1, (n, 2))
    return np.stack([uv[:, 0], uv[:, 1], 0.3 * uv[:, 0] - 0.2 * uv[:, 1]
                     + 0.01 * rng.normal(size=n)], axis=1)


def sphere_cloud(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(n, 3))
    return p / np.linalg.norm(p, axis=1, keepdims=True)


def isolated(points: np.ndarray, scale: float) -> np.ndarray:
    """(N,) bool: the points whose patch ball (radius scale * bbox diagonal) holds only them."""
    radius = scale * np.linalg.norm(points.max(axis=0) - points.min(axis=0))
    counts = cKDTree(points).query_ball_point(points, radius, return_length=True)
    return counts == 1


def assert_unit_except_isolated(normals: np.ndarray, points: np.ndarray, scale: float) -> None:
    """Finite normals, unit everywhere but at isolated points, which get zero (the known
    predict bug, see test_isolated_point_gets_a_unit_normal)."""
    assert normals.shape == points.shape and np.isfinite(normals).all()
    length = np.linalg.norm(normals, axis=1)
    lonely = isolated(points, scale)
    np.testing.assert_allclose(length[~lonely], 1.0, atol=1e-5)
    assert ((np.abs(length[lonely] - 1) < 1e-5) | (length[lonely] == 0)).all()


def assert_unit(normals: np.ndarray, count: int) -> None:
    assert normals.shape == (count, 3)
    assert np.isfinite(normals).all(), "NaN/inf normals"
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-5)


DEGENERATE = {
    "all_equal": lambda: np.ones((50, 3)),
    "collinear": lambda: np.outer(np.linspace(0, 1, 40), [1.0, 2.0, 3.0]),
    "two_points": lambda: np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]]),
    "smaller_than_a_patch": lambda: plane_cloud(10),
    "scale_1e6": lambda: 1e6 * plane_cloud(300),
    "scale_1e-6": lambda: 1e-6 * plane_cloud(300),
    "far_outlier": lambda: np.concatenate([plane_cloud(300), [[1e6, -1e6, 1e6]]]),
}


@pytest.mark.parametrize("case", list(DEGENERATE))
def test_degenerate_clouds_give_unit_normals_or_a_clear_error(model, case):
    points = DEGENERATE[case]()
    n = points.shape[0]
    mc = model.config.model
    # The sampler: patches are finite and inside the unit ball, or an InputError.
    try:
        sampler = PatchSampler(points, scales=mc.scales, num_points=mc.num_points, name=case)
    except InputError as exc:
        assert case == "all_equal" and "zero extent" in str(exc)
    else:
        patches = sampler.patches(np.arange(n), np.random.default_rng(0))
        assert patches.shape == (n, 1, mc.num_points, 3) and np.isfinite(patches).all()
        assert (np.linalg.norm(patches, axis=-1) <= 1 + 1e-5).all()
    # The networks through both entry points.
    try:
        pred = inference.predict(model, points, batch_size=BATCH, name=case)
    except InputError as exc:
        assert case in ("all_equal", "two_points"), exc
        if case == "two_points":
            assert "at least 3 points" in str(exc)
    else:
        assert np.isfinite(pred.scale_weights).all()
        assert_unit_except_isolated(pred.normals, points, mc.scales[0])
    try:
        normals = predict.estimate_normals(points, model=model, batch_size=BATCH)
    except InputError as exc:
        assert case in ("all_equal", "collinear", "two_points"), exc
    else:
        assert_unit(normals, n)


def test_isolated_point_gets_a_unit_normal(model):
    for case in ("far_outlier", "smaller_than_a_patch"):
        points = DEGENERATE[case]()
        assert isolated(points, model.config.model.scales[0]).any()
        pred = inference.predict(model, points, batch_size=BATCH)
        assert_unit(pred.normals, points.shape[0])
    # Two points span no plane: a clear error, not a made-up normal.
    with pytest.raises(InputError, match="at least 3 points"):
        inference.predict(model, DEGENERATE["two_points"](), batch_size=BATCH)


@pytest.mark.parametrize("cloud", [plane_cloud, sphere_cloud])
def test_scaled_and_translated_cloud_gives_the_same_normals(model, cloud):
    points = cloud(400, seed=1)
    moved = 1000.0 * points + np.array([123.0, -4567.0, 89.0])
    lonely = isolated(points, model.config.model.scales[0])
    np.testing.assert_array_equal(lonely, isolated(moved, model.config.model.scales[0]))
    for fn in (lambda p: inference.predict(model, p, batch_size=BATCH, seed=5).normals,
               lambda p: predict.estimate_normals(p, model=model, batch_size=BATCH, seed=5)):
        a, b = fn(points), fn(moved)
        assert_unit(a[~lonely], int((~lonely).sum()))
        np.testing.assert_array_equal(np.linalg.norm(a, axis=1) == 0,
                                      np.linalg.norm(b, axis=1) == 0)
        cos = np.abs(np.sum(a * b, axis=1))[np.linalg.norm(a, axis=1) > 0]
        assert cos.min() > 1 - 1e-4, f"normals moved by {np.degrees(np.arccos(cos.min())):.3f} deg"


# --- values and gradients at zero and saturation -------------------------------------


def _finite_tree(tree) -> bool:
    return all(bool(jnp.isfinite(x).all()) for x in jax.tree.leaves(tree))


def test_quaternion_to_matrix_is_safe_at_zero_and_saturation():
    w = jnp.asarray(np.random.default_rng(0).normal(size=(3, 3)), jnp.float32)
    direction = jnp.array([0.5, -1.0, 2.0, 0.25], jnp.float32)
    f = lambda q: jnp.sum(geometry.quaternion_to_matrix(q) * w)  # noqa: E731
    for scale in (0.0, 1e-30, 1e-7, 1.0, 1e4, 1e15, 1e30):
        q = scale * direction
        r = geometry.quaternion_to_matrix(q)
        assert _finite_tree(r) and _finite_tree(jax.grad(f)(q)), scale
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-5)
        np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-5)
        if 1e-5 < scale < 1e18:  # no overflow of |q|^2 in float32: the true rotation
            np.testing.assert_allclose(r, geometry.quaternion_to_matrix(direction), atol=1e-5)
    np.testing.assert_allclose(geometry.quaternion_to_matrix(jnp.zeros(4)), np.eye(3))


def test_normalize_is_safe_at_zero_and_saturation():
    x = jnp.array([[0.0, 0.0, 0.0], [1e-30, 0.0, 0.0], [3.0, -4.0, 0.0], [1e4, 2e4, -1e4],
                   [1e15, 0.0, 1e15]], jnp.float32)
    y = geometry.normalize(x)
    np.testing.assert_array_equal(y[0], 0.0)
    np.testing.assert_allclose(np.linalg.norm(y[2:], axis=1), 1.0, atol=1e-6)
    np.testing.assert_allclose(y[2], [0.6, -0.8, 0.0], atol=1e-6)
    g = jax.grad(lambda x: jnp.sum(geometry.normalize(x) * jnp.arange(3.0)))(x)
    assert _finite_tree(g)
    np.testing.assert_array_equal(g[0], 0.0)  # a zero vector has zero (not NaN) gradient
    g = jax.grad(lambda x: jnp.sum(geometry.safe_norm(x)))(x)
    assert _finite_tree(g)


def test_plane_loss_is_exact_and_has_finite_gradients_at_extreme_logits():
    logits = jnp.array([[-1e30, -1e4, -30.0, 0.0, 30.0, 1e4, 1e30, 1e30]], jnp.float32)
    labels = jnp.array([[0.0, 1.0, 0.0, 1.0, 1.0, 0.0, 1.0, 0.0]], jnp.float32)
    loss = losses.plane_loss(logits, labels)
    # Hand-computed BCE: log(1 + exp(-x)) for label 1, log(1 + exp(x)) for label 0.
    x, y = np.asarray(logits, np.float64), np.asarray(labels, np.float64)
    truth = np.mean(np.logaddexp(0, -x) * y + np.logaddexp(0, x) * (1 - y))
    np.testing.assert_allclose(float(loss[0]), truth, rtol=1e-5)
    g = jax.grad(lambda z: jnp.sum(losses.plane_loss(z, labels)))(logits)
    assert _finite_tree(g)
    sigmoid = 0.5 * (1 + np.tanh(x / 2))
    np.testing.assert_allclose(g, (sigmoid - y) / x.shape[-1], atol=1e-6)


def test_normal_loss_gradient_is_finite_at_a_perfect_or_flipped_prediction():
    t = jnp.array([[0.0, 0.6, 0.8], [1.0, 0.0, 0.0]], jnp.float32)
    for pred in (t, -t, jnp.zeros_like(t)):
        for kind in ("euclidean", "squared"):
            g = jax.grad(lambda p, kind=kind: jnp.sum(losses.normal_loss(p, t, kind=kind)))(pred)
            assert _finite_tree(g), kind
