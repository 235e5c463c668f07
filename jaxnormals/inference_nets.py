"""The network's inference-only speed paths: the same function as `nets`, computed faster.

`nets` holds the model; this module holds what only prediction uses, each path tested equal
to the model (tests/test_nets.py, tests/test_perf_equivalence.py):

- folded BatchNorm: each Dense + BatchNorm (running statistics) as one affine map
  (`folded_affine`, `folded_dense_bn`), the max-pooled layer's bias and ReLU after the max
  (`folded_pooled_dense_bn`), and the LPFC classifier's first layer as two folded products
  (`folded_classifier_input`); `nets.SharedMLP` and `nets.PlaneClassifier` call them in
  inference;
- distinct points: under the knn rule with K_s < K a patch of scale s is its first K_s points
  tiled, so subnetwork s runs on those alone (`apply_distinct`);
- chunks: a batch run a few patches at a time inside one `lax.map` (`in_chunks`).

`apply_inference` is `nets.apply` in inference mode: it picks among these paths.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import chex
import jax
import jax.numpy as jnp

from jaxnormals import pooling
from jaxnormals.config import ModelConfig
from jaxnormals.geometry import normalize
from jaxnormals.precision import rounded_dot

__all__ = ["apply_distinct", "apply_in_frames", "apply_inference", "check_distinct",
           "folded_affine", "folded_classifier_input", "folded_dense_bn", "folded_pooled_dense_bn",
           "in_chunks"]

# flax.linen.BatchNorm's default epsilon, which the folded maps reproduce.
BATCHNORM_EPSILON = 1e-5

Variables = dict[str, Any]


def folded_affine(variables: Any, i: int) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Dense_i then BatchNorm_i (running statistics) of `nets.SharedMLP`'s variables as one
    affine map (kernel (C, W), bias (W,)), float32: BN(xW + b) = x (W s) + (b - mean) s + beta
    with s = gamma / sqrt(var + eps)."""
    dense = variables["params"][f"Dense_{i}"]
    bn_params = variables["params"][f"BatchNorm_{i}"]
    stats = variables["batch_stats"][f"BatchNorm_{i}"]
    scale = bn_params["scale"] * jax.lax.rsqrt(stats["var"] + BATCHNORM_EPSILON)
    return dense["kernel"] * scale, (dense["bias"] - stats["mean"]) * scale + bn_params["bias"]


def folded_dense_bn(x: jnp.ndarray, variables: Any, i: int, dtype: Any) -> jnp.ndarray:
    """Dense_i then BatchNorm_i (running statistics) as one affine map: (..., C) -> (..., W).

    The product takes `dtype` inputs and accumulates and adds the bias in float32
    (`rounded_dot`), then rounds to `dtype`.
    """
    kernel, bias = folded_affine(variables, i)
    return (rounded_dot(x, kernel, dtype) + bias).astype(dtype)


def folded_pooled_dense_bn(x: jnp.ndarray, variables: Any, i: int, dtype: Any, *,
                           relu: bool) -> jnp.ndarray:
    """max_k [ReLU](BN(x_k W + b)) for x (B, K, C) -> (B, W), in `dtype`.

    max_k (x_k W + b) = max_k (x_k W) + b, and ReLU and rounding commute with the max (all
    monotone): they act on the (B, W) maximum instead of on the (B, K, W) products
    (bit-identical to the per-point layer followed by the max).
    """
    kernel, bias = folded_affine(variables, i)
    x = jnp.max(rounded_dot(x, kernel, dtype), axis=-2) + bias
    return (jax.nn.relu(x) if relu else x).astype(dtype)


def folded_classifier_input(variables: Any, point_feats: jnp.ndarray,
                            global_feat: jnp.ndarray, dtype: Any) -> jnp.ndarray:
    """`nets.PlaneClassifier`'s first layer in inference: ReLU(BN(point_in(p) + global_in(g)))
    with BatchNorm's running statistics folded into both products.

    Args:
      variables: the classifier's variables (``point_in``, ``global_in``, ``BatchNorm_0``).
      point_feats: (B, K, C1) per-point features.
      global_feat: (B, C2) global features.
      dtype: the compute dtype.
    Returns:
      (B, K, W) activations in `dtype`.
    """
    p, stats = variables["params"], variables["batch_stats"]["BatchNorm_0"]
    scale = p["BatchNorm_0"]["scale"] * jax.lax.rsqrt(stats["var"] + BATCHNORM_EPSILON)
    shift = (p["point_in"]["bias"] - stats["mean"]) * scale + p["BatchNorm_0"]["bias"]
    per_patch = rounded_dot(global_feat, p["global_in"]["kernel"] * scale, dtype) + shift
    h = rounded_dot(point_feats, p["point_in"]["kernel"] * scale, dtype) + per_patch[..., None, :]
    return jax.nn.relu(h).astype(dtype)


def check_distinct(distinct_points: Sequence[int] | None,
                   config: ModelConfig) -> tuple[int, ...] | None:
    """`distinct_points` as a tuple, or None when every scale uses all K points.

    Raises:
      ValueError: not one divisor of K per scale.
    """
    if distinct_points is None:
        return None
    distinct = tuple(int(d) for d in distinct_points)
    k = config.num_points
    if len(distinct) != config.num_scales or any(d < 1 or k % d for d in distinct):
        raise ValueError(f"distinct_points must give one divisor of K = {k} per scale "
                         f"({config.num_scales}), got {distinct_points}")
    return None if all(d == k for d in distinct) else distinct


def in_chunks(fn: Callable[..., Any], chunk: int | None, *arrays: jnp.ndarray):
    """fn(*arrays), or over chunks of `chunk` rows of them (zero-padded at the end) in a
    lax.map."""
    if chunk is None or chunk >= arrays[0].shape[0]:
        return fn(*arrays)
    if chunk < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk}")
    return pooling.chunked(fn, int(chunk), *arrays)


def _subnetworks(variables: Variables, config: ModelConfig):
    """(scale_net, gate) for the stacked variables of `nets.NormalEstimator`, in inference:
    scale_net(s, x, signs) is subnetwork s on (B, D, 3) points with (B, 3) frame signs (its
    `nets.SingleScaleNet` outputs), gate(g) the (B, S) logits of (B, S * F) global features.
    The stacked parameters are sliced per scale: the vmap of the module needs one K."""
    from jaxnormals import nets  # nets imports this module

    params, stats = variables["params"], variables.get("batch_stats", {})

    def scale_variables(s: int) -> Variables:
        return {name: jax.tree.map(lambda x: x[s], tree["scales"])
                for name, tree in (("params", params), ("batch_stats", stats)) if "scales" in tree}

    gate_variables = {name: tree["gate"] for name, tree in (("params", params),
                                                            ("batch_stats", stats))
                      if "gate" in tree}

    def scale_net(s: int, x: jnp.ndarray, signs: jnp.ndarray) -> dict[str, jnp.ndarray]:
        return nets.SingleScaleNet(config).apply(scale_variables(s), x, False, signs)

    def gate(global_feats: jnp.ndarray) -> jnp.ndarray:
        return nets.ScaleGate(config).apply(gate_variables, global_feats, False)

    return scale_net, gate


def _on_distinct(scale_net, s: int, x: jnp.ndarray, d: int, k: int,
                 signs: jnp.ndarray) -> dict[str, jnp.ndarray]:
    """Subnetwork s on the first d of the (B, K, 3) points x, its point logits tiled to K."""
    out = scale_net(s, x[:, :d], signs)
    out["point_logits"] = jnp.tile(out["point_logits"], (1, k // d))
    return out


def _stacked(outs: Sequence[dict[str, jnp.ndarray]]) -> dict[str, jnp.ndarray]:
    return {name: jnp.stack([o[name] for o in outs], axis=1) for name in outs[0]}


def apply_distinct(variables: Variables, patches: jnp.ndarray, config: ModelConfig,
                   distinct: tuple[int, ...], chunk_size: int | None,
                   frame_signs: jnp.ndarray):
    """Inference with subnetwork s on the first distinct[s] points of its (B, S, K, 3)
    patches. Returns `nets.apply`'s ((B, 3) normals, extras)."""
    from jaxnormals import nets  # nets imports this module

    scale_net, gate = _subnetworks(variables, config)
    k = config.num_points

    def run(x: jnp.ndarray, signs: jnp.ndarray):
        outs = [_on_distinct(scale_net, s, x[:, s], d, k, signs[:, s])
                for s, d in enumerate(distinct)]
        return nets.select_scale(_stacked(outs), config, gate)

    normal, extras = in_chunks(run, chunk_size, patches, frame_signs)
    chex.assert_shape(normal, (patches.shape[0], 3))
    return normal, extras


def apply_in_frames(variables: Variables, patches: jnp.ndarray, config: ModelConfig,
                    distinct: tuple[int, ...] | None, chunk_size: int | None,
                    frames_per_scale: tuple[int, ...]):
    """Inference averaged over PCA frames scale by scale (`nets.apply_over_frames`).

    Subnetwork s runs in the first frames_per_scale[s] of `nets.FRAME_FLIPS` (1: the
    solver's frame alone; 4: all four), on its distinct[s] points (all K when None). Frame
    f's normal is the one the gate picks from the scales' features in frame f (a scale with
    one frame: its solver's frame); the normals are sign-aligned with frame 0's and
    averaged, as are the gate's weights and the point logits. Returns ((B, 3) normals,
    extras with ``scale_weights`` (B, S), ``selected_scale`` (B,), ``point_logits``
    (B, S, K)).
    """
    from jaxnormals import nets  # nets imports this module

    scale_net, gate = _subnetworks(variables, config)
    k = config.num_points
    distinct = (k,) * config.num_scales if distinct is None else distinct
    if len(frames_per_scale) != config.num_scales or any(
            n not in (1, len(nets.FRAME_FLIPS)) for n in frames_per_scale):
        raise ValueError(f"frames_per_scale must give 1 or {len(nets.FRAME_FLIPS)} per scale "
                         f"({config.num_scales}), got {frames_per_scale}")
    flips = jnp.asarray(nets.FRAME_FLIPS)

    def run(x: jnp.ndarray):
        per_scale = [[_on_distinct(scale_net, s, x[:, s], d, k,
                                   jnp.broadcast_to(flips[f], (x.shape[0], 3)))
                      for f in range(frames_per_scale[s])]
                     for s, d in enumerate(distinct)]
        normals, weights, logits = [], [], []
        for f in range(max(frames_per_scale)):
            out = _stacked([frames[min(f, len(frames) - 1)] for frames in per_scale])
            normal, extras = nets.select_scale(out, config, gate)
            if normals:
                normal = jnp.where(jnp.sum(normal * normals[0], -1, keepdims=True) < 0,
                                   -normal, normal)
            normals.append(normal)
            weights.append(extras["scale_weights"])
            logits.append(extras["point_logits"])
        weight = jnp.mean(jnp.stack(weights), axis=0)
        return normalize(jnp.sum(jnp.stack(normals), axis=0)), {
            "scale_weights": weight,
            "selected_scale": jnp.argmax(weight, axis=-1).astype(jnp.int32),
            "point_logits": jnp.mean(jnp.stack(logits), axis=0)}

    normal, extras = in_chunks(run, chunk_size, patches)
    chex.assert_shape(normal, (patches.shape[0], 3))
    return normal, extras


def apply_inference(variables: Variables, patches: jnp.ndarray, *, config: ModelConfig,
                    chunk_size: int | None = None,
                    distinct_points: Sequence[int] | None = None,
                    frame_signs: jnp.ndarray | None = None):
    """`nets.apply` in inference mode (see there for the arguments): the model on every
    patch point, or each subnetwork on its distinct points; in chunks when asked."""
    from jaxnormals import nets  # nets imports this module

    if frame_signs is None:
        frame_signs = jnp.ones(patches.shape[:2] + (3,), jnp.float32)
    distinct = check_distinct(distinct_points, config)
    if distinct is not None:
        return apply_distinct(variables, patches, config, distinct, chunk_size, frame_signs)
    model = nets.build(config)
    normal, extras = in_chunks(lambda x, f: model.apply(variables, x, False, f), chunk_size,
                               patches, frame_signs)
    chex.assert_shape(normal, (patches.shape[0], 3))
    return normal, extras
