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
- chunks: a batch run a few patches at a time inside one `lax.map` (`in_chunks`);
- PCA frames: subnetworks run in the four right-handed frames of their patches and the
  picked normals averaged (`apply_in_frames`, behind `nets.apply_over_frames`), on every
  patch or only where the gate gives the framed scales weight (the others skip the work);
  a knn scale also at other neighbour counts, cut from the largest scale's patch
  (`nearest_views`).

`apply_inference` is `nets.apply` in inference mode: it picks among these paths.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import Any

import chex
import jax
import jax.numpy as jnp

from jaxnormals import pooling
from jaxnormals.config import ModelConfig, check_view_counts
from jaxnormals.geometry import normalize
from jaxnormals.precision import rounded_dot

__all__ = ["apply_distinct", "apply_in_frames", "apply_inference", "check_distinct",
           "folded_affine", "folded_classifier_input", "folded_dense_bn", "folded_pooled_dense_bn",
           "in_chunks", "nearest_views"]

# The sizes, as fractions of the batch, that apply_in_frames cuts its passing patches to
# (`_on_passing`): each size is one compiled branch; a small one saves the later frames'
# work where few patches pass, and blocks of a few patches instead run slower than the
# whole batch (bench/README.md, "Figures behind constants").
FRAME_BUCKETS = (1 / 16, 1 / 4, 1.0)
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


def _on_passing(fn, passes: jnp.ndarray, x: jnp.ndarray, first: dict[str, jnp.ndarray],
                normal: jnp.ndarray):
    """fn(x, first, normal) on the rows where `passes` (B,) holds, zeros elsewhere.

    The passing rows are moved to the front (a stable sort) and fn runs on the first
    `size` rows, the smallest of FRAME_BUCKETS (times B) that holds them (`lax.switch`
    over one branch per size; none when no row passes); its rows are put back in place.
    fn returns arrays with B leading; rows it did not run on are zero. Under `vmap` the
    switch runs every branch: the same result, without the saving.
    """
    batch = x.shape[0]
    sizes = sorted({max(1, round(batch * share)) for share in FRAME_BUCKETS} | {batch})
    order = jnp.argsort(~passes, stable=True)
    inputs = jax.tree.map(lambda a: a[order], (x, first, normal))
    shapes = jax.eval_shape(fn, *inputs)

    def run_on(size: int):
        def branch(inputs):
            out = fn(*jax.tree.map(lambda a: a[:size], inputs))
            return jax.tree.map(
                lambda a: jnp.pad(a, ((0, batch - size),) + ((0, 0),) * (a.ndim - 1)), out)
        return branch

    def none(inputs):
        return jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)

    count = jnp.sum(passes)
    which = jnp.where(count == 0, 0, 1 + jnp.searchsorted(jnp.asarray(sizes), count))
    out = jax.lax.switch(which, [none] + [run_on(size) for size in sizes], inputs)
    inverse = jnp.argsort(order)
    return jax.tree.map(lambda a: a[inverse], out)


def nearest_views(patch: jnp.ndarray, counts: Sequence[int]) -> list[jnp.ndarray]:
    """Knn patches of fewer neighbours cut from a larger one: for each count c, the c points
    of `patch` nearest its centre (the origin), divided by the distance to the c-th of them
    (an all-zero view stays zero), as the sampler's knn rule cuts them from the cloud.

    Args:
      patch: (B, K, 3) every one of a centre's K nearest points (any order), relative to it.
      counts: view sizes, each in [1, K].
    Returns:
      [(B, c, 3) for c in counts], nearest first.
    """
    chex.assert_rank(patch, 3)
    if not counts or any(not 1 <= c <= patch.shape[1] for c in counts):
        raise ValueError(f"view counts must be in 1..{patch.shape[1]}, got {tuple(counts)}")
    negated, nearest = jax.lax.top_k(-jnp.linalg.norm(patch, axis=-1), max(counts))
    points = jnp.take_along_axis(patch, nearest[..., None], axis=1)
    views = []
    for c in counts:
        radius = -negated[:, c - 1]
        radius = jnp.where(radius > 0, radius, 1.0)
        views.append(points[:, :c] / radius[:, None, None])
    return views


def apply_in_frames(variables: Variables, patches: jnp.ndarray, config: ModelConfig,
                    distinct: tuple[int, ...] | None, chunk_size: int | None,
                    frames_per_scale: tuple[int, ...], min_weight: float = 0.0,
                    with_logits: bool = True, neighbour_counts: tuple[int, ...] = ()):
    """Inference averaged over PCA frames scale by scale (`nets.apply_over_frames`).

    Subnetwork s runs in the first frames_per_scale[s] of `nets.FRAME_FLIPS` (1: the
    solver's frame alone; 4: all four), on its distinct[s] points (all K when None). Frame
    f's normal is the one the gate picks from the scales' features in frame f (a scale with
    one frame: its solver's frame); the normals are sign-aligned with frame 0's and
    averaged, as are the gate's weights and the point logits.

    min_weight: the later frames only for patches where the solver frame's gate gives the
    scales with four frames more than this weight in all (0: every patch); the other
    patches keep the solver frame's output, the model's own. The later frames run on the
    passing patches alone, gathered to the front of the batch and cut to the smallest of
    `FRAME_BUCKETS` that holds them (`_on_passing`), so their cost follows the share that
    passes.
    with_logits: average the point logits too; False keeps the solver frame's (the later
    frames' classifiers then do not run: XLA cannot drop unused work inside a branch).
    neighbour_counts: the neighbour counts (a knn model's; its own among them) at which the
    scales with four frames run in each frame, the others cut from the last scale's patch
    (`nearest_views`: that patch must hold all of its K nearest points); every (count,
    frame) view's normal is one term of the mean, as are its gate weights; the point
    logits are averaged over the own count's frames. () or the own count alone: the frames
    only.
    Returns ((B, 3) normals, extras with ``scale_weights`` (B, S), ``selected_scale`` (B,),
    ``point_logits`` (B, S, K)).
    """
    from jaxnormals import nets  # nets imports this module

    scale_net, gate = _subnetworks(variables, config)
    k = config.num_points
    distinct = (k,) * config.num_scales if distinct is None else distinct
    if len(frames_per_scale) != config.num_scales or any(
            n not in (1, len(nets.FRAME_FLIPS)) for n in frames_per_scale):
        raise ValueError(f"frames_per_scale must give 1 or {len(nets.FRAME_FLIPS)} per scale "
                         f"({config.num_scales}), got {frames_per_scale}")
    if not 0.0 <= min_weight < 1.0:
        raise ValueError(f"min_weight must be in [0, 1), got {min_weight}")
    framed = [s for s, n in enumerate(frames_per_scale) if n > 1]
    flips = jnp.asarray(nets.FRAME_FLIPS)
    other_counts = check_view_counts(config, framed, neighbour_counts)

    def in_frame(x: jnp.ndarray, s: int, f: int) -> dict[str, jnp.ndarray]:
        return _on_distinct(scale_net, s, x[:, s], distinct[s], k,
                            jnp.broadcast_to(flips[f], (x.shape[0], 3)))

    def picked(first: dict[str, jnp.ndarray], framed_outs: dict[int, dict], copies: int,
               first_normal: jnp.ndarray, keep_logits: bool):
        """Sums over `copies` frames of the gate's picks, the framed scales' outputs
        (`framed_outs`, rows frame-major: copies * B) in place of the solver frame's: the
        normals aligned with `first_normal`, the gate weights and (with `keep_logits`) the
        point logits."""
        batch = first_normal.shape[0]
        out = {name: jnp.concatenate([value] * copies) for name, value in first.items()}
        for s, frame_out in framed_outs.items():
            names = frame_out if keep_logits else ("normal", "global_feature", "rotation")
            out.update({name: out[name].at[:, s].set(frame_out[name]) for name in names})
        normal, extras = nets.select_scale(out, config, gate)
        normal = normal.reshape(copies, batch, 3)
        normal = jnp.where(jnp.sum(normal * first_normal, -1, keepdims=True) < 0, -normal, normal)
        sums = [jnp.sum(normal, 0),
                jnp.sum(extras["scale_weights"].reshape(copies, batch, -1), 0)]
        if keep_logits:
            sums.append(jnp.sum(extras["point_logits"].reshape((copies, batch)
                                                               + first["point_logits"].shape[1:]),
                                0))
        return sums

    def later_frames(x, first: dict[str, jnp.ndarray], first_normal: jnp.ndarray):
        """Sums over the later views (frames 1.. at the own count, every frame at the other
        counts) of the aligned normals, gate weights and (own count) point logits. Each
        count's frames run as one batch of frame-major rows: one call per scale and count,
        not per frame (on a few passing patches the calls' overhead is most of the time)."""
        batch = x.shape[0]
        later = flips[1:]
        signs = jnp.repeat(later, batch, axis=0)
        own = {s: _on_distinct(scale_net, s,
                               jnp.concatenate([x[:, s, :distinct[s]]] * len(later)),
                               distinct[s], k, signs) for s in framed}
        terms = [picked(first, own, len(later), first_normal, with_logits)]
        if other_counts:
            every = jnp.repeat(flips, batch, axis=0)
            for view in nearest_views(x[:, -1], other_counts):
                rows = jnp.concatenate([view] * len(flips))
                views = {s: scale_net(s, rows, every) for s in framed}
                terms.append(picked(first, views, len(flips), first_normal, False))
        normals = functools.reduce(jnp.add, [t[0] for t in terms])
        weights = functools.reduce(jnp.add, [t[1] for t in terms])
        return (normals, weights) + ((terms[0][2],) if with_logits else ())

    def run(x: jnp.ndarray):
        first = _stacked([in_frame(x, s, 0) for s in range(config.num_scales)])
        normal, extras = nets.select_scale(first, config, gate)
        weight, logit = extras["scale_weights"], extras["point_logits"]
        if not framed:
            return normal, {"scale_weights": weight, "selected_scale": extras["selected_scale"],
                            "point_logits": logit}
        if min_weight > 0:
            passes = jnp.sum(weight[:, framed], axis=-1) > min_weight
            more = _on_passing(later_frames, passes, x, first, normal)
        else:
            passes = jnp.ones(normal.shape[:1], bool)
            more = later_frames(x, first, normal)
        frames = float(len(nets.FRAME_FLIPS))
        views = frames * (1 + len(other_counts))
        normal = jnp.where(passes[:, None], normalize(normal + more[0]), normal)
        weight = jnp.where(passes[:, None], (weight + more[1]) / views, weight)
        if with_logits:
            logit = jnp.where(passes[:, None, None], (logit + more[2]) / frames, logit)
        return normal, {"scale_weights": weight,
                        "selected_scale": jnp.argmax(weight, axis=-1).astype(jnp.int32),
                        "point_logits": logit}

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
