"""Configuration as data: frozen dataclasses, JSON round trip, and `a.b=value` overrides.

Presets live in the top-level ``configs/`` package, one ``get_config()`` per module
(``from configs import cpu`` from the repository root; `load_preset` takes a file path). The
resolved config is saved beside every checkpoint as ``config.json`` so that a run folder
rebuilds its model without anything else.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import inspect
import json
import os
import re
import sys
import types
import typing
from collections.abc import Mapping, Sequence
from typing import Any

from jaxnormals.errors import ConfigError

POOLINGS = ("max", "mean", "plane_weighted")
NORMAL_HEADS = ("regress", "weighted_fit")
NORMAL_LOSSES = ("euclidean", "squared")
OPTIMIZERS = ("sgd", "adam", "adamw")
SCHEDULES = ("constant", "cosine")
DTYPES = ("float32", "bfloat16")
INFERENCE_DTYPES = ("model", "auto") + DTYPES
NEIGHBOURHOODS = ("bbox", "knn")
# The knn rule's link to the paper's scales: on the built-in training shapes (100k points) the
# median distance to the 64th nearest point is 0.0150 of the bounding-box diagonal, so a ball
# of radius s x diagonal holds about 64 (s / 0.015)^2 points (0.03: 256, 0.04: 455).
KNN_REFERENCE_COUNT = 64
KNN_REFERENCE_SCALE = 0.015


# The fewest points of a view at another neighbour count (inference.frame_neighbours): a
# PCA frame needs three.
MIN_VIEW_POINTS = 3

@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """The network: what a checkpoint needs to be rebuilt."""

    # Patch radii, as fractions of the cloud's bounding-box diagonal; one subnetwork each.
    scales: tuple[float, ...] = (0.05,)
    # K: points per patch (fixed, so every shape is static).
    num_points: int = 500
    # Patch neighbourhood: "bbox" (the paper's: balls of radius scale x the bounding-box
    # diagonal) or "knn" (the neighbours[s] nearest points, divided by the distance to the
    # farthest: follows the local density; docs/NEIGHBOURHOODS.md).
    neighbourhood: str = "bbox"
    # knn: neighbour count of each scale; empty derives them from the scales as the points a
    # ball of that radius holds on a typical 100k-point object (knn_neighbour_counts).
    neighbours: tuple[int, ...] = ()
    # Quaternion transformer: shared per-point MLP widths, then FC widths before the 4 outputs.
    stn_point_widths: tuple[int, ...] = (64, 128, 1024)
    stn_fc_widths: tuple[int, ...] = (512, 256)
    # Backbone: first per-point block (its output is the per-point feature) ...
    point_widths_1: tuple[int, ...] = (64, 64)
    # ... and second block (its last width is the global feature size).
    point_widths_2: tuple[int, ...] = (64, 128, 1024)
    # PCPNet's optional feature transformer (a square matrix on the per-point feature).
    feature_transform: bool = False
    # PCPNet's use_pca option: rotate each patch into its PCA frame (smallest-variance axis
    # on z) before the transformer; the normal head then starts exactly at the PCA normal.
    pca_frame: bool = False
    # Global feature: "max", "mean" or "plane_weighted" (weights = classifier probabilities).
    pooling: str = "max"
    # LPFC main-plane classifier widths (on [per-point feature, global feature]); then 1 logit.
    classifier_widths: tuple[int, ...] = (512, 256, 128)
    # False removes the classifier (the LPFC ablation); needs pooling != "plane_weighted".
    plane_classifier: bool = True
    # Normal regression head widths on the global feature; then 3 outputs.
    head_widths: tuple[int, ...] = (512, 256)
    # Where each scale's normal comes from: "regress" (the paper's: the head above on the
    # global feature) or "weighted_fit" (a weighted least-squares plane through the patch,
    # each point weighted by the classifier's main-plane probability: the smallest
    # eigenvector of the weighted covariance, `geometry.weighted_plane_normal`; needs
    # plane_classifier). The normal loss then trains the classifier's logits too.
    normal_head: str = "regress"
    # weighted_fit only: add the head's output (a learned correction, zero at
    # initialisation) to the fitted normal in the canonical frame before normalising.
    fit_residual: bool = False
    # Scale Estimation Network widths on the S concatenated global features; then S logits.
    gate_widths: tuple[int, ...] = (512, 256)
    # Compute dtype of the matmuls ("float32" or "bfloat16"); parameters stay float32.
    # bfloat16 rounds the products' operands and accumulates in float32; inference also
    # keeps activations in bf16, training keeps them, BatchNorm and gradients in float32
    # (mixed precision, `jaxnormals/precision.py`).
    dtype: str = "float32"
    # BatchNorm running-average momentum (0.9 = PyTorch's momentum 0.1).
    bn_momentum: float = 0.9
    # Train mode: compute each max-pooled layer (+ BatchNorm) without its (B, K, W) activation
    # and with a sparse gradient (nets._pooled_dense_bn_train); the same function. False runs
    # the textbook computation (benchmarks and equivalence tests).
    fused_pooling: bool = True

    @property
    def num_scales(self) -> int:
        return len(self.scales)


# ModelConfig fields that change how the network is computed, not its parameters: runs that
# differ only in these hold interchangeable weights (resume, --init-from).
COMPUTE_ONLY_FIELDS = ("dtype", "fused_pooling")


def same_parameters(a: ModelConfig, b: ModelConfig) -> bool:
    """True when `a` and `b` describe the same parameter tree and the same function up to
    rounding: equal in every field but COMPUTE_ONLY_FIELDS (so a run trained with
    ``fused_pooling=False`` or in bfloat16 can be resumed or fine-tuned with the defaults)."""
    return dataclasses.replace(b, **{f: getattr(a, f) for f in COMPUTE_ONLY_FIELDS}) == a


# ModelConfig fields that say how patches are cut, not what the network is: the parameter
# tree does not depend on them, so a network trained with one patch rule can start
# training (--init-from) or run (inference.at_radii) with another.
PATCH_FIELDS = ("scales", "num_points", "neighbourhood", "neighbours")


# ModelConfig fields that choose how each scale's normal is computed from the features: a
# run with one normal head can start training (--init-from) with another; the variables
# both trees hold (transformer, backbone, classifier, gate, the head's MLP) carry over and
# the rest starts as initialised (training's `_init_from_runs`).
HEAD_FIELDS = ("normal_head", "fit_residual")


def same_network(a: ModelConfig, b: ModelConfig) -> bool:
    """True when `a` and `b` hold the same parameter tree, whatever their PATCH_FIELDS and
    COMPUTE_ONLY_FIELDS."""
    return same_parameters(a, dataclasses.replace(b, **{f: getattr(a, f) for f in PATCH_FIELDS}))


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Where patches come from."""

    # PCPNet-layout folder; None means the built-in benchmark (generated on first use).
    data_dir: str | None = None
    # List files inside data_dir.
    train_list: str = "trainingset_whitenoise.txt"
    val_list: str = "validationset_whitenoise.txt"
    test_list: str = "testset_all.txt"
    # Random patch centres drawn per training shape per epoch (PCPNet: 1000).
    patches_per_shape: int = 1000
    # LPFC thresholds per scale; empty means 0.8 for scales <= 0.03 and 0.5 above.
    thetas: tuple[float, ...] = ()
    # Validation: evaluated points per validation cloud each epoch (taken from .pidx; 0 = all).
    val_points_per_cloud: int = 1000
    # Batches prepared ahead by the background sampler thread.
    prefetch: int = 2
    # Random-number shards per training batch: its rows are cut into this many equal parts,
    # each drawn from its own generator, so that P processes (P dividing it) sample only
    # their own rows. 1: one generator per batch; 0: the run's process count (resolved when
    # training starts and saved so). Runs equal one another when this value is equal.
    batch_shards: int = 0
    # Also train on a copy of each training cloud whose name matches this regular expression
    # ("" = none; e.g. "_noise_"), every point moved onto the PCA plane of its
    # `projected_neighbours` nearest points and its normals kept: the smoother cloud that the
    # denoised view (inference.denoise_neighbours) shows the network.
    projected_match: str = ""
    projected_neighbours: int = 64


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """How the parameters are fitted."""

    # Patches per step (the global batch, split over devices).
    batch_size: int = 64
    # Passes over patches_per_shape x num_train_shapes patches.
    epochs: int = 2000
    # Stop after this many steps (0 = no limit); for smoke runs.
    max_steps: int = 0
    # "sgd" (the paper: momentum 0.9), "adam" or "adamw".
    optimizer: str = "sgd"
    learning_rate: float = 1e-4
    momentum: float = 0.9
    weight_decay: float = 0.0
    # "constant" or "cosine" (decays to 0 over the run).
    lr_schedule: str = "constant"
    # Clip the global gradient norm at this value (0 = off).
    grad_clip: float = 0.0
    # "euclidean": min(|n - t|, |n + t|) (the paper); "squared": PCPNet's squared variant.
    normal_loss: str = "euclidean"
    # Weight of L_main; 0 trains without the LPFC term (the ablation).
    plane_loss_weight: float = 1.0
    # Weight of each subnetwork's own normal loss, unweighted by the gate (mean over scales),
    # added to the paper's gate-weighted one: every scale keeps learning where the gate
    # prefers another (0 = the paper's loss).
    scale_loss_weight: float = 0.0
    # Train on each patch in one of its four right-handed PCA frames (nets.FRAME_FLIPS), drawn
    # per patch and scale, instead of the eigen-solver's: the network learns all the frames
    # that a solver's sign choice can give (needs model.pca_frame).
    frame_flips: bool = False
    # Seed of the parameters, patch order and dropout-free training noise.
    seed: int = 0
    # Single-scale run folders whose subnetworks initialise a multi-scale model, one per scale;
    # or one run at all of model.scales (fine-tuning it, e.g. jaxnormals/weights/default), or
    # one multi-scale run at the first of them (the others grown from its last subnetwork).
    init_from: tuple[str, ...] = ()
    # Write a checkpoint every this many epochs (the best one is kept too).
    checkpoint_every_epochs: int = 1
    # Also save the "last" checkpoint mid-epoch once this many minutes have passed since
    # the previous save (0 = off): at the exact step, so --resume continues exactly. For
    # epochs of hours (the paper preset on a CPU) under schedulers that may kill the job.
    checkpoint_every_minutes: float = 0.0
    # Log a metrics line every this many steps.
    log_every_steps: int = 20


@dataclasses.dataclass(frozen=True)
class InferenceConfig:
    """How a trained model is used on whole clouds (not part of training)."""

    # The fast path: points whose fast_neighbours-point neighbourhood has a surface variation
    # l0 / (l0 + l1 + l2) below this get the PCA normal of that neighbourhood instead of the
    # network's (flat, clean regions; baselines.pca_with_variation). 0 = off (with
    # share_angle 0 too, the network everywhere).
    fast_variation: float = 0.0
    fast_neighbours: int = 16
    # Its wide tier, for noisy dense clouds where every small neighbourhood looks rough: of the
    # points the first test leaves, those whose wide_neighbours-point neighbourhood has a
    # variation below wide_variation get that neighbourhood's PCA normal (noise averages out
    # over many points). 0 = off; fast_variation = 0 turns both tiers off.
    wide_variation: float = 0.0
    wide_neighbours: int = 512
    # The shared tier (knn models; inference.sharing): of the points the fast path leaves,
    # the network runs at every share_stride-th in space (the anchors); a point with at least
    # share_min_anchors anchors among its share_neighbours nearest cloud points, all within
    # share_angle degrees of their mean, takes that mean; the rest go to the network. Dense
    # queries only (a whole cloud): a sparse query has no anchors near its points.
    # 0 = off.
    share_angle: float = 0.0
    share_stride: int = 4
    share_neighbours: int = 48
    share_min_anchors: int = 6
    # The neighbour filter (inference.filtering), after every other stage: a point's normal
    # moves towards the sign-aligned mean of its own and those of its filter_neighbours
    # nearest points that lie within filter_angle degrees of it, by the gate's weight of the
    # model's scales after the first at that point (the network's points only), wherever those
    # neighbours are all in the query (a whole cloud; not a sparse query's points).
    # 0 = off (a new model's default; the shipped weights have 12; the fast preset sets 0).
    filter_neighbours: int = 0
    filter_angle: float = 25.0
    # Where a query point's filter weight is above filter_complete_weight and its
    # filter_neighbours nearest points are not all in the query (a sparse query, such as a
    # benchmark's .pidx points), the missing ones are predicted too, by the same stages, so
    # that the filter moves it as on a whole cloud (up to filter_neighbours more points for
    # each such point). 0 = off: a sparse query's points keep the network's normals.
    filter_complete_weight: float = 0.0
    # The denoised view (knn models; inference.denoising): where the gate gives the scales
    # after the first more than denoise_min_weight (noisy surfaces), the network also runs,
    # in one PCA frame, on the cloud with every point moved onto the PCA plane of its
    # denoise_neighbours nearest points, and that normal is averaged in by the same weight
    # (about twice the network there). 0 = off (a new model's default; the shipped weights
    # have 64; the fast preset sets 0).
    denoise_neighbours: int = 0
    denoise_min_weight: float = 0.99
    # 1: the view at every point where it runs; s > 1: at every s-th point of the cloud
    # tree's leaf order, shared to the others from their nearest such points where those
    # agree (inference.denoising; fewer of the view's network rows where it joins most).
    denoise_stride: int = 1
    # The network's compute dtype in prediction: "model" (model.dtype), "float32",
    # "bfloat16", or "auto": bfloat16 where the hardware has fast bf16 matmuls (a GPU or TPU,
    # a CPU with AMX or AVX512-BF16), else float32 (inference.prediction.compute_dtype).
    dtype: str = "model"
    # The network's PCA frames per patch (pca_frame models): 1, the eigen-solver's; 4, the
    # mean over the four right-handed frames (nets.apply_over_frames: exactly rotation-
    # equivariant, 4x the network's work).
    frame_flips: int = 1
    # The scales (0-based) that frame_flips = 4 applies to; () = all. The others run once,
    # in the solver's frame: (0,) on a knn model puts the small scale (64 of 256 distinct
    # points) in four frames, for 1.46x the network's time instead of 4.47x (MODEL_CARD.md).
    frame_scales: tuple[int, ...] = ()
    # frame_flips = 4 runs the later frames only for patches where the solver frame's gate
    # gives the frame_scales more than this weight in all; the other patches keep the
    # solver frame's output (0 = every patch). With (0,) at 0.1 the frames cost little on
    # noisy clouds, where the gate gives the small scale almost nothing (MODEL_CARD.md).
    frame_min_weight: float = 0.0
    # The neighbour counts (a knn model's) at which the frame_scales run in each of the four
    # frames, their own count among them; the other counts' patches are the nearest points
    # of the last scale's patch (inference_nets.nearest_views), and every (count, frame)
    # view's normal joins the mean. () = the own count only. (56, 64, 72) on the shipped
    # model's small scale: MODEL_CARD.md.
    # frame_scales, frame_min_weight and frame_neighbours act with frame_flips = 4 only:
    # frame_flips = 1 turns the frames off whatever they say.
    frame_neighbours: tuple[int, ...] = ()
    # Query points per chunk of the network stage (bounds memory; does not change the
    # result).
    chunk_size: int = 100_000
    # Neighbours of each point in the graph of the consistent (MST) orientation.
    orient_neighbours: int = 10


@dataclasses.dataclass(frozen=True)
class Config:
    """Everything a run is: model, data, training and how it is used."""

    # Preset name, for the record.
    name: str = "default"
    model: ModelConfig = ModelConfig()
    data: DataConfig = DataConfig()
    train: TrainConfig = TrainConfig()
    inference: InferenceConfig = InferenceConfig()


def validate(config: Config) -> Config:
    """Checks every field's range; raises ConfigError saying what to fix. Returns config."""
    m, d, t = config.model, config.data, config.train
    if not m.scales:
        raise ConfigError("model.scales is empty: give at least one scale, e.g. --scales 0.05")
    for s in m.scales:
        if not (0 < s < 1):
            raise ConfigError(f"model.scales: {s} is not in (0, 1) "
                              "(a fraction of the bbox diagonal)")
    if len(set(m.scales)) != len(m.scales):
        raise ConfigError(f"model.scales {m.scales} has duplicates")
    if m.num_points < 1:
        raise ConfigError(f"model.num_points must be >= 1, got {m.num_points}")
    if m.neighbourhood not in NEIGHBOURHOODS:
        raise ConfigError(f"model.neighbourhood must be one of {NEIGHBOURHOODS}, "
                          f"got {m.neighbourhood!r}")
    if m.neighbours and (len(m.neighbours) != len(m.scales) or min(m.neighbours) < 1):
        raise ConfigError(f"model.neighbours {m.neighbours} must hold one count >= 1 per scale "
                          f"{m.scales}")
    if m.pooling not in POOLINGS:
        raise ConfigError(f"model.pooling must be one of {POOLINGS}, got {m.pooling!r}")
    if m.pooling == "plane_weighted" and not m.plane_classifier:
        raise ConfigError("model.pooling='plane_weighted' needs model.plane_classifier=true")
    if m.normal_head not in NORMAL_HEADS:
        raise ConfigError(f"model.normal_head must be one of {NORMAL_HEADS}, "
                          f"got {m.normal_head!r}")
    if m.normal_head == "weighted_fit" and not m.plane_classifier:
        raise ConfigError("model.normal_head='weighted_fit' weights the fit by the classifier: "
                          "it needs model.plane_classifier=true")
    if m.fit_residual and m.normal_head != "weighted_fit":
        raise ConfigError("model.fit_residual corrects a fitted normal: it needs "
                          "model.normal_head='weighted_fit'")
    if m.dtype not in DTYPES:
        raise ConfigError(f"model.dtype must be one of {DTYPES}, got {m.dtype!r}")
    for field in ("stn_point_widths", "stn_fc_widths", "point_widths_1", "point_widths_2",
                  "head_widths"):
        widths = getattr(m, field)
        if not widths or min(widths) < 1:
            raise ConfigError(f"model.{field} must be non-empty positive widths, got {widths}")
    if d.thetas and len(d.thetas) != len(m.scales):
        raise ConfigError(f"data.thetas {d.thetas} must have one value per scale {m.scales}")
    if d.patches_per_shape < 1:
        raise ConfigError(f"data.patches_per_shape must be >= 1, got {d.patches_per_shape}")
    if d.projected_match:
        try:
            re.compile(d.projected_match)
        except re.error as exc:
            raise ConfigError(f"data.projected_match {d.projected_match!r} is not a regular "
                              f"expression: {exc}") from None
        if d.projected_neighbours < 3:
            raise ConfigError(f"data.projected_neighbours must be >= 3 (a plane), got "
                              f"{d.projected_neighbours}")
    if t.batch_size < 1 or t.epochs < 1:
        raise ConfigError("train.batch_size and train.epochs must be >= 1")
    if d.batch_shards < 0 or (d.batch_shards and t.batch_size % d.batch_shards):
        raise ConfigError(f"data.batch_shards must be 0 or a divisor of train.batch_size "
                          f"{t.batch_size}, got {d.batch_shards}")
    if t.optimizer not in OPTIMIZERS:
        raise ConfigError(f"train.optimizer must be one of {OPTIMIZERS}, got {t.optimizer!r}")
    if t.lr_schedule not in SCHEDULES:
        raise ConfigError(f"train.lr_schedule must be one of {SCHEDULES}, got {t.lr_schedule!r}")
    if t.normal_loss not in NORMAL_LOSSES:
        raise ConfigError(f"train.normal_loss must be one of {NORMAL_LOSSES}, "
                          f"got {t.normal_loss!r}")
    if t.checkpoint_every_epochs < 1:
        raise ConfigError(f"train.checkpoint_every_epochs must be >= 1, got "
                          f"{t.checkpoint_every_epochs}")
    if not t.checkpoint_every_minutes >= 0:
        raise ConfigError(f"train.checkpoint_every_minutes must be >= 0 (0 = off), got "
                          f"{t.checkpoint_every_minutes}")
    if t.learning_rate <= 0:
        raise ConfigError(f"train.learning_rate must be > 0, got {t.learning_rate}")
    if t.frame_flips and not m.pca_frame:
        raise ConfigError("train.frame_flips needs model.pca_frame = true: it flips the axes "
                          "of the patches' PCA frames")
    if not t.scale_loss_weight >= 0:
        raise ConfigError(f"train.scale_loss_weight must be >= 0 (0 = off), got "
                          f"{t.scale_loss_weight}")
    validate_inference(config.inference)
    check_inference_fits(config.inference, m)
    if t.init_from and len(t.init_from) not in (1, len(m.scales)):
        raise ConfigError(
            f"train.init_from names {len(t.init_from)} runs but model.scales has "
            f"{len(m.scales)}: give one single-scale run per scale, in the same order, "
            f"or one run trained at all of these scales")
    return config


def check_view_counts(config: ModelConfig, framed: Sequence[int],
                      neighbour_counts: Sequence[int]) -> tuple[int, ...]:
    """The counts of `neighbour_counts` besides the framed scales' own, checked: the views
    are cut from the last scale's patch (`inference_nets.nearest_views`), so the model must
    be knn, that patch must be all of the last scale's K nearest points, and no count may
    exceed K.

    Raises:
      ConfigError: counts that model and framed scales cannot give.
    """
    counts = tuple(int(c) for c in neighbour_counts)
    if not counts:
        return ()
    last = config.num_scales - 1
    if config.neighbourhood != "knn" or config.neighbours[last] != config.num_points:
        raise ConfigError(f"the counts {counts} need a knn model whose last scale's patch is "
                          f"all of its K nearest points (this one: {config.neighbourhood} "
                          f"{config.neighbours}, K = {config.num_points})")
    own = {config.neighbours[s] for s in framed}
    if not framed or last in framed or len(own) != 1:
        raise ConfigError(f"the counts {counts} are for framed scales before the last that "
                          f"share one neighbour count (framed: {list(framed)}, neighbours "
                          f"{config.neighbours})")
    if not own <= set(counts) or len(set(counts)) != len(counts) or any(
            not MIN_VIEW_POINTS <= c <= config.num_points for c in counts):
        raise ConfigError(f"the counts {counts} must be distinct, in {MIN_VIEW_POINTS}.."
                          f"{config.num_points}, and include the framed scale's own "
                          f"{min(own)}")
    return tuple(c for c in counts if c not in own)


def check_inference_fits(i: InferenceConfig, m: ModelConfig) -> None:
    """Raises ConfigError where inference settings ask for what model `m` lacks (PCA frames
    to average over, the scales that frame_scales names)."""
    if i.frame_flips != 1 and not m.pca_frame:
        raise ConfigError("inference.frame_flips = 4 needs model.pca_frame = true: it averages "
                          "over the axes' signs of the patches' PCA frames")
    if any(not 0 <= s < len(m.scales) for s in i.frame_scales):
        raise ConfigError(f"inference.frame_scales must name scales in 0..{len(m.scales) - 1} "
                          f"(the model has {len(m.scales)}), got {i.frame_scales}")
    if i.frame_flips == 4 and i.frame_neighbours:
        try:
            check_view_counts(m, sorted(set(i.frame_scales or range(len(m.scales)))),
                              i.frame_neighbours)
        except ConfigError as exc:
            raise ConfigError(f"inference.frame_neighbours: {exc}") from None


def validate_inference(i: InferenceConfig) -> InferenceConfig:
    """Checks every InferenceConfig field's range (the one place they are checked); raises
    ConfigError naming the field. Returns `i`."""
    if i.dtype not in INFERENCE_DTYPES:
        raise ConfigError(f"inference.dtype must be one of {INFERENCE_DTYPES}, got {i.dtype!r}")
    if i.frame_flips not in (1, 4):
        raise ConfigError(f"inference.frame_flips must be 1 (the solver's PCA frame) or 4 (the "
                          f"mean over the four right-handed frames), got {i.frame_flips!r}")
    if len(set(i.frame_scales)) != len(i.frame_scales):
        raise ConfigError(f"inference.frame_scales names a scale twice: {i.frame_scales}")
    if not 0 <= i.frame_min_weight < 1:
        raise ConfigError(f"inference.frame_min_weight must be in [0, 1), got "
                          f"{i.frame_min_weight}")
    if len(set(i.frame_neighbours)) != len(i.frame_neighbours) or any(
            c < MIN_VIEW_POINTS for c in i.frame_neighbours):
        raise ConfigError(f"inference.frame_neighbours must be distinct counts >= "
                          f"{MIN_VIEW_POINTS}, got {i.frame_neighbours}")
    for field in ("fast_variation", "wide_variation"):
        if not 0 <= getattr(i, field) <= 1 / 3:
            raise ConfigError(f"inference.{field} must be in [0, 1/3], got "
                              f"{getattr(i, field)}")
    for field in ("fast_neighbours", "wide_neighbours"):
        if getattr(i, field) < 3:
            raise ConfigError(f"inference.{field} must be >= 3, got {getattr(i, field)}")
    if not 0 <= i.share_angle < 90:
        raise ConfigError(f"inference.share_angle must be in [0, 90) degrees (0 = off), got "
                          f"{i.share_angle}")
    if i.share_stride < 2 or i.share_neighbours < 1 or not 1 <= i.share_min_anchors <= \
            i.share_neighbours:
        raise ConfigError(f"inference.share_stride must be >= 2, share_neighbours >= 1 and "
                          f"share_min_anchors in [1, share_neighbours], got {i.share_stride}, "
                          f"{i.share_neighbours}, {i.share_min_anchors}")
    if i.filter_neighbours < 0:
        raise ConfigError(f"inference.filter_neighbours must be >= 0 (0 = off), got "
                          f"{i.filter_neighbours}")
    if i.denoise_neighbours < 0 or 0 < i.denoise_neighbours < 3:
        raise ConfigError(f"inference.denoise_neighbours must be 0 (off) or >= 3 (a plane "
                          f"needs 3 points), got {i.denoise_neighbours}")
    if not 0 <= i.denoise_min_weight < 1:
        raise ConfigError(f"inference.denoise_min_weight must be in [0, 1), got "
                          f"{i.denoise_min_weight}")
    if i.denoise_stride < 1:
        raise ConfigError(f"inference.denoise_stride must be >= 1 (1 = the view at every "
                          f"point), got {i.denoise_stride}")
    if not 0 <= i.filter_complete_weight < 1:
        raise ConfigError(f"inference.filter_complete_weight must be in [0, 1) (0 = off), "
                          f"got {i.filter_complete_weight}")
    if not 0 < i.filter_angle < 90:
        raise ConfigError(f"inference.filter_angle must be in (0, 90) degrees, got "
                          f"{i.filter_angle}")
    if i.chunk_size < 1:
        raise ConfigError(f"inference.chunk_size must be >= 1, got {i.chunk_size}")
    if i.orient_neighbours < 1:
        raise ConfigError(f"inference.orient_neighbours must be >= 1, got "
                          f"{i.orient_neighbours}")
    return i


def knn_neighbour_counts(model: ModelConfig) -> tuple[int, ...]:
    """The neighbour count K_s of each scale under the knn rule: model.neighbours, or
    ``round(KNN_REFERENCE_COUNT * (s / KNN_REFERENCE_SCALE)^2)`` (at least 3) per scale."""
    if model.neighbours:
        return tuple(int(k) for k in model.neighbours)
    return tuple(max(3, round(KNN_REFERENCE_COUNT * (s / KNN_REFERENCE_SCALE) ** 2))
                 for s in model.scales)


def default_theta(scale: float) -> float:
    """The LPFC threshold of a scale (../shared/docs/METHOD.md): 0.8 for scales <= 0.03
    (weaker), 0.5 above.

    Args:
      scale: patch radius as a fraction of the bounding-box diagonal (1e-9 tolerance, so
        that 0.01 + 0.02 counts as 0.03).
    Returns:
      theta, a threshold on the normalised normal deviation (unitless).
    """
    return 0.8 if scale <= 0.03 + 1e-9 else 0.5


def thetas_of(config: Config) -> tuple[float, ...]:
    """The LPFC threshold of each scale, resolved from data.thetas or the defaults."""
    return tuple(config.data.thetas) or tuple(default_theta(s) for s in config.model.scales)


# --- dict / JSON round trip -------------------------------------------------------------


def to_dict(config: Any) -> dict[str, Any]:
    """A JSON-ready dict of a (nested) config dataclass; tuples become lists."""
    return json.loads(json.dumps(dataclasses.asdict(config)))


def from_dict(cls: type, data: Mapping[str, Any], *, where: str = "") -> Any:
    """Builds dataclass `cls` from a dict, rejecting unknown fields and coercing lists to tuples."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise ConfigError(f"unknown config field(s) {sorted(unknown)} in {where or cls.__name__}; "
                          f"known: {sorted(names)}")
    kwargs = {}
    for key, value in data.items():
        hint = hints[key]
        if dataclasses.is_dataclass(hint):
            kwargs[key] = from_dict(hint, value, where=f"{where}{key}.")
        else:
            kwargs[key] = _coerce(value, hint, f"{where}{key}")
    return cls(**kwargs)


def save_json(config: Config, path: str | os.PathLike) -> None:
    """Writes the resolved config as indented JSON, atomically (`io.atomic_write`).

    Raises:
      InputError: the file cannot be written (named).
    """
    from jaxnormals.io import atomic_write  # deferred: io imports NumPy and plyfile

    atomic_write(path, (json.dumps(to_dict(config), indent=2) + "\n").encode())


def load_json(path: str | os.PathLike) -> Config:
    """Reads a config.json written by `save_json`."""
    with open(path) as f:
        return from_dict(Config, json.load(f))


# --- presets and overrides --------------------------------------------------------------


def load_preset(path: str | os.PathLike, *, scales: Sequence[float] | None = None) -> Config:
    """Runs `get_config()` from a Python config file (e.g. configs/cpu.py).

    A preset whose `get_config` takes `scales` (configs/paper.py: batch 64 for one scale,
    16 for several) is given them, so it can derive scale-dependent fields.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ConfigError(f"config file {path} does not exist")
    module = _preset_module(path)
    if not hasattr(module, "get_config"):
        raise ConfigError(f"config file {path} has no get_config()")
    if scales is not None and "scales" in inspect.signature(module.get_config).parameters:
        return module.get_config(scales=tuple(scales))
    return module.get_config()


def _preset_module(path: str) -> types.ModuleType:
    """The module of a preset file: ``configs/quick.py`` is imported as ``configs.quick``
    when its folder is a package (so that presets import one another), with the folder's
    parent on sys.path meanwhile; any other file is run on its own."""
    folder = os.path.dirname(os.path.abspath(path))
    package, stem = os.path.basename(folder), os.path.splitext(os.path.basename(path))[0]
    if (os.path.isfile(os.path.join(folder, "__init__.py")) and package.isidentifier()
            and stem.isidentifier()):
        root = os.path.dirname(folder)
        sys.path.insert(0, root)
        try:
            module = importlib.import_module(f"{package}.{stem}")
        finally:
            sys.path.remove(root)
        if not os.path.samefile(module.__file__, path):
            raise ConfigError(f"config file {path}: importing {package}.{stem} found "
                              f"{module.__file__} instead (another {package!r} package was "
                              f"imported first)")
        return module
    spec = importlib.util.spec_from_file_location(f"jaxnormals_preset_{abs(hash(path))}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def override(config: Config, assignments: Sequence[str]) -> Config:
    """Applies `section.field=value` strings, e.g. ``model.pooling=mean``, ``train.epochs=5``.

    Values are parsed by the field's type: ints, floats, bools (true/false), strings,
    None (``none``) and comma-separated tuples (``model.scales=0.01,0.03``).
    """
    for assignment in assignments:
        if "=" not in assignment:
            raise ConfigError(f"override {assignment!r} must look like section.field=value")
        key, raw = assignment.split("=", 1)
        config = replace_path(config, key.strip(), raw.strip())
    return config


def replace_path(config: Any, dotted: str, raw: Any) -> Any:
    """Returns config with the field at `dotted` (e.g. "train.batch_size") set from `raw`."""
    head, _, rest = dotted.partition(".")
    names = {f.name for f in dataclasses.fields(config)}
    if head not in names:
        raise ConfigError(f"unknown config field {dotted!r}; "
                          f"{type(config).__name__} has {sorted(names)}")
    hint = typing.get_type_hints(type(config))[head]
    if rest:
        if not dataclasses.is_dataclass(hint):
            raise ConfigError(f"config field {head!r} has no sub-field {rest!r}")
        return dataclasses.replace(config, **{head: replace_path(getattr(config, head), rest, raw)})
    if dataclasses.is_dataclass(hint):
        raise ConfigError(f"config field {head!r} is a section; set one of its fields")
    return dataclasses.replace(config, **{head: _coerce(raw, hint, dotted)})


def _coerce(value: Any, hint: Any, name: str) -> Any:
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None or (isinstance(value, str) and value.lower() in ("none", "null", "")):
            if type(None) in args:
                return None
        inner = [a for a in args if a is not type(None)]
        return _coerce(value, inner[0], name)
    if origin is tuple:
        item = args[0]
        if isinstance(value, str):
            value = [v.strip() for v in value.split(",") if v.strip()]
        return tuple(_coerce(v, item, name) for v in value)
    try:
        if hint is bool:
            if isinstance(value, str):
                if value.lower() in ("true", "1", "yes"):
                    return True
                if value.lower() in ("false", "0", "no"):
                    return False
                raise ValueError(value)
            return bool(value)
        if hint is int:
            if isinstance(value, float) and not value.is_integer():
                raise ValueError(value)
            return int(value)
        if hint is float:
            return float(value)
        if hint is str:
            return str(value)
    except ValueError:
        raise ConfigError(f"config field {name!r}: cannot read {value!r} as "
                          f"{hint.__name__}") from None
    return value
