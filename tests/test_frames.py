"""The PCA frame's sign choice: flipped frames in the network, their mean at inference
(`nets.apply_over_frames`, ``inference.frame_flips``) and in training (``train.frame_flips``)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnormals import config as config_lib
from jaxnormals import nets, training
from jaxnormals.errors import ConfigError, InputError
from jaxnormals.inference import Model, run_network
from jaxnormals.sampling import PatchBatch
from tests.conftest import tiny_model_config

CONFIG = tiny_model_config(scales=(0.02, 0.04), pca_frame=True)


def perturbed_variables(config, seed=0, scale=0.3):
    """A model's variables with noise on every parameter: at init the transformer is the
    identity and the head gives the PCA normal, which no frame changes."""
    variables = nets.init(jax.random.key(seed), config)
    leaves, tree = jax.tree.flatten(variables["params"])
    keys = jax.random.split(jax.random.key(seed + 1), len(leaves))
    noisy = [x + scale * jax.random.normal(k, x.shape) for x, k in zip(leaves, keys, strict=True)]
    return dict(variables, params=jax.tree.unflatten(tree, noisy))


def inference(model, **fields):
    """The model's inference settings with `fields` replaced (run_network's `settings`)."""
    return dataclasses.replace(model.config.inference, **fields)


def blob_patches(rng, batch, config):
    """(B, S, K, 3) anisotropic point blobs (axis spreads 0.5, 0.25, 0.06) in random
    orientations: PCA frames well defined up to the axes' signs."""
    raw = rng.normal(size=(batch, config.num_scales, config.num_points, 3)) * [0.5, 0.25, 0.06]
    rotations = np.linalg.qr(rng.normal(size=(batch, 3, 3)))[0]
    return np.einsum("bskj,bij->bski", raw, rotations).astype(np.float32)


def random_rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return (q if np.linalg.det(q) > 0 else -q).astype(np.float32)


def angles_deg(a, b):
    """Unoriented angles between rows (atan2 of |cross| and |dot|: exact near 0)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    cross = np.linalg.norm(np.cross(a, b), axis=-1)
    return np.degrees(np.arctan2(cross, np.abs(np.sum(a * b, axis=-1))))


def test_frame_flips_are_the_right_handed_sign_group():
    flips = nets.FRAME_FLIPS
    assert len({tuple(f) for f in flips}) == 4
    np.testing.assert_array_equal(np.prod(flips, axis=1), 1.0)  # determinant +1
    products = {tuple(a * b) for a in flips for b in flips}
    assert products == {tuple(f) for f in flips}  # closed: any frame's four are the same set


@pytest.mark.parametrize("train", [False, True])
def test_frame_signs_of_ones_are_the_solvers_frame(train):
    variables = perturbed_variables(CONFIG)
    patches = jnp.asarray(blob_patches(np.random.default_rng(0), 8, CONFIG))
    ones = jnp.ones((8, 2, 3), jnp.float32)
    plain, _ = nets.apply(variables, patches, config=CONFIG, train=train)
    signed, _ = nets.apply(variables, patches, config=CONFIG, train=train, frame_signs=ones)
    np.testing.assert_array_equal(plain, signed)
    flipped, _ = nets.apply(variables, patches, config=CONFIG, train=train,
                            frame_signs=-ones.at[..., 2].set(1.0))
    assert np.max(angles_deg(plain, flipped)) > 1.0  # a flipped frame is another input


def test_mean_over_frames_is_rotation_equivariant():
    """Rotating a patch changes the solver's frame by some sign flip: the single frame's
    normal moves with it, the mean over the four frames does not."""
    rng = np.random.default_rng(1)
    variables = perturbed_variables(CONFIG)
    patches = blob_patches(rng, 32, CONFIG)
    rotation = random_rotation(rng)
    rotated = jnp.asarray(patches @ rotation)
    averaged = jax.jit(lambda p: nets.apply_over_frames(variables, p, config=CONFIG))
    single = jax.jit(lambda p: nets.apply(variables, p, config=CONFIG))
    n, extras = averaged(jnp.asarray(patches))
    n_rot, extras_rot = averaged(rotated)
    assert np.max(angles_deg(np.asarray(n) @ rotation, n_rot)) < 0.01
    np.testing.assert_allclose(extras["scale_weights"], extras_rot["scale_weights"], atol=1e-4)
    np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, atol=1e-5)
    s, _ = single(jnp.asarray(patches))
    s_rot, _ = single(rotated)
    assert np.max(angles_deg(np.asarray(s) @ rotation, s_rot)) > 1.0


def test_mean_over_frames_on_distinct_points_equals_tiled_patches():
    config = dataclasses.replace(CONFIG, num_points=32)
    variables = perturbed_variables(config)
    rng = np.random.default_rng(2)
    small = blob_patches(rng, 6, dataclasses.replace(config, num_points=8))[:, :1]
    large = blob_patches(rng, 6, config)[:, 1:]
    patches = jnp.asarray(np.concatenate([np.tile(small, (1, 1, 4, 1)), large], axis=1))
    full, e_full = nets.apply_over_frames(variables, patches, config=config)
    fast, e_fast = nets.apply_over_frames(variables, patches, config=config,
                                          distinct_points=(8, 32))
    assert np.max(angles_deg(full, fast)) < 0.01
    np.testing.assert_allclose(e_full["scale_weights"], e_fast["scale_weights"], atol=1e-5)


def test_run_network_with_four_frames_is_the_mean_over_frames():
    config = dataclasses.replace(config_lib.Config(), model=CONFIG)
    variables = perturbed_variables(CONFIG)
    four = dataclasses.replace(config, inference=dataclasses.replace(config.inference,
                                                                     frame_flips=4))
    rng = np.random.default_rng(3)
    points = (rng.normal(size=(4000, 3)) * [1.0, 0.6, 0.05]).astype(np.float32)
    one_model, four_model = Model(config, variables), Model(four, variables)
    query = np.argsort(np.linalg.norm(points, axis=1))[:20]  # inside the cloud
    pred = run_network(four_model, points, query, keep_patches=True)
    # A patch of a few distinct points has no PCA frame to speak of: rounding decides it.
    assert min(len(np.unique(p, axis=0)) for p in pred.patches.reshape(-1, 64, 3)) >= 10
    expected, extras = nets.apply_over_frames(variables, jnp.asarray(pred.patches), config=CONFIG)
    assert np.max(angles_deg(pred.normals, expected)) < 0.01
    np.testing.assert_allclose(pred.scale_weights, extras["scale_weights"], atol=1e-5)
    plain = run_network(one_model, points, query).normals
    assert np.max(angles_deg(plain, pred.normals)) > 0.5


def test_frame_flips_need_a_pca_frame_model():
    base = config_lib.Config(model=tiny_model_config(pca_frame=False))
    with pytest.raises(ConfigError, match="train.frame_flips needs model.pca_frame"):
        config_lib.validate(dataclasses.replace(
            base, train=dataclasses.replace(base.train, frame_flips=True)))
    with pytest.raises(ConfigError, match="inference.frame_flips = 4 needs model.pca_frame"):
        config_lib.validate(dataclasses.replace(
            base, inference=dataclasses.replace(base.inference, frame_flips=4)))
    with pytest.raises(ConfigError, match="inference.frame_flips must be 1"):
        config_lib.validate_inference(dataclasses.replace(base.inference, frame_flips=2))


def test_training_on_flipped_frames_is_a_function_of_seed_and_step():
    config = config_lib.Config(model=CONFIG)
    flips = dataclasses.replace(config, train=dataclasses.replace(config.train,
                                                                  frame_flips=True))
    rng = np.random.default_rng(4)
    batch = PatchBatch(patches=jnp.asarray(blob_patches(rng, 16, CONFIG)),
                       normals=jnp.asarray(np.tile([[0.0, 0.6, 0.8]], (16, 1)), jnp.float32),
                       plane_labels=jnp.asarray(rng.random((16, 2, 64)) < 0.5, jnp.float32))
    variables = perturbed_variables(CONFIG)

    def loss_after_one_step(cfg):
        state = training.create_train_state(cfg, jax.random.key(0), variables=variables)
        _, metrics = jax.jit(training.train_step_fn(cfg))(state, batch)
        return float(metrics["loss"])

    assert loss_after_one_step(flips) == loss_after_one_step(flips)
    assert loss_after_one_step(flips) != loss_after_one_step(config)


def test_the_prediction_pipeline_reads_frame_flips_from_its_settings():
    """`estimate_normals(settings=["inference.frame_flips=4"])` runs the four frames at the
    network's points (the stage passes the resolved setting, not the model's)."""
    from jaxnormals.predict import estimate_normals

    config = dataclasses.replace(config_lib.Config(), model=CONFIG)
    model = Model(config, perturbed_variables(CONFIG))
    rng = np.random.default_rng(5)
    points = (rng.normal(size=(400, 3)) * [1.0, 0.6, 0.05]).astype(np.float32)
    four = estimate_normals(points, model=model, preset="exact",
                            settings=["inference.frame_flips=4"])
    one = estimate_normals(points, model=model, preset="exact")
    expected = run_network(model, points, settings=inference(model, frame_flips=4)).normals
    assert np.max(angles_deg(four, expected)) < 0.01
    assert np.max(angles_deg(one, expected)) > 0.5


def test_run_network_refuses_four_frames_without_pca_frames(tiny):
    from jaxnormals.errors import InputError

    points = np.random.default_rng(6).normal(size=(200, 3)).astype(np.float32)
    with pytest.raises(InputError, match=r"cloud\.xyz.*frame_flips = 4 needs model\.pca_frame"):
        run_network(tiny, points, np.arange(5), settings=inference(tiny, frame_flips=4),
                    name="cloud.xyz")
    with pytest.raises(InputError, match="got 2"):
        run_network(tiny, points, np.arange(5), settings=inference(tiny, frame_flips=2))


def manual_mean_over_small_frames(variables, patches, config):
    """The first scale in each of the four frames, the second in the solver's; each
    frame's gate picks; the picked normals sign-aligned with the first and averaged."""
    normals = []
    for flip in nets.FRAME_FLIPS:
        signs = jnp.ones(patches.shape[:2] + (3,), jnp.float32).at[:, 0].set(jnp.asarray(flip))
        normal, _ = nets.apply(variables, patches, config=config, frame_signs=signs)
        normal = np.asarray(normal)
        if normals:
            normal = np.where(np.sum(normal * normals[0], -1, keepdims=True) < 0, -normal, normal)
        normals.append(normal)
    total = np.sum(normals, axis=0)
    return total / np.linalg.norm(total, axis=-1, keepdims=True)


def test_four_frames_on_the_first_scale_alone():
    variables = perturbed_variables(CONFIG)
    patches = jnp.asarray(blob_patches(np.random.default_rng(5), 16, CONFIG))
    small, extras = nets.apply_over_frames(variables, patches, config=CONFIG, frame_scales=(0,))
    expected = manual_mean_over_small_frames(variables, patches, CONFIG)
    assert np.max(angles_deg(small, expected)) < 0.01
    both, _ = nets.apply_over_frames(variables, patches, config=CONFIG)
    named, _ = nets.apply_over_frames(variables, patches, config=CONFIG, frame_scales=(1, 0))
    assert np.max(angles_deg(both, named)) < 1e-4
    assert np.max(angles_deg(both, small)) > 0.5  # the second scale's frames matter here
    assert extras["scale_weights"].shape == (16, 2)
    with pytest.raises(InputError, match="frame_scales must name scales in 0..1"):
        nets.apply_over_frames(variables, patches, config=CONFIG, frame_scales=(2,))


def test_run_network_reads_frame_scales():
    config = dataclasses.replace(config_lib.Config(), model=CONFIG)
    small = dataclasses.replace(config, inference=dataclasses.replace(
        config.inference, frame_flips=4, frame_scales=(0,)))
    variables = perturbed_variables(CONFIG)
    points = (np.random.default_rng(6).normal(size=(4000, 3)) * [1.0, 0.6, 0.05]
              ).astype(np.float32)
    query = np.argsort(np.linalg.norm(points, axis=1))[:12]
    pred = run_network(Model(small, variables), points, query, keep_patches=True)
    expected = manual_mean_over_small_frames(variables, jnp.asarray(pred.patches), CONFIG)
    assert np.max(angles_deg(pred.normals, expected)) < 0.01
    everywhere = run_network(Model(small, variables), points, query,
                             settings=dataclasses.replace(small.inference, frame_scales=()))
    expected_all, _ = nets.apply_over_frames(variables, jnp.asarray(pred.patches), config=CONFIG)
    assert np.max(angles_deg(everywhere.normals, expected_all)) < 0.01
    with pytest.raises(InputError, match="frame_scales must name scales"):
        run_network(Model(small, variables), points, query,
                    settings=dataclasses.replace(small.inference, frame_scales=(3,)))


def test_frame_scales_are_checked():
    base = config_lib.Config(model=CONFIG)
    # With one frame the frames' settings are inert: --set inference.frame_flips=1 turns off
    # the frames of a model that ships them.
    config_lib.validate_inference(dataclasses.replace(base.inference, frame_scales=(0,),
                                                      frame_min_weight=0.1))
    for bad in (-0.1, 1.0):
        with pytest.raises(ConfigError, match=r"frame_min_weight must be in \[0, 1\)"):
            config_lib.validate_inference(dataclasses.replace(
                base.inference, frame_flips=4, frame_min_weight=bad))
    with pytest.raises(ConfigError, match="names a scale twice"):
        config_lib.validate_inference(dataclasses.replace(base.inference, frame_flips=4,
                                                          frame_scales=(0, 0)))
    with pytest.raises(ConfigError, match="frame_scales must name scales in 0..1"):
        config_lib.validate(dataclasses.replace(base, inference=dataclasses.replace(
            base.inference, frame_flips=4, frame_scales=(2,))))
    parsed = config_lib.override(base, ["inference.frame_flips=4", "inference.frame_scales=0"])
    assert parsed.inference.frame_scales == (0,)
    config_lib.validate(parsed)


def test_apply_in_frames_takes_one_or_four_frames_per_scale():
    from jaxnormals import inference_nets

    variables = perturbed_variables(CONFIG)
    patches = jnp.asarray(blob_patches(np.random.default_rng(7), 4, CONFIG))
    for bad in [(2, 1), (4,), (4, 4, 1)]:
        with pytest.raises(ValueError, match="frames_per_scale must give 1 or 4 per scale"):
            inference_nets.apply_in_frames(variables, patches, CONFIG, None, None, bad)
    once, _ = inference_nets.apply_in_frames(variables, patches, CONFIG, None, None, (1, 1))
    plain, _ = nets.apply(variables, patches, config=CONFIG)
    assert np.max(angles_deg(once, plain)) < 0.01  # one frame each: the model itself


def test_prediction_options_refuse_a_scale_the_model_lacks():
    from jaxnormals.options import PredictOptions

    options = PredictOptions(settings=["inference.frame_flips=4", "inference.frame_scales=2"])
    model = config_lib.Config(model=CONFIG)
    assert options.inference(model.inference).frame_scales == (2,)  # no model: not checked
    with pytest.raises(InputError, match=r"--set: inference.frame_scales must name scales in "
                                         r"0..1 \(the model has 2\)"):
        options.inference(model.inference, model.model)
    fits = PredictOptions(settings=["inference.frame_flips=4", "inference.frame_scales=1"])
    assert fits.inference(model.inference, model.model).frame_scales == (1,)


def with_balanced_gate(variables, patches, config, spread=2.0):
    """`variables` with the gate's last layer rescaled so that on `patches` the two
    scales' logit difference has median 0 and standard deviation `spread`: the gate's
    weights then span (0, 1) instead of a random init's one-sided choice."""
    _, extras = nets.apply(variables, patches, config=config)
    dense = variables["params"]["gate"]["Dense_0"]
    logits = np.asarray(extras["scale_logits"])
    bias = np.asarray(dense["bias"])
    u = (logits[:, 0] - logits[:, 1]) - (bias[0] - bias[1])
    a = spread / np.std(u)
    new = {"kernel": dense["kernel"] * a,
           "bias": jnp.asarray([-a * np.median(u), 0.0], jnp.float32)}
    gate = dict(variables["params"]["gate"], Dense_0=new)
    return dict(variables, params=dict(variables["params"], gate=gate))


def test_min_weight_gives_the_frames_where_the_first_scale_has_weight():
    """Passing patches (the solver frame's gate gives the first scale more than the weight)
    get the four frames' output, the others the model's own; every bucket size of the
    switch is met (batch 64: 4, 16 and 64 rows) and none passing."""
    patches = jnp.asarray(blob_patches(np.random.default_rng(8), 64, CONFIG))
    variables = with_balanced_gate(perturbed_variables(CONFIG), patches, CONFIG)
    plain, e_plain = nets.apply(variables, patches, config=CONFIG)
    full, e_full = nets.apply_over_frames(variables, patches, config=CONFIG, frame_scales=(0,))
    small_weight = np.asarray(e_plain["scale_weights"])[:, 0]
    assert np.ptp(small_weight) > 0.1  # the gate tells these patches apart
    gated_fn = jax.jit(lambda p, w: nets.apply_over_frames(
        variables, p, config=CONFIG, frame_scales=(0,), min_weight=w), static_argnums=1)
    ranked = np.sort(small_weight)
    for passing in (0, 1, 3, 10, 40, 64):  # 64: min_weight 0, every patch without a switch
        # halfway between two patches' weights: jit's rounding does not move one across
        if passing in (0, 64):
            weight = (float(ranked[-1]) + 1.0) / 2 if passing == 0 else 0.0
        else:
            assert ranked[-passing] - ranked[-1 - passing] > 1e-4  # no near-tie at the cut
            weight = float(ranked[-1 - passing] + ranked[-passing]) / 2
        gated, e_gated = gated_fn(patches, weight)
        passes = small_weight > weight
        assert passes.sum() == passing
        assert np.max(angles_deg(gated[passes], full[passes]), initial=0) < 0.01
        assert np.max(angles_deg(gated[~passes], plain[~passes]), initial=0) < 0.01
        np.testing.assert_allclose(np.asarray(e_gated["scale_weights"])[passes],
                                   np.asarray(e_full["scale_weights"])[passes], atol=1e-5)
        np.testing.assert_allclose(np.asarray(e_gated["scale_weights"])[~passes],
                                   np.asarray(e_plain["scale_weights"])[~passes], atol=1e-5)
    # the frames change the answer here, so the two groups above tell the rule apart
    assert np.max(angles_deg(full, plain)) > 0.5
    with pytest.raises(InputError, match=r"min_weight must be in \[0, 1\)"):
        nets.apply_over_frames(variables, patches, config=CONFIG, min_weight=1.0)


def test_without_logits_the_frames_give_the_same_normals():
    patches = jnp.asarray(blob_patches(np.random.default_rng(9), 16, CONFIG))
    variables = with_balanced_gate(perturbed_variables(CONFIG), patches, CONFIG)
    for weight in (0.0, 0.3):
        kept, e_kept = nets.apply_over_frames(variables, patches, config=CONFIG,
                                              frame_scales=(0,), min_weight=weight)
        fast, e_fast = nets.apply_over_frames(variables, patches, config=CONFIG,
                                              frame_scales=(0,), min_weight=weight,
                                              with_logits=False)
        assert np.max(angles_deg(kept, fast)) < 1e-4
        np.testing.assert_allclose(e_kept["scale_weights"], e_fast["scale_weights"], atol=1e-6)
    _, e_plain = nets.apply(variables, patches, config=CONFIG)
    np.testing.assert_allclose(e_fast["point_logits"], e_plain["point_logits"], atol=1e-5)


def test_run_network_reads_frame_min_weight_and_one_frame_turns_frames_off():
    config = dataclasses.replace(config_lib.Config(), model=CONFIG)
    gated = dataclasses.replace(config, inference=dataclasses.replace(
        config.inference, frame_flips=4, frame_scales=(0,), frame_min_weight=0.999))
    points = (np.random.default_rng(10).normal(size=(4000, 3)) * [1.0, 0.6, 0.05]
              ).astype(np.float32)
    query = np.argsort(np.linalg.norm(points, axis=1))[:12]
    first = run_network(Model(config, perturbed_variables(CONFIG)), points, query,
                        keep_patches=True)
    variables = with_balanced_gate(perturbed_variables(CONFIG), jnp.asarray(first.patches),
                                   CONFIG)
    model = Model(gated, variables)
    plain = run_network(Model(config, variables), points, query)
    everywhere = run_network(model, points, query,
                             settings=inference(model, frame_min_weight=0.0))
    assert np.max(angles_deg(everywhere.normals, plain.normals)) > 0.5
    weight = float(np.median(plain.scale_weights[:, 0]))
    passing = plain.scale_weights[:, 0] > weight
    assert 0 < passing.sum() < passing.size
    half = run_network(model, points, query, settings=inference(model, frame_min_weight=weight))
    # other batches gather other patches beside each one: the same normals, to rounding
    # (one frame differs by 1.7e-6 here between these batch sizes)
    small_batches = run_network(model, points, query, batch_size=5,
                                settings=inference(model, frame_min_weight=weight))
    np.testing.assert_allclose(small_batches.normals, half.normals, atol=1e-5)
    assert np.max(angles_deg(half.normals[~passing], plain.normals[~passing])) < 0.01
    assert np.max(angles_deg(half.normals[passing], everywhere.normals[passing])) < 0.01
    none_pass = run_network(model, points, query)  # the model's 0.999
    assert np.max(angles_deg(none_pass.normals, plain.normals)) < 0.01
    one_frame = run_network(model, points, query, settings=inference(model, frame_flips=1))
    np.testing.assert_allclose(one_frame.normals, plain.normals, atol=1e-6)
    with pytest.raises(InputError, match="frame_min_weight must be in"):
        run_network(model, points, query, settings=inference(model, frame_min_weight=2.0))


def test_fast_preset_runs_one_frame():
    from jaxnormals.options import PredictOptions

    shipped = dataclasses.replace(config_lib.InferenceConfig(), frame_flips=4, frame_scales=(0,),
                                  frame_min_weight=0.1)
    assert PredictOptions(preset="fast").inference(shipped).frame_flips == 1
    assert PredictOptions(preset="exact").inference(shipped).frame_flips == 4
    assert PredictOptions(settings=["inference.frame_flips=1"]).inference(shipped).frame_flips == 1


KNN_CONFIG = tiny_model_config(scales=(0.02, 0.04), pca_frame=True, num_points=32,
                               neighbourhood="knn", neighbours=(8, 32))


def test_nearest_views_are_the_patches_the_sampler_cuts_at_those_counts():
    """A view of c points cut from the last scale's patch (all of its K nearest points) is
    the patch of the c nearest points that the sampler cuts from the cloud, to rounding."""
    from jaxnormals import inference_nets
    from jaxnormals.sampling import PatchSampler

    points = np.random.default_rng(11).normal(size=(3000, 3)) * [1.0, 0.6, 0.1]
    centres = np.arange(0, 3000, 97)
    rng = np.random.default_rng(0)
    large = PatchSampler.for_model(config_lib.Config(model=KNN_CONFIG), points).patches(
        centres, rng)[:, 1]
    views = inference_nets.nearest_views(jnp.asarray(large), (4, 8, 16))
    for count, view in zip((4, 8, 16), views, strict=True):
        config = config_lib.Config(model=dataclasses.replace(KNN_CONFIG, neighbours=(count, 32)))
        cut = PatchSampler.for_model(config, points).patches(centres, rng)[:, 0, :count]
        assert view.shape == (centres.size, count, 3)
        by_norm = lambda a: np.take_along_axis(  # noqa: E731
            np.asarray(a), np.argsort(np.linalg.norm(a, axis=-1), axis=1)[..., None], axis=1)
        np.testing.assert_allclose(by_norm(view), by_norm(cut), atol=1e-5)
        np.testing.assert_allclose(np.max(np.linalg.norm(view, axis=-1), axis=1), 1.0,
                                   atol=1e-6)  # in units of the count's own radius
    with pytest.raises(ValueError, match="view counts must be in 1..32"):
        inference_nets.nearest_views(jnp.asarray(large), (33,))


def knn_blob_patches(rng, batch, config):
    """Knn-like patches: each scale's points are the nearest of one blob (the small scale
    its first neighbours[0] tiled to K), each divided by its farthest point's distance."""
    blob = blob_patches(rng, batch, dataclasses.replace(config, num_points=config.num_points))
    large = blob[:, -1]
    large = large / np.max(np.linalg.norm(large, axis=-1), axis=1)[:, None, None]
    small = np.asarray(nets_views(large, (config.neighbours[0],))[0])
    tiled = np.tile(small, (1, config.num_points // config.neighbours[0], 1))
    return np.stack([tiled, large], axis=1).astype(np.float32)


def nets_views(large, counts):
    from jaxnormals import inference_nets

    return inference_nets.nearest_views(jnp.asarray(large, jnp.float32), counts)


def test_frames_at_several_neighbour_counts_are_the_mean_over_views():
    """frame_neighbours: the first scale at each count (cut from the large patch) in each of
    the four frames, the large scale in the solver's; each view's gate picks; the picked
    normals sign-aligned and averaged, and the gate weights averaged over the views."""
    config = KNN_CONFIG
    patches = jnp.asarray(knn_blob_patches(np.random.default_rng(12), 16, config))
    variables = with_balanced_gate(perturbed_variables(config), patches, config)
    counts = (4, 8, 16)
    # every view's normal is aligned with the model's own (the own count, solver's frame)
    reference = np.asarray(nets.apply(variables, patches, config=config)[0])
    normals, weights = [], []
    for view in nets_views(patches[:, 1], counts):
        tiled = jnp.tile(view, (1, config.num_points // view.shape[1], 1))
        view_patches = jnp.stack([tiled, patches[:, 1]], axis=1)
        for flip in nets.FRAME_FLIPS:
            signs = jnp.ones((16, 2, 3), jnp.float32).at[:, 0].set(jnp.asarray(flip))
            normal, extras = nets.apply(variables, view_patches, config=config,
                                        frame_signs=signs)
            normal = np.asarray(normal)
            normals.append(np.where(np.sum(normal * reference, -1, keepdims=True) < 0,
                                    -normal, normal))
            weights.append(np.asarray(extras["scale_weights"]))
    expected = np.sum(normals, axis=0)
    expected /= np.linalg.norm(expected, axis=-1, keepdims=True)
    got, extras = nets.apply_over_frames(variables, patches, config=config, frame_scales=(0,),
                                         neighbour_counts=counts, distinct_points=(8, 32))
    assert np.max(angles_deg(got, expected)) < 0.01
    np.testing.assert_allclose(extras["scale_weights"], np.mean(weights, axis=0), atol=1e-5)
    frames_only, e_frames = nets.apply_over_frames(variables, patches, config=config,
                                                   frame_scales=(0,), distinct_points=(8, 32))
    assert np.max(angles_deg(got, frames_only)) > 0.5  # the other counts change the answer
    own, e_own = nets.apply_over_frames(variables, patches, config=config, frame_scales=(0,),
                                        neighbour_counts=(8,), distinct_points=(8, 32))
    np.testing.assert_array_equal(own, frames_only)  # the own count alone: the frames only
    # the point logits are the own count's frames' mean
    np.testing.assert_allclose(extras["point_logits"], e_frames["point_logits"], atol=1e-6)
    # with min_weight the views run where the frames do; the others keep the model's own
    small_weight = np.asarray(nets.apply(variables, patches, config=config)[1]
                              ["scale_weights"])[:, 0]
    weight = float(np.median(small_weight))
    gated, _ = nets.apply_over_frames(variables, patches, config=config, frame_scales=(0,),
                                      neighbour_counts=counts, min_weight=weight,
                                      distinct_points=(8, 32))
    plain, _ = nets.apply(variables, patches, config=config, distinct_points=(8, 32))
    passes = small_weight > weight
    assert 0 < passes.sum() < passes.size
    assert np.max(angles_deg(gated[passes], got[passes])) < 0.01
    assert np.max(angles_deg(gated[~passes], plain[~passes])) < 0.01


def test_frame_neighbours_are_checked():
    base = config_lib.Config(model=KNN_CONFIG)

    def fits(**settings):
        inference = dataclasses.replace(base.inference, frame_flips=4, **settings)
        config_lib.validate(dataclasses.replace(base, inference=inference))

    fits(frame_scales=(0,), frame_neighbours=(4, 8, 16))
    for settings, message in [
            (dict(frame_scales=(0,), frame_neighbours=(4, 16)), "include the framed scale's own 8"),
            (dict(frame_scales=(0,), frame_neighbours=(8, 33)), r"in 3..32"),
            (dict(frame_scales=(), frame_neighbours=(4, 8)), "framed scales before the last"),
            (dict(frame_scales=(0,), frame_neighbours=(2, 8)), "distinct counts >= 3"),
            (dict(frame_scales=(0,), frame_neighbours=(8, 8)), "distinct counts >= 3")]:
        with pytest.raises(ConfigError, match=message):
            fits(**settings)
    ball = config_lib.Config(model=CONFIG)
    with pytest.raises(ConfigError, match="need a knn model"):
        config_lib.validate(dataclasses.replace(ball, inference=dataclasses.replace(
            ball.inference, frame_flips=4, frame_scales=(0,), frame_neighbours=(4, 8))))
    # inert with one frame, as the other frame settings
    config_lib.validate(dataclasses.replace(base, inference=dataclasses.replace(
        base.inference, frame_neighbours=(4, 16))))
    parsed = config_lib.override(base, ["inference.frame_flips=4", "inference.frame_scales=0",
                                        "inference.frame_neighbours=4,8,16"])
    assert parsed.inference.frame_neighbours == (4, 8, 16)
    with pytest.raises(InputError, match="include the framed scale's own 8"):
        nets.apply_over_frames(perturbed_variables(KNN_CONFIG), jnp.zeros((2, 2, 32, 3)),
                               config=KNN_CONFIG, frame_scales=(0,), neighbour_counts=(4,))


def test_run_network_reads_frame_neighbours():
    config = config_lib.Config(model=KNN_CONFIG)
    views = dataclasses.replace(config, inference=dataclasses.replace(
        config.inference, frame_flips=4, frame_scales=(0,), frame_neighbours=(4, 8, 16)))
    points = (np.random.default_rng(13).normal(size=(3000, 3)) * [1.0, 0.6, 0.05]
              ).astype(np.float32)
    query = np.arange(0, 3000, 50)
    first = run_network(Model(config, perturbed_variables(KNN_CONFIG)), points, query,
                        keep_patches=True)
    variables = with_balanced_gate(perturbed_variables(KNN_CONFIG), jnp.asarray(first.patches),
                                   KNN_CONFIG)
    pred = run_network(Model(views, variables), points, query, keep_patches=True)
    expected, _ = nets.apply_over_frames(variables, jnp.asarray(pred.patches),
                                         config=KNN_CONFIG, frame_scales=(0,),
                                         neighbour_counts=(4, 8, 16))
    assert np.max(angles_deg(pred.normals, expected)) < 0.01
    frames_only = run_network(Model(views, variables), points, query,
                              settings=dataclasses.replace(views.inference, frame_neighbours=()))
    assert np.max(angles_deg(pred.normals, frames_only.normals)) > 0.1
    with pytest.raises(InputError, match="frame_neighbours"):
        run_network(Model(views, variables), points, query,
                    settings=dataclasses.replace(views.inference, frame_neighbours=(4, 16)))


def test_frame_key_is_canonical():
    from jaxnormals.inference.prediction import FrameKey

    settings = config_lib.InferenceConfig()
    one = FrameKey.of(dataclasses.replace(settings, frame_flips=1, frame_scales=(1, 0),
                                          frame_min_weight=0.3, frame_neighbours=(72, 56)))
    assert one == FrameKey()  # one frame: the other settings do not change the network
    four = FrameKey.of(dataclasses.replace(settings, frame_flips=4, frame_scales=(1, 0),
                                           frame_min_weight=0.3, frame_neighbours=(72, 64, 56)))
    assert four == FrameKey(4, (0, 1), 0.3, (56, 64, 72))
    assert hash(four) == hash(FrameKey(4, (0, 1), 0.3, (56, 64, 72)))
