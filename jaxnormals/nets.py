"""The networks (Flax Linen): quaternion transformer, PointNet backbone, LPFC classifier,
normal head, and the multi-scale model with its Scale Estimation Network.

Public API, pure functions of a variables pytree ``{"params": ..., "batch_stats": ...}``:

    variables = init(rng, config)
    normals, extras = apply(variables, patches, config=config)          # inference
    normals, extras = apply(variables, patches, config=config, train=True)
    new_batch_stats = extras["batch_stats"]                             # train mode only

`patches` is (B, S, K, 3): B patches, S scales, K points, normalised to the unit ball.
Every scale has its own subnetwork of the same structure; their parameters are stacked
on a leading axis of size S and applied with one `vmap`, so S = 1 is the single-scale
network and a multi-scale model is initialised by stacking single-scale checkpoints.

The inference-only speed paths (folded BatchNorm, distinct points, chunks) live in
`jaxnormals.inference_nets`; this module holds the model.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from jaxnormals import inference_nets, pooling
from jaxnormals.config import ModelConfig
from jaxnormals.errors import ConfigError, InputError
from jaxnormals.geometry import normalize, pca_frame, quaternion_to_matrix, weighted_plane_normal
from jaxnormals.precision import bf16_dot_general

Variables = dict[str, Any]

# The four sign flips of a right-handed frame's axes that keep it right-handed (the Klein
# four-group): the frames of one patch that a solver's choice of eigenvector signs can give.
# `frame_signs` rows drawn from these, in training (`train.frame_flips`) or averaged over at
# inference (`inference.frame_flips`).
FRAME_FLIPS = np.array([[1, 1, 1], [-1, -1, 1], [-1, 1, -1], [1, -1, -1]], np.float32)


def _dtype(config: ModelConfig):
    return jnp.bfloat16 if config.dtype == "bfloat16" else jnp.float32


def _activation_dtype(dtype: Any, train: bool) -> Any:
    """The dtype of activations and BatchNorm: `dtype`, except in bfloat16 training, which
    keeps them in float32 and rounds only the products' operands (`_dense`)."""
    return jnp.float32 if train else dtype


def _dense(width: int, dtype: Any, train: bool, **kwargs) -> nn.Dense:
    """An nn.Dense computing in `dtype`; in bfloat16 training a float32 layer whose product
    is bf16 x bf16 -> float32 forward and backward (`bf16_dot_general`: XLA's own
    bf16 layer, bf16 out, was slower to train than float32)."""
    if train and dtype == jnp.bfloat16:
        return nn.Dense(width, dtype=jnp.float32, dot_general=bf16_dot_general,
                        **kwargs)
    return nn.Dense(width, dtype=dtype, **kwargs)


class SharedMLP(nn.Module):
    """Dense -> BatchNorm -> ReLU per layer, applied to the last axis (per point or per patch).

    BatchNorm statistics are taken over every leading axis (patches and points), as
    PCPNet's Conv1d + BatchNorm1d do. With ``pool_max`` the input is (B, K, C) points and
    the output the (B, W) max over the K points of the last layer.
    """

    widths: Sequence[int]
    dtype: Any = jnp.float32
    momentum: float = 0.9
    # PointNet's last per-point layer has BatchNorm but no ReLU before pooling.
    last_activation: bool = True
    # Max-pool the last layer over the points axis (-2).
    pool_max: bool = False

    # In inference, fold each BatchNorm's running statistics into its Dense layer (one
    # matmul + bias instead of matmul, bias, normalise); same function, same parameters.
    fold_batchnorm: bool = True
    # In training with pool_max, compute the last layer + BatchNorm + max pool without its
    # (B, K, W) activation (`_pooled_dense_bn_train`); same function, same parameters.
    fuse_pool: bool = True

    @nn.compact
    def __call__(self, x: jnp.ndarray, train: bool) -> jnp.ndarray:
        fold = self.fold_batchnorm and not train and not self.is_initializing()
        fuse = self.pool_max and self.fuse_pool and train and not self.is_initializing()
        last = len(self.widths) - 1
        for i, width in enumerate(self.widths):
            if fuse and i == last:
                return _pooled_dense_bn_train(
                    x, _DenseParams(width, name=f"Dense_{i}")(x.shape[-1]),
                    _BatchNormParams(width, self.momentum, name=f"BatchNorm_{i}"),
                    dtype=self.dtype, relu=self.last_activation)
            if fold and self.pool_max and i == last:
                return inference_nets.folded_pooled_dense_bn(
                    x, self.variables, i, self.dtype, relu=self.last_activation)
            if fold:
                x = inference_nets.folded_dense_bn(x, self.variables, i, self.dtype)
            else:
                x = _dense(width, self.dtype, train, name=f"Dense_{i}")(x)
                x = nn.BatchNorm(use_running_average=not train, momentum=self.momentum,
                                 dtype=_activation_dtype(self.dtype, train),
                                 name=f"BatchNorm_{i}")(x)
            if self.last_activation or i < last:
                x = nn.relu(x)
        return jnp.max(x, axis=-2) if self.pool_max else x


class _DenseParams(nn.Module):
    """The variables of an `nn.Dense` (same names, shapes, initialisers), not applied."""

    features: int

    @nn.compact
    def __call__(self, in_features: int) -> tuple[jnp.ndarray, jnp.ndarray]:
        kernel = self.param("kernel", nn.initializers.lecun_normal(),
                            (in_features, self.features), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,), jnp.float32)
        return kernel, bias


class _BatchNormParams(nn.Module):
    """The variables of an `nn.BatchNorm` (scale, bias; running mean, var), not applied."""

    features: int
    momentum: float

    def setup(self):
        self.scale = self.param("scale", nn.initializers.ones_init(), (self.features,),
                                jnp.float32)
        self.bias = self.param("bias", nn.initializers.zeros_init(), (self.features,),
                               jnp.float32)
        self.ra_mean = self.variable("batch_stats", "mean", jnp.zeros, (self.features,),
                                     jnp.float32)
        self.ra_var = self.variable("batch_stats", "var", jnp.ones, (self.features,),
                                    jnp.float32)

    def update(self, mean: jnp.ndarray, var: jnp.ndarray) -> None:
        """One running-average step with batch statistics, as `nn.BatchNorm` does."""
        self.ra_mean.value = self.momentum * self.ra_mean.value + (1 - self.momentum) * mean
        self.ra_var.value = self.momentum * self.ra_var.value + (1 - self.momentum) * var


def _pooled_dense_bn_train(x: jnp.ndarray, dense: tuple[jnp.ndarray, jnp.ndarray],
                           bn: _BatchNormParams, *, dtype: Any, relu: bool) -> jnp.ndarray:
    """max_k [ReLU](BatchNorm_train(x_k W + b)) for x (B, K, C) -> (B, W), never holding the
    (B, K, W) activation, which on the paper's widths is the step's largest tensor.

    BatchNorm's batch statistics of z = x W + b follow from x's first two moments:
    mean(z) = mean(x) W + b and var(z)_j = w_j^T Cov(x) w_j (a C x C matrix). BatchNorm
    and ReLU are monotone per channel (increasing where gamma >= 0, decreasing where
    gamma < 0), so the max over points of the normalised output is the normalised max of
    z, or of its min: `pooling.extreme_over_points` gives it, chunk by chunk, with a custom
    gradient that touches only the arg-max/arg-min rows. Updates bn's running statistics.
    """
    kernel, bias = dense
    chex.assert_rank(x, 3)
    stats_dtype = jnp.promote_types(x.dtype, jnp.float32)  # as flax's BatchNorm
    x_stats = x.astype(stats_dtype)
    mean_x = jnp.mean(x_stats, axis=(0, 1))
    centred = (x_stats - mean_x).reshape(-1, x.shape[-1])
    cov_x = centred.T @ centred / centred.shape[0]
    mean_z = mean_x @ kernel + bias
    var_z = jnp.maximum(jnp.sum(kernel * (cov_x @ kernel), axis=0), 0.0)
    bn.update(mean_z, var_z)
    gain = bn.scale * jax.lax.rsqrt(var_z + 1e-5)
    extreme = pooling.extreme_over_points(x, kernel, gain >= 0, pooling.POOL_CHUNK,
                                          dtype).astype(stats_dtype)
    y = (extreme + bias - mean_z) * gain + bn.bias
    return (nn.relu(y) if relu else y).astype(stats_dtype)  # float32, as training keeps


class QuaternionTransformer(nn.Module):
    """PCPNet's quaternion spatial transformer: (B, K, 3) patches -> (B, 3, 3) rotations.

    The last layer starts at zero weights and the identity-quaternion bias, so the
    transform is exactly the identity at initialisation.
    """

    config: ModelConfig

    @nn.compact
    def __call__(self, patches: jnp.ndarray, train: bool) -> jnp.ndarray:
        c, dtype = self.config, _dtype(self.config)
        h = SharedMLP(c.stn_point_widths, dtype, c.bn_momentum, pool_max=True,
                      fuse_pool=c.fused_pooling)(patches, train)
        h = SharedMLP(c.stn_fc_widths, dtype, c.bn_momentum)(h, train)
        identity = np.array([1.0, 0.0, 0.0, 0.0], np.float32)
        q = nn.Dense(4, kernel_init=nn.initializers.zeros,
                     bias_init=lambda *_: jnp.asarray(identity))(h.astype(jnp.float32))
        return quaternion_to_matrix(q)


class FeatureTransformer(nn.Module):
    """PCPNet's optional feature transformer: (B, K, D) features -> (B, D, D) matrices.

    Starts at the identity (zero weights, identity bias).
    """

    config: ModelConfig
    features: int

    @nn.compact
    def __call__(self, feats: jnp.ndarray, train: bool) -> jnp.ndarray:
        c, dtype, d = self.config, _dtype(self.config), self.features
        h = SharedMLP(c.stn_point_widths, dtype, c.bn_momentum, pool_max=True,
                      fuse_pool=c.fused_pooling)(feats, train)
        h = SharedMLP(c.stn_fc_widths, dtype, c.bn_momentum)(h, train)
        eye = np.eye(d, dtype=np.float32).reshape(-1)
        m = nn.Dense(d * d, kernel_init=nn.initializers.zeros,
                     bias_init=lambda *_: jnp.asarray(eye))(h.astype(jnp.float32))
        return m.reshape(*m.shape[:-1], d, d)


class PlaneClassifier(nn.Module):
    """The LPFC branch: [per-point feature, global feature] -> one main-plane logit per point.

    The first layer of the concatenation is written as two products, a per-point one and
    a per-patch one broadcast over the points: the same function as a Dense layer on the
    concatenated (C1 + C2)-wide input, at a fraction of the cost.
    """

    config: ModelConfig

    @nn.compact
    def __call__(self, point_feats: jnp.ndarray, global_feat: jnp.ndarray,
                 train: bool) -> jnp.ndarray:
        c, dtype = self.config, _dtype(self.config)
        width, *rest = c.classifier_widths
        if not train and not self.is_initializing():
            # Inference: BatchNorm's running statistics folded into both products.
            h = inference_nets.folded_classifier_input(self.variables, point_feats,
                                                       global_feat, dtype)
        else:
            h = (_dense(width, dtype, train, name="point_in")(point_feats)
                 + _dense(width, dtype, train, use_bias=False, name="global_in")(global_feat)[
                     ..., None, :])
            h = nn.relu(nn.BatchNorm(use_running_average=not train, momentum=c.bn_momentum,
                                     dtype=_activation_dtype(dtype, train),
                                     name="BatchNorm_0")(h))
        h = SharedMLP(tuple(rest), dtype, c.bn_momentum)(h, train)
        return nn.Dense(1, dtype=_activation_dtype(dtype, train), name="logit")(h)[
            ..., 0].astype(jnp.float32)


def _fitted_normal(canonical: jnp.ndarray, logits: jnp.ndarray) -> jnp.ndarray:
    """The `normal_head="weighted_fit"` normal: the least-squares plane of the (B, K, 3)
    canonical patch points weighted by their (B, K) main-plane probabilities, as a (B, 3)
    unit vector in that frame, oriented to z >= 0 (so that a residual added to it has one
    meaning; with the PCA frame, the side of the unweighted PCA normal)."""
    fitted = weighted_plane_normal(canonical.astype(jnp.float32), jax.nn.sigmoid(logits))
    return jnp.where(fitted[..., 2:] < 0, -fitted, fitted)


class SingleScaleNet(nn.Module):
    """One scale's network on (B, K, 3) patches.

    Returns a dict: ``normal`` (B, 3) unit normal in the input frame, ``point_logits``
    (B, K) main-plane logits (zeros without the classifier), ``rotation`` (B, 3, 3),
    ``global_feature`` (B, C).

    `frame_signs` (B, 3) of +-1 multiplies the PCA frame's axes (column i by
    ``frame_signs[:, i]``): an eigenvector's sign is the solver's arbitrary choice, so each
    of these frames is as valid (see `FRAME_FLIPS`); None keeps the solver's frame.
    """

    config: ModelConfig

    @nn.compact
    def __call__(self, patches: jnp.ndarray, train: bool,
                 frame_signs: jnp.ndarray | None = None) -> dict[str, jnp.ndarray]:
        c, dtype = self.config, _dtype(self.config)
        if c.pca_frame:
            frame = pca_frame(patches)
            if frame_signs is not None:
                frame = frame * frame_signs[:, None, :].astype(frame.dtype)
            patches = jnp.einsum("bki,bij->bkj", patches, frame)
        rotation = QuaternionTransformer(c, name="stn")(patches, train)
        canonical = jnp.einsum("bki,bij->bkj", patches, rotation)
        point_feats = SharedMLP(c.point_widths_1, dtype, c.bn_momentum,
                                name="point_mlp_1")(canonical.astype(dtype), train)
        if c.feature_transform:
            transform = FeatureTransformer(c, c.point_widths_1[-1], name="fstn")(
                point_feats, train)
            point_feats = jnp.einsum("bki,bij->bkj", point_feats, transform.astype(dtype))
        deep_mlp = SharedMLP(c.point_widths_2, dtype, c.bn_momentum, last_activation=False,
                             pool_max=c.pooling == "max", fuse_pool=c.fused_pooling,
                             name="point_mlp_2")
        if c.pooling == "max":
            pooled = deep_mlp(point_feats, train)
        else:  # the per-point deep features are needed (mean, or weighted below)
            deep_feats = deep_mlp(point_feats, train)
            pooled = jnp.mean(deep_feats, axis=-2)
        if c.plane_classifier:
            logits = PlaneClassifier(c, name="classifier")(point_feats, pooled, train)
        else:
            logits = jnp.zeros(patches.shape[:-1], jnp.float32)
        if c.pooling == "plane_weighted":
            # The classifier's probabilities weight the mean, so the constraint feeds the normal.
            weights = jax.nn.sigmoid(logits)[..., None].astype(dtype)
            pooled = (jnp.sum(weights * deep_feats, axis=-2)
                      / (jnp.sum(weights, axis=-2) + 1e-3))

        if c.normal_head == "weighted_fit":
            canonical_normal = _fitted_normal(canonical, logits)
            if c.fit_residual:
                h = SharedMLP(c.head_widths, dtype, c.bn_momentum, name="head")(pooled, train)
                canonical_normal = canonical_normal + nn.Dense(
                    3, dtype=jnp.float32, kernel_init=nn.initializers.zeros,
                    name="residual_out")(h.astype(jnp.float32))
        else:
            h = SharedMLP(c.head_widths, dtype, c.bn_momentum, name="head")(pooled, train)
            head_init = {}
            if c.pca_frame:  # start at the PCA normal: (0, 0, 1) in the PCA frame
                head_init = dict(kernel_init=nn.initializers.zeros,
                                 bias_init=lambda *_: jnp.array([0.0, 0.0, 1.0], jnp.float32))
            canonical_normal = nn.Dense(3, dtype=jnp.float32, name="normal_out", **head_init)(
                h.astype(jnp.float32))
        if c.pca_frame:
            rotation = jnp.einsum("bij,bjk->bik", frame, rotation)
        # Back to the input frame: n @ R^T undoes the patch rotation p @ R.
        normal = normalize(jnp.einsum("bi,bji->bj", canonical_normal, rotation))
        return {"normal": normal, "point_logits": logits, "rotation": rotation,
                "global_feature": pooled.astype(jnp.float32)}


class ScaleGate(nn.Module):
    """Scale Estimation Network: (B, S * C) concatenated global features -> (B, S) logits."""

    config: ModelConfig

    @nn.compact
    def __call__(self, global_feats: jnp.ndarray, train: bool) -> jnp.ndarray:
        c = self.config
        h = SharedMLP(c.gate_widths, _dtype(c), c.bn_momentum)(global_feats, train)
        return nn.Dense(c.num_scales, dtype=jnp.float32)(h.astype(jnp.float32))


class NormalEstimator(nn.Module):
    """The full model: S subnetworks vmapped over stacked parameters, plus the gate for S > 1.

    Call: (B, S, K, 3) patches -> ((B, 3) normals, extras). Extras: ``scale_normals``
    (B, S, 3), ``point_logits`` (B, S, K), ``scale_weights`` (B, S) softmax weights (ones
    for S = 1), ``scale_logits`` (B, S), ``selected_scale`` (B,) int32, ``rotations``
    (B, S, 3, 3). The normal is that of the highest-weight scale.
    """

    config: ModelConfig

    @nn.compact
    def __call__(self, patches: jnp.ndarray, train: bool = False,
                 frame_signs: jnp.ndarray | None = None):
        c = self.config
        if frame_signs is None:
            frame_signs = jnp.ones(patches.shape[:2] + (3,), jnp.float32)
        subnets = nn.vmap(SingleScaleNet, in_axes=(1, None, 1), out_axes=1,
                          variable_axes={"params": 0, "batch_stats": 0},
                          split_rngs={"params": True})
        out = subnets(c, name="scales")(patches, train, frame_signs)
        return select_scale(out, c, lambda g: ScaleGate(c, name="gate")(g, train))


def select_scale(out: dict[str, jnp.ndarray], config: ModelConfig, gate):
    """The model's output from the subnetworks' stacked outputs (B, S, ...): the gate's
    (B, S) logits (`gate` of the (B, S * F) global features; zeros for one scale), the
    normal of the highest-weight scale, and the extras."""
    batch = out["normal"].shape[0]
    if config.num_scales > 1:
        scale_logits = gate(out["global_feature"].reshape(batch, -1))
    else:
        scale_logits = jnp.zeros((batch, 1), jnp.float32)
    weights = jax.nn.softmax(scale_logits, axis=-1)
    selected = jnp.argmax(weights, axis=-1).astype(jnp.int32)
    normal = jnp.take_along_axis(out["normal"], selected[:, None, None], axis=1)[:, 0]
    extras = {"scale_normals": out["normal"], "point_logits": out["point_logits"],
              "scale_weights": weights, "scale_logits": scale_logits,
              "selected_scale": selected, "rotations": out["rotation"]}
    return normal, extras


def build(config: ModelConfig) -> NormalEstimator:
    """The Flax module for `config` (for users who want Flax's own init/apply)."""
    return NormalEstimator(config)


def check_patches(patches: Any, config: ModelConfig) -> None:
    """Raises InputError unless patches is a float (B, S, K, 3) array matching config."""
    shape = getattr(patches, "shape", None)
    expected = f"(B, {config.num_scales}, {config.num_points}, 3)"
    if shape is None or len(shape) != 4 or tuple(shape[1:]) != (
            config.num_scales, config.num_points, 3):
        raise InputError(f"patches must have shape {expected} (batch, scales, points, xyz), "
                         f"got {shape}")
    if not jnp.issubdtype(patches.dtype, jnp.floating):
        raise InputError(f"patches must be a float array, got dtype {patches.dtype}")


def init(rng: jax.Array, config: ModelConfig) -> Variables:
    """Fresh variables ``{"params", "batch_stats"}`` for `config`, from a PRNG key."""
    dummy = jnp.zeros((2, config.num_scales, config.num_points, 3), jnp.float32)
    variables = jax.jit(build(config).init, static_argnums=2)(rng, dummy, False)
    return dict(variables)


def apply(variables: Variables, patches: jnp.ndarray, *, config: ModelConfig,
          train: bool = False, chunk_size: int | None = None,
          distinct_points: Sequence[int] | None = None,
          frame_signs: jnp.ndarray | None = None):
    """Runs the model: (B, S, K, 3) patches -> ((B, 3) unit normals, extras dict).

    `frame_signs` (B, S, 3) of +-1 (for a model with ``pca_frame``): each patch's PCA axes
    multiplied by them before the network (`SingleScaleNet`); None: the solver's frames.

    Pure and jit/vmap-compatible. In train mode BatchNorm uses batch statistics and the
    updated running statistics are returned as ``extras["batch_stats"]``.

    `chunk_size` (inference only): run the batch `chunk_size` patches at a time inside one
    `lax.map`, the same function with cache-sized activations (faster for wide networks on
    a CPU: `inference.INFERENCE_CHUNK`).

    `distinct_points` (inference only): per scale, a count D_s dividing K such that every
    patch of scale s is its first D_s points repeated K / D_s times (the knn rule with
    K_s < K, `PatchSampler.distinct_points`). Subnetwork s then runs on those D_s points
    alone: each layer is per point and the poolings (max, mean, plane-weighted mean) and
    the PCA frame see the same multiset of points, so the result is the same up to float
    rounding, for D_s / K of the work.

    Inference runs through `inference_nets.apply_inference` (folded BatchNorm, distinct
    points, chunks: the model's function computed faster).
    """
    check_patches(patches, config)
    if frame_signs is not None:
        chex.assert_shape(frame_signs, patches.shape[:2] + (3,))
    if not train:
        return inference_nets.apply_inference(variables, patches, config=config,
                                              chunk_size=chunk_size,
                                              distinct_points=distinct_points,
                                              frame_signs=frame_signs)
    if inference_nets.check_distinct(distinct_points, config) is not None:
        raise ValueError("distinct_points is for inference")
    if chunk_size is not None:
        raise ValueError("chunk_size is for inference: BatchNorm's batch statistics in "
                         "train mode need the whole batch at once")
    (normal, extras), updates = build(config).apply(variables, patches, True, frame_signs,
                                                    mutable=["batch_stats"])
    extras = dict(extras, batch_stats=updates["batch_stats"])
    chex.assert_shape(normal, (patches.shape[0], 3))
    return normal, extras


def apply_over_frames(variables: Variables, patches: jnp.ndarray, *, config: ModelConfig,
                      chunk_size: int | None = None,
                      distinct_points: Sequence[int] | None = None,
                      frame_scales: Sequence[int] | None = None,
                      min_weight: float = 0.0, with_logits: bool = True,
                      neighbour_counts: Sequence[int] = ()):
    """The inference model averaged over the four right-handed PCA frames of each patch
    (`FRAME_FLIPS`; a model with ``pca_frame``): (B, S, K, 3) -> ((B, 3) normals, extras).

    Each frame's normal (the scale its gate picks) is sign-aligned with the first frame's
    and the mean taken; ``scale_weights`` are the frames' mean, ``selected_scale`` their
    argmax, ``point_logits`` the frames' mean. Whatever signs the eigen-solver gives, the
    four frames are the same set, so the result is exactly equivariant to rotating a patch
    (up to float rounding; the solver's single frame is so only up to its sign choice), for
    four times the network.

    `frame_scales`: the indices of the scales that run in the four frames (None: all); the
    others run once, in the solver's frame, and every frame's gate sees that. With the
    first scale alone (a knn model's 64 of 256 distinct points) it costs 1.46x the network's
    time instead of 4.47x (measured); equivariance then holds only where the gate picks that
    scale.
    `min_weight`: the frames only for patches where the solver frame's gate gives the
    `frame_scales` more than this weight in all; the others keep the model's own output
    (0: every patch). With the first scale at 0.1 a noisy cloud's patches mostly skip them.
    `with_logits`: False returns the solver frame's ``point_logits`` and skips the other
    frames' classifiers (faster when they are not read).
    `neighbour_counts`: a knn model's `frame_scales` (one neighbour count among them, the
    last scale not framed) also run at these counts in every frame, each view the nearest
    points of the last scale's patch (`inference_nets.nearest_views`), and every view's
    normal joins the mean; () or the own count alone: the frames only.
    `chunk_size` and `distinct_points` are `apply`'s.
    """
    if not config.pca_frame:
        raise InputError("averaging over frames needs a model with pca_frame = true")
    check_patches(patches, config)
    chosen = range(config.num_scales) if frame_scales is None else frame_scales
    if not chosen or any(not 0 <= s < config.num_scales for s in chosen):
        raise InputError(f"frame_scales must name scales in 0..{config.num_scales - 1}, "
                         f"got {tuple(frame_scales)}")
    if not 0 <= min_weight < 1:
        raise InputError(f"min_weight must be in [0, 1), got {min_weight}")
    frames = tuple(len(FRAME_FLIPS) if s in chosen else 1 for s in range(config.num_scales))
    try:  # apply_in_frames checks the counts against the model (config.check_view_counts)
        normal, extras = inference_nets.apply_in_frames(
            variables, patches, config, inference_nets.check_distinct(distinct_points, config),
            chunk_size, frames, min_weight=float(min_weight), with_logits=with_logits,
            neighbour_counts=tuple(int(c) for c in neighbour_counts))
    except ConfigError as exc:
        raise InputError(str(exc)) from None
    chex.assert_shape(normal, (patches.shape[0], 3))
    return normal, extras


def stack_subnetworks(single_scale: Sequence[Variables], multi: Variables) -> Variables:
    """Replaces the per-scale subnetworks of `multi` by S single-scale models' subnetworks.

    Args:
      single_scale: S variable trees of single-scale models (S = 1 each, same widths).
      multi: variables of the S-scale model (its gate is kept as initialised).
    Returns:
      Variables of the S-scale model whose subnetwork s equals single_scale[s].
    """
    out = {}
    for collection, tree in multi.items():
        tree = dict(tree)
        parts = [v[collection]["scales"] for v in single_scale]
        tree["scales"] = jax.tree.map(lambda *xs: jnp.concatenate(xs, axis=0), *parts)
        chex.assert_trees_all_equal_shapes(tree["scales"], multi[collection]["scales"])
        out[collection] = tree
    return out


def add_scales(variables: Variables, num_scales: int) -> Variables:
    """A trained S-scale model's variables grown to `num_scales` scales (> S), for
    fine-tuning a model with larger neighbourhoods added (``train.init_from`` one run with
    fewer scales).

    Each new subnetwork starts as a copy of the last one. The gate reads the new scales'
    global features through zero weights of its first layer and gives each new scale the
    last scale's logit: the old scales' logits are unchanged, so is the selected scale (the
    first of equal logits) and its normal; the softmax weights of the last scale and its
    copies are equal (their sum is larger than the last scale's weight was).

    Args:
      variables: ``{"params", "batch_stats"}`` of a model with S subnetworks.
      num_scales: the new number of scales.
    Returns:
      Variables of the same widths with `num_scales` subnetworks.
    """
    old = jax.tree.leaves(variables["params"]["scales"])[0].shape[0]
    if num_scales <= old:
        raise ValueError(f"add_scales grows a {old}-scale model: num_scales={num_scales} "
                         f"must be larger")
    extra = num_scales - old

    def with_copies_of_last(x, axis):
        return jnp.concatenate([x] + [jax.lax.slice_in_dim(x, -1, None, axis=axis)] * extra,
                               axis=axis)

    out = {collection: {**tree, "scales": jax.tree.map(lambda x: with_copies_of_last(x, 0),
                                                       tree["scales"])}
           for collection, tree in variables.items()}
    gate = out["params"]["gate"]
    mlp = gate["SharedMLP_0"]
    first = mlp["Dense_0"]["kernel"]  # (S * C, W): scale-major rows, zeros for the new scales
    zeros = jnp.zeros((extra * first.shape[0] // old, first.shape[1]), first.dtype)
    out["params"]["gate"] = {
        **gate,
        "SharedMLP_0": {**mlp, "Dense_0": {**mlp["Dense_0"],
                                           "kernel": jnp.concatenate([first, zeros])}},
        # The logits' layer, (W, S) kernel and (S,) bias: the last scale's column copied.
        "Dense_0": {name: with_copies_of_last(x, -1) for name, x in gate["Dense_0"].items()}}
    return out
