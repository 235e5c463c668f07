"""The networks: sizes, invariances, identities and the multi-scale composition."""

import dataclasses
import re
import types

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from jaxnormals import nets, netsize
from jaxnormals.config import ModelConfig
from jaxnormals.errors import InputError
from jaxnormals.losses import multitask_loss
from tests.conftest import plane_patches, tiny_model_config


@pytest.mark.parametrize("config", [
    ModelConfig(),
    ModelConfig(scales=(0.01, 0.03, 0.05), feature_transform=True),
    tiny_model_config(plane_classifier=False, pooling="mean"),
    tiny_model_config(scales=(0.02, 0.04), pooling="plane_weighted"),
], ids=["paper-single", "paper-multi-ft", "tiny-ablation", "tiny-multi-weighted"])
def test_param_count_matches_widths(config):
    variables = nets.init(jax.random.key(0), config)
    assert netsize.count_params(variables["params"]) == netsize.expected_param_count(config)


def test_paper_single_scale_size():
    # Hand count of the widths in ../shared/docs/METHOD.md (QSTN + backbone + classifier + head).
    assert netsize.expected_param_count(ModelConfig()) == 2_335_624


def test_transformer_is_identity_at_init():
    config = tiny_model_config(scales=(0.02, 0.05), feature_transform=True)
    variables = nets.init(jax.random.key(1), config)
    patches, _ = plane_patches(np.random.default_rng(0), 5, 2, config.num_points)
    _, extras = nets.apply(variables, jnp.asarray(patches), config=config)
    np.testing.assert_allclose(extras["rotations"], np.broadcast_to(np.eye(3), (5, 2, 3, 3)),
                               atol=1e-6)


@pytest.mark.parametrize("train", [False, True])
def test_invariant_to_point_order(train):
    config = tiny_model_config(scales=(0.02, 0.05), pooling="plane_weighted")
    variables = nets.init(jax.random.key(2), config)
    patches, _ = plane_patches(np.random.default_rng(1), 6, 2, config.num_points)
    perm = np.random.default_rng(2).permutation(config.num_points)
    run = jax.jit(lambda p: nets.apply(variables, p, config=config, train=train))
    n1, e1 = run(jnp.asarray(patches))
    n2, e2 = run(jnp.asarray(patches[:, :, perm]))
    np.testing.assert_allclose(n1, n2, atol=1e-5)
    np.testing.assert_allclose(e1["point_logits"][..., perm], e2["point_logits"], atol=1e-4)
    np.testing.assert_allclose(np.linalg.norm(n1, axis=-1), 1.0, atol=1e-5)


def test_multiscale_selects_highest_weight_scale():
    config = tiny_model_config(scales=(0.01, 0.03, 0.05))
    variables = nets.init(jax.random.key(3), config)
    patches, _ = plane_patches(np.random.default_rng(3), 16, 3, config.num_points)
    normal, extras = nets.apply(variables, jnp.asarray(patches), config=config)
    best = np.argmax(np.asarray(extras["scale_weights"]), axis=1)
    np.testing.assert_array_equal(extras["selected_scale"], best)
    np.testing.assert_allclose(normal, np.asarray(extras["scale_normals"])[np.arange(16), best])
    np.testing.assert_allclose(np.sum(extras["scale_weights"], axis=1), 1.0, atol=1e-6)


@pytest.mark.parametrize("train", [False, True])
def test_stacked_vmap_equals_separate_subnetworks(train):
    scales = (0.01, 0.03, 0.05)
    multi_cfg = tiny_model_config(scales=scales)
    singles = [nets.init(jax.random.key(10 + s), tiny_model_config(scales=(scale,)))
               for s, scale in enumerate(scales)]
    multi = nets.stack_subnetworks(singles, nets.init(jax.random.key(9), multi_cfg))
    patches = jnp.asarray(plane_patches(np.random.default_rng(4), 8, 3, multi_cfg.num_points)[0])
    _, extras = nets.apply(multi, patches, config=multi_cfg, train=train)
    for s, scale in enumerate(scales):
        one = tiny_model_config(scales=(scale,))
        normal, single_extras = nets.apply(singles[s], patches[:, s:s + 1], config=one,
                                           train=train)
        np.testing.assert_allclose(extras["scale_normals"][:, s], normal, atol=1e-5)
        np.testing.assert_allclose(extras["point_logits"][:, s],
                                   single_extras["point_logits"][:, 0], atol=1e-4)


def test_added_scales_start_as_the_trained_model():
    """A 2-scale model grown to 3 (nets.add_scales): the new subnetwork is the last one, the
    gate gives it the last scale's logit without reading its features, so whatever the new
    scale's patch the old scales' logits and the selected normal are the old model's."""
    two_cfg = tiny_model_config(scales=(0.02, 0.04))
    three_cfg = tiny_model_config(scales=(0.02, 0.04, 0.06))
    two = nets.init(jax.random.key(5), two_cfg)
    # Make the gate non-trivial so that both scales are selected somewhere.
    two["params"]["gate"] = jax.tree.map(
        lambda x: x + 0.3 * jax.random.normal(jax.random.key(6), x.shape), two["params"]["gate"])
    rng = np.random.default_rng(7)
    patches = plane_patches(rng, 32, 3, three_cfg.num_points)[0]
    patches[:, 2] = rng.normal(size=patches[:, 2].shape).astype(np.float32)  # any patch
    logits = np.asarray(nets.apply(two, jnp.asarray(patches[:, :2]), config=two_cfg)[1][
        "scale_logits"])
    bias = two["params"]["gate"]["Dense_0"]["bias"]  # the median patch now sits between
    two["params"]["gate"]["Dense_0"]["bias"] = bias.at[1].add(
        -np.median(logits[:, 1] - logits[:, 0]))
    three = nets.add_scales(two, 3)
    assert netsize.count_params(three["params"]) == netsize.expected_param_count(three_cfg)
    normal2, extras2 = nets.apply(two, jnp.asarray(patches[:, :2]), config=two_cfg)
    normal3, extras3 = nets.apply(three, jnp.asarray(patches), config=three_cfg)
    w2, w3 = np.asarray(extras2["scale_weights"]), np.asarray(extras3["scale_weights"])
    assert 0 < np.sum(np.argmax(w2, axis=1)) < 32  # both old scales are chosen somewhere
    np.testing.assert_array_equal(extras3["selected_scale"], extras2["selected_scale"])
    np.testing.assert_allclose(normal3, normal2, atol=1e-6)
    l2, l3 = np.asarray(extras2["scale_logits"]), np.asarray(extras3["scale_logits"])
    np.testing.assert_allclose(l3[:, :2], l2, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(l3[:, 2], l3[:, 1])
    np.testing.assert_array_equal(w3[:, 2], w3[:, 1])
    np.testing.assert_allclose(extras3["scale_normals"][:, 1], extras2["scale_normals"][:, 1],
                               atol=1e-6)
    with pytest.raises(ValueError, match="must be larger"):
        nets.add_scales(three, 3)


def test_bad_patch_shape_is_a_clear_error():
    config = tiny_model_config()
    variables = nets.init(jax.random.key(0), config)
    with pytest.raises(InputError, match=r"\(B, 1, 64, 3\)"):
        nets.apply(variables, jnp.zeros((4, 64, 3)), config=config)
    with pytest.raises(InputError, match="float"):
        nets.apply(variables, jnp.zeros((4, 1, 64, 3), jnp.int32), config=config)


def test_bfloat16_compute_keeps_float32_outputs_and_params():
    config = tiny_model_config(dtype="bfloat16")
    variables = nets.init(jax.random.key(0), config)
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(variables["params"]))
    patches, normals = plane_patches(np.random.default_rng(5), 4, 1, config.num_points)
    normal, _ = nets.apply(variables, jnp.asarray(patches), config=config)
    assert normal.dtype == jnp.float32


def test_bfloat16_inference_products_accumulate_in_float32():
    """bf16 x bf16 -> f32 products (rounded to bf16 after the bias): XLA's CPU dot with a
    bf16 output is much slower on the network's shapes (bench/xla_cpu_flags.py)."""
    config = tiny_model_config(dtype="bfloat16", scales=(0.02, 0.05))
    variables = jax.eval_shape(lambda: nets.init(jax.random.key(0), config))
    patches = jax.ShapeDtypeStruct((4, 2, config.num_points, 3), jnp.float32)
    text = str(jax.make_jaxpr(lambda v, p: nets.apply(v, p, config=config))(variables, patches))
    outputs = re.findall(r":(\w+)\[([\d,]*)\] = dot_general", text)
    assert len(outputs) >= 10
    # Only the classifier's 1-wide logit layer (a flax Dense, as in training) keeps bf16.
    assert {(dtype, shape.split(",")[-1]) for dtype, shape in outputs if dtype == "bf16"} <= {
        ("bf16", "1")}


def _train_gradients(config, patches, batch):
    variables = nets.init(jax.random.key(0), dataclasses.replace(config, dtype="float32"))

    def loss_fn(params):
        _, extras = nets.apply({"params": params, "batch_stats": variables["batch_stats"]},
                               patches, config=config, train=True)
        return multitask_loss(extras, batch)[0]

    return jax.jit(jax.grad(loss_fn))(variables["params"])


def test_bfloat16_training_is_float32_training_with_bf16_rounded_products():
    """In training, bf16 means bf16 x bf16 -> f32 products forward and backward
    (precision.bf16_matmul) with float32 activations: the gradient points where float32's
    does, and no product has a bf16 output. (Per parameter the two differ by up to ~2x what
    a 0.1% change of the patches does to float32's own gradient: max pooling's arg-max
    rows move.)"""
    config = tiny_model_config(dtype="bfloat16", scales=(0.02, 0.05))
    rng = np.random.default_rng(8)
    patches, normals = plane_patches(rng, 16, 2, config.num_points)
    labels = (patches[..., 0] > 0).astype(np.float32)
    batch = types.SimpleNamespace(normals=jnp.asarray(normals), plane_labels=jnp.asarray(labels))
    patches = jnp.asarray(patches)
    got = _train_gradients(config, patches, batch)
    want = _train_gradients(dataclasses.replace(config, dtype="float32"), patches, batch)
    got_flat, want_flat = (np.concatenate([np.ravel(a) for a in jax.tree.leaves(t)])
                           for t in (got, want))
    cosine = got_flat @ want_flat / np.linalg.norm(got_flat) / np.linalg.norm(want_flat)
    assert 0.95 < cosine < 1.0 - 1e-6, cosine  # close, and not float32's: products rounded

    variables = nets.init(jax.random.key(0), config)

    def gradient(params):
        return jax.grad(lambda p: multitask_loss(nets.apply(
            {"params": p, "batch_stats": variables["batch_stats"]}, patches, config=config,
            train=True)[1], batch)[0])(params)

    text = jax.jit(gradient).lower(variables["params"]).as_text()
    products = re.findall(r"stablehlo\.dot_general .*?: \(tensor<[^>]*x(\w+)>, "
                          r"tensor<[^>]*x(\w+)>\) -> tensor<[^>]*x(\w+)>", text)
    assert len(products) >= 30  # forward and backward
    assert not [p for p in products if p[2] == "bf16"]
    # The products of the per-point layers, forward and input gradient, are bf16 x bf16.
    assert len([p for p in products if p[:2] == ("bf16", "bf16")]) >= 20


def test_overfits_one_batch():
    """The pieces train together: the loss on one fixed batch falls by 10x."""
    config = tiny_model_config()
    rng = np.random.default_rng(6)
    patches, normals = plane_patches(rng, 32, 1, config.num_points)
    labels = (rng.random((32, 1, config.num_points)) < 0.5).astype(np.float32)
    # Labels the classifier can learn: points on one side of the patch's local x axis.
    labels = (patches[..., 0] > 0).astype(np.float32)
    batch = types.SimpleNamespace(normals=jnp.asarray(normals), plane_labels=jnp.asarray(labels))
    variables = nets.init(jax.random.key(0), config)
    opt = optax.adam(3e-3)
    state = (variables["params"], variables["batch_stats"], opt.init(variables["params"]))

    @jax.jit
    def step(state):
        params, stats, opt_state = state

        def loss_fn(p):
            _, extras = nets.apply({"params": p, "batch_stats": stats}, jnp.asarray(patches),
                                   config=config, train=True)
            loss, _ = multitask_loss(extras, batch)
            return loss, extras["batch_stats"]

        (loss, new_stats), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
        updates, opt_state = opt.update(grads, opt_state, params)
        return (optax.apply_updates(params, updates), new_stats, opt_state), loss

    losses = []
    for _ in range(300):
        state, loss = step(state)
        losses.append(float(loss))
    assert np.all(np.isfinite(losses))
    assert min(losses[-20:]) < losses[0] / 10, (losses[0], losses[-20:])
