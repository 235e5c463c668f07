"""Differentiable geometry in JAX: safe normalisation, quaternion rotations, and weighted
least-squares planes (the smallest eigenvector of a 3 x 3 covariance, with a gradient that
stays finite at repeated eigenvalues)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

# Below this squared length a vector is treated as zero (no division, no NaN gradient).
_TINY = 1e-12
# `smallest_eigenvector`'s gradient: eigenvalue gaps smaller than this fraction of the
# covariance's trace are softened (1/d becomes d / (d^2 + (eps tr C)^2)), so that repeated
# eigenvalues, where the eigenvector is not unique, give bounded gradients, not inf or NaN.
EIGEN_GAP_EPS = 1e-3


def safe_norm(x: jnp.ndarray, *, axis: int = -1, keepdims: bool = False) -> jnp.ndarray:
    """Euclidean norm whose gradient is 0 (not NaN) at the zero vector.

    Args:
      x: (..., D) array.
    Returns:
      (...) norms (or (..., 1) with keepdims).
    """
    sq = jnp.sum(jnp.square(x), axis=axis, keepdims=keepdims)
    positive = sq > _TINY
    # Double-where: the untaken branch must not see sqrt(0), whose gradient is infinite.
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)


def normalize(x: jnp.ndarray, *, axis: int = -1) -> jnp.ndarray:
    """Unit vectors along `axis`; a zero vector stays zero, with finite gradients.

    Args:
      x: (..., D) array.
    Returns:
      (..., D) array of unit (or zero) vectors.
    """
    sq = jnp.sum(jnp.square(x), axis=axis, keepdims=True)
    return x * jnp.where(sq > _TINY, jnp.reciprocal(jnp.sqrt(jnp.maximum(sq, _TINY))), 0.0)


def quaternion_to_matrix(q: jnp.ndarray) -> jnp.ndarray:
    """Rotation matrices of (not necessarily unit) quaternions (w, x, y, z).

    The quaternion is normalised first; the zero quaternion maps to the identity, so a
    degenerate transformer output cannot produce NaN.

    Args:
      q: (..., 4) quaternions, real part first.
    Returns:
      (..., 3, 3) rotation matrices R (orthonormal, det +1). A point p (row vector) is
      rotated as ``p @ R``, as PCPNet does.
    """
    sq = jnp.sum(jnp.square(q), axis=-1, keepdims=True)
    identity = jnp.array([1.0, 0.0, 0.0, 0.0], dtype=q.dtype)
    q = jnp.where(sq > _TINY, q * jnp.reciprocal(jnp.sqrt(jnp.maximum(sq, _TINY))), identity)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def angle_between_deg(a: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    """Unoriented angle in degrees between normals: arccos(|<a, b>|) after normalising.

    Args:
      a, b: (..., 3) vectors.
    Returns:
      (...) angles in [0, 90] degrees.
    """
    cos = jnp.abs(jnp.sum(normalize(a) * normalize(b), axis=-1))
    return jnp.degrees(jnp.arccos(jnp.clip(cos, 0.0, 1.0)))


def pca_frame(points: jnp.ndarray) -> jnp.ndarray:
    """Right-handed PCA frames of point sets, largest-variance axis first.

    Args:
      points: (..., K, 3) points.
    Returns:
      (..., 3, 3) rotations F whose columns are the covariance eigenvectors in decreasing
      eigenvalue order, so ``points @ F`` puts the smallest-variance (normal) direction on
      z. Not differentiated (eigenvectors of repeated eigenvalues have no stable gradient).
    """
    points = jax.lax.stop_gradient(points)
    centred = points - jnp.mean(points, axis=-2, keepdims=True)
    cov = jnp.einsum("...ki,...kj->...ij", centred, centred)
    _, vectors = jnp.linalg.eigh(cov)  # ascending eigenvalues
    frame = vectors[..., ::-1]
    flip = jnp.where(jnp.linalg.det(frame) < 0, -1.0, 1.0)
    return frame.at[..., :, 2].multiply(flip[..., None])


@functools.partial(jax.custom_vjp, nondiff_argnums=(1,))
def smallest_eigenvector(cov: jnp.ndarray, gap_eps: float = EIGEN_GAP_EPS) -> jnp.ndarray:
    """Unit eigenvector of the smallest eigenvalue of symmetric 3 x 3 matrices.

    Its sign is LAPACK's (arbitrary). The gradient is first-order perturbation theory,
    dv_0 = sum_{j>0} v_j (v_j^T dC v_0) / (l_0 - l_j), with each 1 / d softened to
    d / (d^2 + (gap_eps tr C)^2): equal to the exact gradient where the gaps are large
    against gap_eps tr C, bounded (not inf or NaN) where the two smallest eigenvalues
    meet (a line or a blob rather than a plane).

    Args:
      cov: (..., 3, 3) symmetric positive semi-definite matrices (only their lower
        triangle is read, as `jnp.linalg.eigh` does).
      gap_eps: the softening, a fraction of the trace (unitless).
    Returns:
      (..., 3) unit vectors.
    """
    return jnp.linalg.eigh(cov)[1][..., :, 0]


def _smallest_eigenvector_fwd(cov, gap_eps):
    values, vectors = jnp.linalg.eigh(cov)  # ascending
    return vectors[..., :, 0], (values, vectors, jnp.trace(cov, axis1=-2, axis2=-1))


def _smallest_eigenvector_bwd(gap_eps, residuals, g):
    values, vectors, trace = residuals
    gap = values[..., :1] - values  # (..., 3): l_0 - l_j, 0 for j = 0
    soft = jnp.square(gap_eps * trace)[..., None] + _TINY
    coeff = jnp.einsum("...ij,...i->...j", vectors, g) * gap / (jnp.square(gap) + soft)
    v0 = vectors[..., :, 0]
    grad = jnp.einsum("...j,...ij,...k->...ik", coeff, vectors, v0)  # sum_j c_j v_j v_0^T
    return (0.5 * (grad + jnp.swapaxes(grad, -1, -2)),)


smallest_eigenvector.defvjp(_smallest_eigenvector_fwd, _smallest_eigenvector_bwd)


def weighted_plane_normal(points: jnp.ndarray, weights: jnp.ndarray, *,
                          gap_eps: float = EIGEN_GAP_EPS) -> jnp.ndarray:
    """Normals of weighted least-squares planes (weighted PCA), differentiable in both inputs.

    The plane through the weighted centroid c = sum_k w_k p_k / sum_k w_k that minimises
    sum_k w_k <p_k - c, n>^2: n is the smallest eigenvector of the weighted covariance
    (`smallest_eigenvector`). Scaling all weights of a patch, repeating its points, or
    reordering them leaves n unchanged; equal weights give the PCA normal.

    Args:
      points: (..., K, 3) float32 points (any units; a patch in the unit ball here).
      weights: (..., K) non-negative weights (the classifier's probabilities).
      gap_eps: see `smallest_eigenvector`.
    Returns:
      (..., 3) unit normals, unoriented (sign arbitrary); the zero vector, with finite
      gradients, where the weighted points have no spread (all weights zero, or all
      points at one place: an isolated point's patch), so that callers can detect it.
    """
    weights = weights[..., None]
    total = jnp.sum(weights, axis=-2, keepdims=True) + _TINY
    centre = jnp.sum(weights * points, axis=-2, keepdims=True) / total
    centred = points - centre
    cov = jnp.einsum("...ki,...kj->...ij", weights * centred, centred) / total
    spread = jnp.trace(cov, axis1=-2, axis2=-1)[..., None]
    return jnp.where(spread > _TINY, smallest_eigenvector(cov, gap_eps), 0.0)
