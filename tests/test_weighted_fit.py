"""The weighted-fit normal head (`model.normal_head="weighted_fit"`): the normal is the
least-squares plane of the patch weighted by the classifier's probabilities, the same
through training, `nets.apply` in inference and the prediction loop."""

import dataclasses
import types

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from jaxnormals import nets, netsize
from jaxnormals.config import Config, ConfigError, ModelConfig, from_dict, to_dict, validate
from jaxnormals.geometry import weighted_plane_normal
from jaxnormals.inference import Model, run_network
from jaxnormals.losses import multitask_loss
from tests.conftest import plane_patches, tiny_model_config

FIT = dict(normal_head="weighted_fit")
FIT_RESIDUAL = dict(normal_head="weighted_fit", fit_residual=True)


def _perturbed(variables, seed: int, scale: float = 0.3):
    """`variables` with every parameter moved by noise (the residual and the BatchNorm
    affine maps no longer at their initial values), as after training."""
    leaves, tree = jax.tree.flatten(variables["params"])
    keys = jax.random.split(jax.random.key(seed), len(leaves))
    noisy = [x + scale * jax.random.normal(k, x.shape) for x, k in zip(leaves, keys, strict=True)]
    return dict(variables, params=jax.tree.unflatten(tree, noisy))


def _unoriented_close(a, b, atol):
    np.testing.assert_allclose(np.abs(np.sum(np.asarray(a) * np.asarray(b), -1)), 1.0,
                               atol=atol)


@pytest.mark.parametrize("options", [FIT, FIT_RESIDUAL], ids=["fit", "fit-residual"])
def test_parameters_match_the_widths(options):
    config = tiny_model_config(scales=(0.02, 0.04), pca_frame=True, **options)
    params = nets.init(jax.random.key(0), config)["params"]
    assert netsize.count_params(params) == netsize.expected_param_count(config)
    subnet = params["scales"]
    assert ("head" in subnet) == config.fit_residual  # a fit alone needs no head
    assert "normal_out" not in subnet


@pytest.mark.parametrize("train", [False, True])
@pytest.mark.parametrize("pca", [False, True])
def test_the_normal_is_the_weighted_plane_of_the_classifier_probabilities(train, pca):
    config = tiny_model_config(pca_frame=pca, **FIT)
    variables = _perturbed(nets.init(jax.random.key(1), config), seed=2)
    patches, _ = plane_patches(np.random.default_rng(3), 8, 1, config.num_points)
    patches = patches + 0.2 * np.random.default_rng(4).normal(size=patches.shape).astype(
        np.float32)  # rough: the weights matter
    normal, extras = nets.apply(variables, jnp.asarray(patches), config=config, train=train)
    probs = jax.nn.sigmoid(extras["point_logits"][:, 0])
    expected = weighted_plane_normal(jnp.asarray(patches[:, 0]), probs)
    _unoriented_close(normal, expected, 1e-5)
    # The weights are the classifier's: equal weights (the PCA normal) differ here.
    pca_normal = weighted_plane_normal(jnp.asarray(patches[:, 0]), jnp.ones_like(probs))
    assert np.min(np.abs(np.sum(np.asarray(normal) * np.asarray(pca_normal), -1))) < 0.9999


def test_the_residual_starts_at_zero_and_then_corrects_the_fit():
    patches, _ = plane_patches(np.random.default_rng(5), 8, 1, 64)
    fit, residual = tiny_model_config(**FIT), tiny_model_config(**FIT_RESIDUAL)
    v_fit = nets.init(jax.random.key(0), fit)
    v_res = nets.init(jax.random.key(0), residual)
    n_fit, _ = nets.apply(v_fit, jnp.asarray(patches), config=fit)
    n_res, _ = nets.apply(v_res, jnp.asarray(patches), config=residual)
    np.testing.assert_allclose(n_res, n_fit, atol=1e-6)  # same backbone and classifier draws
    moved, _ = nets.apply(_perturbed(v_res, seed=1), jnp.asarray(patches), config=residual)
    assert np.max(np.abs(np.asarray(moved) - np.asarray(n_fit))) > 1e-2


@pytest.mark.parametrize("options", [{}, FIT, FIT_RESIDUAL], ids=["regress", "fit", "fit-res"])
def test_inference_computes_the_training_function(options):
    """With BatchNorm momentum 0 a train-mode call stores its batch statistics as the
    running ones; inference (folded BatchNorm, fused pooling) with them must then give the
    normals training computed on the same batch."""
    config = tiny_model_config(scales=(0.02, 0.04), pca_frame=True, bn_momentum=0.0,
                               **options)
    variables = _perturbed(nets.init(jax.random.key(2), config), seed=3, scale=0.1)
    rng = np.random.default_rng(6)
    patches, _ = plane_patches(rng, 16, 2, config.num_points)
    patches = jnp.asarray(patches + 0.1 * rng.normal(size=patches.shape).astype(np.float32))
    trained, extras = jax.jit(lambda v, x: nets.apply(v, x, config=config, train=True))(
        variables, patches)
    inferred, inferred_extras = jax.jit(lambda v, x: nets.apply(v, x, config=config))(
        dict(variables, batch_stats=extras["batch_stats"]), patches)
    np.testing.assert_allclose(inferred_extras["scale_normals"], extras["scale_normals"],
                               atol=2e-4)
    np.testing.assert_allclose(inferred, trained, atol=2e-4)


@pytest.mark.parametrize("options", [FIT, FIT_RESIDUAL], ids=["fit", "fit-residual"])
def test_the_prediction_loop_gives_the_networks_normals(options, tiny):
    """`inference.run_network` (knn patches of 16 points tiled to K = 64, which inference runs
    on the 16 distinct points; jit; batches) against `nets.apply` on the same patches."""
    mc = dataclasses.replace(tiny.config.model, neighbourhood="knn", neighbours=(16,),
                             pca_frame=True, **options)
    config = validate(dataclasses.replace(tiny.config, model=mc))
    model = Model(config, _perturbed(nets.init(jax.random.key(4), mc), seed=5, scale=0.1),
                  "fit")
    rng = np.random.default_rng(7)
    xyz = rng.normal(size=(1500, 3))
    points = (xyz / np.linalg.norm(xyz, axis=1, keepdims=True)
              + 0.01 * rng.normal(size=(1500, 3))).astype(np.float32)
    query = rng.choice(1500, 100, replace=False)
    pred = run_network(model, points, query, batch_size=32, keep_patches=True)
    assert model.sampler(points).distinct_points == (16,)
    direct, _ = nets.apply(model.variables, jnp.asarray(pred.patches), config=mc)
    np.testing.assert_allclose(pred.normals, direct, atol=1e-5)
    if mc.fit_residual:
        return
    # On a noisy sphere the fit alone is near the radial direction even untrained.
    radial = points[query] / np.linalg.norm(points[query], axis=1, keepdims=True)
    cos = np.abs(np.sum(pred.normals * radial, axis=1))
    assert np.median(cos) > 0.95


def test_an_isolated_point_gives_no_fitted_normal():
    """An all-zero patch (a ball holding only its centre) has no plane: the zero vector,
    which the prediction loop replaces by the PCA normal of the nearest points."""
    config = tiny_model_config(**FIT)
    variables = nets.init(jax.random.key(0), config)
    normal, _ = nets.apply(variables, jnp.zeros((2, 1, 64, 3)), config=config)
    np.testing.assert_array_equal(normal, 0.0)


@pytest.mark.parametrize("options", [{}, FIT], ids=["regress", "fit"])
def test_the_normal_loss_trains_the_classifier_only_through_the_fit(options):
    config = tiny_model_config(**options)
    rng = np.random.default_rng(8)
    patches, normals = plane_patches(rng, 16, 1, config.num_points)
    batch = types.SimpleNamespace(normals=jnp.asarray(normals),
                                  plane_labels=jnp.asarray(patches[..., 0] > 0, jnp.float32))
    variables = nets.init(jax.random.key(0), config)

    def loss_fn(params):
        _, extras = nets.apply(dict(variables, params=params), jnp.asarray(patches),
                               config=config, train=True)
        return multitask_loss(extras, batch, plane_weight=0.0)[0]

    grads = jax.jit(jax.grad(loss_fn))(variables["params"])
    classifier = optax.tree.norm(grads["scales"]["classifier"])
    assert np.isfinite(classifier)
    assert (classifier > 0) == (config.normal_head == "weighted_fit")


def test_weighted_fit_overfits_one_batch():
    config = tiny_model_config(**FIT_RESIDUAL)
    rng = np.random.default_rng(9)
    patches, normals = plane_patches(rng, 32, 1, config.num_points)
    # Half of each patch is off the plane: the fit has to learn which half to trust.
    off = patches[..., 0] > 0
    patches = np.where(off[..., None], patches + rng.normal(size=patches.shape) * 0.3,
                       patches).astype(np.float32)
    batch = types.SimpleNamespace(normals=jnp.asarray(normals),
                                  plane_labels=jnp.asarray(~off, jnp.float32))
    variables = nets.init(jax.random.key(0), config)
    opt = optax.adam(3e-3)

    @jax.jit
    def step(params, stats, opt_state):
        def loss_fn(p):
            _, extras = nets.apply({"params": p, "batch_stats": stats}, jnp.asarray(patches),
                                   config=config, train=True)
            loss, terms = multitask_loss(extras, batch)
            return loss, (terms["normal"], extras["batch_stats"])

        (_, (normal, stats)), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
        updates, opt_state = opt.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), stats, opt_state, normal

    params, stats = variables["params"], variables["batch_stats"]
    opt_state, losses = opt.init(params), []
    for _ in range(150):
        params, stats, opt_state, normal = step(params, stats, opt_state)
        losses.append(float(normal))
    assert np.all(np.isfinite(losses))
    assert min(losses[-10:]) < losses[0] / 4, (losses[0], losses[-10:])


def test_the_options_are_checked_and_old_configs_read_as_before():
    with pytest.raises(ConfigError, match="normal_head must be one of"):
        validate(Config(model=ModelConfig(normal_head="jet")))
    with pytest.raises(ConfigError, match="needs model.plane_classifier"):
        validate(Config(model=ModelConfig(normal_head="weighted_fit", plane_classifier=False,
                                          pooling="mean")))
    with pytest.raises(ConfigError, match="fit_residual"):
        validate(Config(model=ModelConfig(fit_residual=True)))
    saved = to_dict(Config())
    for field in ("normal_head", "fit_residual"):  # a config.json written before them
        del saved["model"][field]
    assert from_dict(Config, saved) == Config()
    assert from_dict(Config, saved).model.normal_head == "regress"


def test_bfloat16_inference_stays_near_float32():
    """In bfloat16 the network's products round; the fit (covariance and eigenvector) takes
    float32 points and float32 logits and gives float32 normals near float32's."""
    config = tiny_model_config(pca_frame=True, **FIT_RESIDUAL)
    variables = _perturbed(nets.init(jax.random.key(3), config), seed=4, scale=0.05)
    patches, _ = plane_patches(np.random.default_rng(10), 16, 1, config.num_points)
    f32, _ = nets.apply(variables, jnp.asarray(patches), config=config)
    bf16, _ = nets.apply(variables, jnp.asarray(patches),
                         config=dataclasses.replace(config, dtype="bfloat16"))
    assert f32.dtype == bf16.dtype == jnp.float32
    cos = np.abs(np.sum(np.asarray(f32) * np.asarray(bf16), axis=-1))
    assert np.degrees(np.arccos(np.clip(cos.min(), 0, 1))) < 1.0
