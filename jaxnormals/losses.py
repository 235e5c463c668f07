"""The loss terms and the multi-task loss of the paper, as one differentiable function.

Single scale:  L = L_normal + L_main.
Multi scale:   L = sum_s v_s L_normal^s + (1/S) sum_s L_main^s, with v per patch.
Both are `multitask_loss`: with S = 1 the gate weight is 1 and the two formulas agree. Its
`scale_weight` lambda adds lambda (1/S) sum_s L_normal^s (off by default), so that a scale
the gate rarely picks is still trained.
"""

from __future__ import annotations

from typing import Any

import chex
import jax.numpy as jnp
import optax

from jaxnormals.geometry import safe_norm


def _check(x: Any, shape: tuple, name: str) -> None:
    chex.assert_shape(x, shape, custom_message=f"argument {name!r} must have shape {shape}")
    chex.assert_type(x, float, custom_message=f"argument {name!r} must be a float array")


def normal_loss(pred: jnp.ndarray, true: jnp.ndarray, *, kind: str = "euclidean") -> jnp.ndarray:
    """Unoriented normal error per patch: n and -n are the same answer.

    Args:
      pred: (..., 3) predicted unit normals.
      true: (..., 3) ground-truth unit normals (same leading shape).
      kind: "euclidean", min(|n - t|, |n + t|) (the paper); or "squared",
        min(|n - t|^2, |n + t|^2) (PCPNet's default).
    Returns:
      (...) per-patch losses, >= 0 and 0 for a perfect (or flipped) prediction.
    """
    chex.assert_equal_shape([pred, true], custom_message="'pred' and 'true' must match")
    chex.assert_axis_dimension(pred, -1, 3)
    if kind == "euclidean":
        return jnp.minimum(safe_norm(pred - true), safe_norm(pred + true))
    if kind == "squared":
        return jnp.minimum(jnp.sum(jnp.square(pred - true), -1),
                           jnp.sum(jnp.square(pred + true), -1))
    raise ValueError(f"normal loss kind must be 'euclidean' or 'squared', got {kind!r}")


def plane_loss(logits: jnp.ndarray, labels: jnp.ndarray) -> jnp.ndarray:
    """LPFC main-plane binary cross-entropy, averaged over the patch points.

    Args:
      logits: (..., K) classifier logits (stable at any magnitude).
      labels: (..., K) targets in {0, 1}.
    Returns:
      (...) mean BCE per patch.
    """
    chex.assert_equal_shape([logits, labels],
                            custom_message="'logits' and 'labels' must have the same shape")
    return jnp.mean(optax.sigmoid_binary_cross_entropy(logits, labels), axis=-1)


def multitask_loss(extras: dict[str, jnp.ndarray], batch: Any, *, normal_kind: str = "euclidean",
                   plane_weight: float = 1.0, scale_weight: float = 0.0
                   ) -> tuple[jnp.ndarray, dict[str, jnp.ndarray]]:
    """The paper's multi-task loss over a batch.

    Args:
      extras: the model's extras: ``scale_normals`` (B, S, 3), ``point_logits``
        (B, S, K), ``scale_weights`` (B, S) (softmax, rows sum to 1), ``selected_scale`` (B,).
      batch: a PatchBatch-like object with ``normals`` (B, 3) and ``plane_labels`` (B, S, K).
      normal_kind: see `normal_loss`.
      plane_weight: weight of L_main; 0 drops the term (the LPFC ablation).
      scale_weight: weight of the scales' own normal losses, mean over scales, not weighted
        by the gate (0: the paper's loss).
    Returns:
      (loss, stats): the scalar loss and a dict of named scalar terms: ``loss``,
      ``normal`` (gate-weighted L_normal), ``per_scale`` (the scales' mean L_normal, even
      when not weighted in), ``plane`` (L_main, even when not weighted in),
      ``selected_normal`` (L_normal of the arg-max scale), ``plane_accuracy``.
    """
    scale_normals = extras["scale_normals"]
    b, s = scale_normals.shape[:2]
    logits, weights = extras["point_logits"], extras["scale_weights"]
    k = logits.shape[-1]
    _check(scale_normals, (b, s, 3), "extras['scale_normals']")
    _check(logits, (b, s, k), "extras['point_logits']")
    _check(weights, (b, s), "extras['scale_weights']")
    _check(batch.normals, (b, 3), "batch.normals")
    _check(batch.plane_labels, (b, s, k), "batch.plane_labels")

    target = jnp.broadcast_to(batch.normals[:, None, :], scale_normals.shape)
    per_scale = normal_loss(scale_normals, target, kind=normal_kind)  # (B, S)
    l_normal = jnp.mean(jnp.sum(weights * per_scale, axis=-1))
    l_plane = jnp.mean(plane_loss(logits, batch.plane_labels))  # mean over S = (1/S) sum_s
    selected = jnp.take_along_axis(per_scale, extras["selected_scale"][:, None], axis=1)

    l_scales = jnp.mean(per_scale)
    loss = l_normal
    if plane_weight > 0:
        loss = loss + plane_weight * l_plane
    if scale_weight > 0:
        loss = loss + scale_weight * l_scales
    accuracy = jnp.mean(((logits > 0) == (batch.plane_labels > 0.5)).astype(jnp.float32))
    stats = {"loss": loss, "normal": l_normal, "per_scale": l_scales, "plane": l_plane,
             "selected_normal": jnp.mean(selected), "plane_accuracy": accuracy}
    chex.assert_shape(loss, ())
    return loss, stats
