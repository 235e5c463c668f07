"""Geometry against SciPy's Rotation and analytic identities."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jaxnormals.geometry import (
    angle_between_deg,
    normalize,
    quaternion_to_matrix,
    safe_norm,
    smallest_eigenvector,
    weighted_plane_normal,
)


def test_quaternion_matches_scipy_and_is_a_rotation():
    q = np.random.default_rng(0).normal(size=(100, 4)).astype(np.float32) * 3
    mats = np.asarray(jax.jit(quaternion_to_matrix)(q))
    expected = Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix()  # SciPy is scalar-last
    np.testing.assert_allclose(mats, expected, atol=1e-5)
    eye = np.broadcast_to(np.eye(3), mats.shape)
    np.testing.assert_allclose(mats @ np.swapaxes(mats, 1, 2), eye, atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(mats), 1.0, atol=1e-5)


def test_identity_and_zero_quaternion():
    np.testing.assert_allclose(quaternion_to_matrix(jnp.array([1.0, 0, 0, 0])), np.eye(3))
    np.testing.assert_allclose(quaternion_to_matrix(jnp.zeros(4)), np.eye(3))
    grad = jax.grad(lambda q: jnp.sum(quaternion_to_matrix(q)))(jnp.zeros(4))
    assert np.all(np.isfinite(grad))


def test_normalize_safe_at_zero():
    v = jnp.array([[3.0, 4.0, 0.0], [0.0, 0.0, 0.0]])
    np.testing.assert_allclose(normalize(v), [[0.6, 0.8, 0.0], [0, 0, 0]], atol=1e-7)
    np.testing.assert_allclose(safe_norm(v), [5.0, 0.0])
    for fn in (normalize, safe_norm):
        g = jax.grad(lambda x, fn=fn: jnp.sum(fn(x)))(v)
        assert np.all(np.isfinite(g))


def test_angle_is_unoriented():
    a = jnp.array([[1.0, 0, 0], [1.0, 0, 0]])
    b = jnp.array([[-2.0, 0, 0], [1.0, 1.0, 0]])
    np.testing.assert_allclose(angle_between_deg(a, b), [0.0, 45.0], atol=1e-4)


def _finite_tree(tree) -> bool:
    return all(bool(jnp.isfinite(x).all()) for x in jax.tree.leaves(tree))


def test_quaternion_to_matrix_is_safe_at_zero_and_saturation():
    """Finite values and gradients from |q| = 0 to 1e30; a rotation throughout (float32
    entries of a normalised quaternion's matrix: a few roundings, 2^-24 each, from
    orthonormal; atol 1e-5 leaves a wide margin), the true one while |q|^2 does not
    underflow or overflow."""
    w = jnp.asarray(np.random.default_rng(0).normal(size=(3, 3)), jnp.float32)
    direction = jnp.array([0.5, -1.0, 2.0, 0.25], jnp.float32)
    f = lambda q: jnp.sum(quaternion_to_matrix(q) * w)  # noqa: E731
    for scale in (0.0, 1e-30, 1e-7, 1.0, 1e4, 1e15, 1e30):
        q = scale * direction
        r = quaternion_to_matrix(q)
        assert _finite_tree(r) and _finite_tree(jax.grad(f)(q)), scale
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-5)
        np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-5)
        if 1e-5 < scale < 1e18:  # no overflow of |q|^2 in float32: the true rotation
            np.testing.assert_allclose(r, quaternion_to_matrix(direction), atol=1e-5)
    np.testing.assert_allclose(quaternion_to_matrix(jnp.zeros(4)), np.eye(3))


def test_normalize_is_safe_at_zero_and_saturation():
    x = jnp.array([[0.0, 0.0, 0.0], [1e-30, 0.0, 0.0], [3.0, -4.0, 0.0], [1e4, 2e4, -1e4],
                   [1e15, 0.0, 1e15]], jnp.float32)
    y = normalize(x)
    np.testing.assert_array_equal(y[0], 0.0)
    np.testing.assert_allclose(np.linalg.norm(y[2:], axis=1), 1.0, atol=1e-6)
    np.testing.assert_allclose(y[2], [0.6, -0.8, 0.0], atol=1e-6)
    g = jax.grad(lambda x: jnp.sum(normalize(x) * jnp.arange(3.0)))(x)
    assert _finite_tree(g)
    np.testing.assert_array_equal(g[0], 0.0)  # a zero vector has zero (not NaN) gradient
    g = jax.grad(lambda x: jnp.sum(safe_norm(x)))(x)
    assert _finite_tree(g)


def _unoriented_close(a, b, atol):
    """|<a, b>| = 1 row by row (unit vectors equal up to sign)."""
    np.testing.assert_allclose(np.abs(np.sum(np.asarray(a) * np.asarray(b), -1)), 1.0,
                               atol=atol)


def _patches(rng, batch=6, points=40):
    """Anisotropic random patches (a noisy tilted slab), float64, and random weights."""
    pts = rng.normal(size=(batch, points, 3)) * np.array([1.0, 0.6, 0.05])
    pts = pts @ Rotation.random(batch, random_state=1).as_matrix()
    return pts, rng.uniform(0.05, 1.0, size=(batch, points))


def test_smallest_eigenvector_matches_numpy_and_the_weighted_plane_its_definition():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(50, 3, 3)).astype(np.float32)
    cov = a @ np.swapaxes(a, 1, 2)
    _unoriented_close(jax.jit(smallest_eigenvector)(cov), np.linalg.eigh(cov)[1][..., 0], 1e-4)
    pts, w = _patches(rng)
    centre = np.sum(w[..., None] * pts, 1, keepdims=True) / np.sum(w, 1)[:, None, None]
    c = pts - centre
    expected = np.linalg.eigh(np.einsum("bk,bki,bkj->bij", w, c, c))[1][..., 0]
    fit = jax.jit(weighted_plane_normal)(pts.astype(np.float32), w.astype(np.float32))
    _unoriented_close(fit, expected, 1e-5)
    # Equal weights: the PCA normal.
    pca = np.linalg.eigh(np.einsum("bki,bkj->bij", pts - pts.mean(1, keepdims=True),
                                   pts - pts.mean(1, keepdims=True)))[1][..., 0]
    _unoriented_close(weighted_plane_normal(pts, np.ones_like(w)), pca, 1e-6)


def test_weighted_plane_picks_the_weighted_plane_and_keeps_its_invariances():
    rng = np.random.default_rng(1)
    # Two planes through the origin: z = 0 and x = 0; weights 1 on the first, 0 on the second.
    ab = rng.uniform(-1, 1, size=(2, 30, 2))
    first = np.stack([ab[0, :, 0], ab[0, :, 1], np.zeros(30)], -1)
    second = np.stack([np.zeros(30), ab[1, :, 0], ab[1, :, 1]], -1)
    pts = np.concatenate([first, second])[None]
    w = np.concatenate([np.ones(30), np.zeros(30)])[None]
    _unoriented_close(weighted_plane_normal(pts, w), [[0.0, 0.0, 1.0]], 1e-6)
    _unoriented_close(weighted_plane_normal(pts, 1.0 - w), [[1.0, 0.0, 0.0]], 1e-6)
    # Weight scale, point order, repeated points, rotations and translations.
    pts, w = _patches(rng)
    n = np.asarray(weighted_plane_normal(pts, w))
    perm = rng.permutation(pts.shape[1])
    _unoriented_close(weighted_plane_normal(pts, 7.5 * w), n, 1e-6)
    _unoriented_close(weighted_plane_normal(pts[:, perm], w[:, perm]), n, 1e-6)
    _unoriented_close(weighted_plane_normal(np.tile(pts, (1, 4, 1)), np.tile(w, 4)), n, 1e-6)
    rot = Rotation.random(random_state=3).as_matrix()
    _unoriented_close(weighted_plane_normal(pts @ rot + 5.0, w), n @ rot, 1e-6)


@pytest.mark.parametrize("gap_eps,rtol", [(0.0, 1e-6), (1e-3, 1e-3)])
def test_weighted_plane_gradient_matches_finite_differences(gap_eps, rtol):
    rng = np.random.default_rng(2)
    pts, w = _patches(rng, batch=2, points=12)
    target = rng.normal(size=3)

    def loss(p, weights):  # sign-invariant, as the normal loss is
        n = weighted_plane_normal(p, weights, gap_eps=gap_eps)
        return jnp.sum(jnp.square(n @ target))

    with jax.enable_x64(True):
        p64, w64 = jnp.asarray(pts, jnp.float64), jnp.asarray(w, jnp.float64)
        grads = jax.grad(loss, argnums=(0, 1))(p64, w64)
        for x, grad, arg in ((p64, grads[0], 0), (w64, grads[1], 1)):
            numeric = np.zeros(x.shape)
            for idx in np.ndindex(x.shape):
                step = np.zeros(x.shape)
                step[idx] = 1e-6
                args = [p64, w64]
                args[arg] = x + step
                up = loss(*args)
                args[arg] = x - step
                numeric[idx] = (up - loss(*args)) / 2e-6
            scale = np.abs(numeric).max()
            np.testing.assert_allclose(grad, numeric, atol=rtol * scale)


def test_gradient_is_finite_at_repeated_eigenvalues():
    g = jnp.array([1.0, 2.0, 3.0])
    # The textbook eigh gradient divides by the zero gap here.
    eigh_grad = jax.grad(lambda c: jnp.linalg.eigh(c)[1][:, 0] @ g)(jnp.eye(3))
    assert not np.all(np.isfinite(eigh_grad))
    for cov in (jnp.eye(3), jnp.diag(jnp.array([1.0, 1.0, 2.0]))):
        grad = jax.grad(lambda c: smallest_eigenvector(c) @ g)(cov)
        assert np.all(np.isfinite(grad))
    # A patch on a line (two equal small eigenvalues) and a degenerate one (all points at
    # the centre: the zero vector, detectable as an isolated point is) keep finite gradients.
    line = jnp.stack([jnp.linspace(-1, 1, 20), jnp.zeros(20), jnp.zeros(20)], -1)
    for pts in (line, jnp.zeros((20, 3))):
        grads = jax.grad(lambda p, w: jnp.sum(weighted_plane_normal(p, w) @ g),
                         argnums=(0, 1))(pts, jnp.full(20, 0.5))
        assert all(np.all(np.isfinite(x)) for x in grads)
    np.testing.assert_array_equal(weighted_plane_normal(jnp.zeros((20, 3)), jnp.ones(20)), 0.0)
    np.testing.assert_array_equal(weighted_plane_normal(line, jnp.zeros(20)), 0.0)
