"""The inference layer: export/load, the shipped model's loading, averaging and radii,
deterministic chunked prediction, and its input checks."""

import dataclasses

import jax
import numpy as np
import pytest

from jaxnormals import inference
from jaxnormals.errors import CheckpointError, InputError
from jaxnormals.inference import average_models, load_model, random_model
from jaxnormals.options import PredictOptions
from jaxnormals.predict import estimate_normals
from tests.conftest import predict_with
from tests.conftest import unit_sphere as _sphere


def _normals(*args, **kwargs) -> np.ndarray:
    """The normals of `conftest.predict_with` (same arguments)."""
    return predict_with(*args, **kwargs).normals


def test_export_then_load_model_restores_the_variables(tiny, exported):
    back = load_model(exported)
    assert back.config == tiny.config
    same = jax.tree.map(lambda a, b: bool(np.array_equal(a, b)), tiny.variables, back.variables)
    assert all(jax.tree.leaves(same))
    pts = _sphere(500)
    np.testing.assert_array_equal(_normals(back, pts), _normals(tiny, pts))


def test_resolve_model_accepts_a_model_or_a_path(tiny, exported):
    assert inference.resolve_model(tiny) is tiny
    assert inference.resolve_model(str(exported)).config == tiny.config
    with pytest.raises(CheckpointError, match="does not exist"):
        inference.resolve_model(exported.parent / "nope")


def test_missing_shipped_weights_is_a_clear_error(monkeypatch, tmp_path):
    monkeypatch.setattr(inference.models, "default_model_path", lambda: tmp_path / "absent")
    with pytest.raises(CheckpointError, match="no shipped weights.*--ckpt RUN"):
        inference.load_default_model()
    with pytest.raises(CheckpointError, match="no shipped weights"):
        estimate_normals(_sphere(100))


def test_chunks_and_batch_sizes_give_the_same_normals(tiny):
    # A 200k-point cloud; a strided query keeps the test fast (the full query: slow test).
    pts = _sphere(200_000, seed=1)
    query = np.arange(0, pts.shape[0], 67)
    one_go = _normals(tiny, pts, query, batch_size=256)  # the model's chunk: the whole query
    assert tiny.config.inference.chunk_size >= query.size
    chunked = _normals(tiny, pts, query, "inference.chunk_size=1000", batch_size=256)
    np.testing.assert_array_equal(chunked, one_go)
    other_batch = _normals(tiny, pts, query, "inference.chunk_size=300", batch_size=100)
    np.testing.assert_allclose(other_batch, one_go, atol=1e-6)
    reseeded = _normals(tiny, pts, query, seed=1)
    assert np.abs(reseeded - one_go).max() > 1e-3  # the seed does drive the patches
    np.testing.assert_allclose(np.linalg.norm(one_go, axis=1), 1.0, atol=1e-5)


@pytest.mark.slow
def test_full_200k_cloud_in_chunks_equals_one_go(tiny):
    pts = _sphere(200_000, seed=1)
    one_go = _normals(tiny, pts, None, "inference.chunk_size=200000")
    chunked = _normals(tiny, pts, None, "inference.chunk_size=30000")
    np.testing.assert_array_equal(chunked, one_go)


def test_batches_are_fixed_size_and_cover_the_query(tiny):
    mc = tiny.config.model
    from jaxnormals.inference import block_batches

    pts = _sphere(1000)
    sampler = tiny.sampler(pts, pts)
    out = list(block_batches(sampler, np.arange(700), batch_size=96, seed=0,
                             with_labels=True))
    assert [c for c, _, _ in out] == [96] * 7 + [700 - 7 * 96]
    assert {b.shape for _, b, _ in out} == {(96, 1, mc.num_points, 3)}
    assert {y.shape for _, _, y in out} == {(96, 1, mc.num_points)}
    # Block b of the query is exactly sampler.sample(its 128 centres, default_rng([0, b])).
    patches = np.concatenate([b[:c] for c, b, _ in out])
    for block in range(6):
        centres = np.arange(128 * block, min(700, 128 * (block + 1)))
        want = sampler.sample(centres, np.random.default_rng([0, block]))
        np.testing.assert_array_equal(patches[centres], want.patches)


def test_predict_cloud_is_independent_of_batch_size_and_split(tiny):
    from jaxnormals.inference import BLOCK, run_network

    pts = _sphere(5000, seed=5)
    query = np.random.default_rng(6).permutation(5000)[:1000]
    ref = run_network(tiny, pts, query, batch_size=256, seed=3, normals=pts)
    for batch_size in (1000, 77, 128):
        other = run_network(tiny, pts, query, batch_size=batch_size, seed=3, normals=pts)
        np.testing.assert_array_equal(other.plane_labels, ref.plane_labels)  # same patches
        np.testing.assert_allclose(other.normals, ref.normals, atol=1e-6)
        np.testing.assert_allclose(other.point_logits, ref.point_logits, atol=1e-5)
        np.testing.assert_array_equal(other.selected_scale, ref.selected_scale)
    # Split at a block boundary, the second part told its first block: the same result.
    cut = 3 * BLOCK
    head = run_network(tiny, pts, query[:cut], seed=3, normals=pts)
    tail = run_network(tiny, pts, query[cut:], seed=3, normals=pts, block_start=3)
    np.testing.assert_array_equal(np.r_[head.plane_labels, tail.plane_labels],
                                  ref.plane_labels)
    np.testing.assert_allclose(np.r_[head.normals, tail.normals], ref.normals, atol=1e-6)
    # ... and without block_start the tail's patches differ (the block seeds matter).
    wrong = run_network(tiny, pts, query[cut:], seed=3, normals=pts)
    assert not np.array_equal(wrong.plane_labels, tail.plane_labels)
    assert ref.point_logits.shape == (1000, 1, tiny.config.model.num_points)
    no_gt = run_network(tiny, pts, query, seed=3)
    assert no_gt.point_logits is None and no_gt.plane_labels is None
    np.testing.assert_allclose(no_gt.normals, ref.normals, atol=1e-6)


def test_fewer_points_than_a_patch_still_work(tiny):
    rng = np.random.default_rng(2)
    pts = np.c_[rng.uniform(-1, 1, size=(10, 2)), np.zeros(10)]  # 10 < K = 64
    out = _normals(tiny, pts)
    assert out.shape == (10, 3) and np.isfinite(out).all()
    # Three far-apart points: every ball holds only its centre -> the PCA fallback, which
    # for three points is the normal of their plane x + y + z = 1.
    three = _normals(tiny, np.eye(3))
    np.testing.assert_allclose(np.abs(three), np.full((3, 3), 1 / np.sqrt(3)), atol=1e-5)


@pytest.mark.parametrize("points, match", [
    (np.zeros((0, 3)), "at least 3 points.*got 0"),
    (np.array([[0.0, 0, 0], [1, 1, 1]]), "at least 3 points.*got 2"),
    (np.ones((50, 3)), "zero extent"),
    (np.outer(np.linspace(0, 1, 50), [1.0, 2, 3]), "one line"),
    (np.r_[np.eye(3), [[np.nan, 0, 0]]], r"point 3"),
    (np.zeros((5, 2)), "shape"),
])
def test_bad_clouds_give_clear_errors(tiny, points, match):
    with pytest.raises(InputError, match=match):
        inference.cloud_normals(tiny, points, name="cloud.xyz")


def test_one_prediction_checks_the_cloud_once(tiny, tiny_knn, monkeypatch):
    """`cloud_normals` checks the cloud and hands the checked points to its sampler, which
    does not check them again (each check is a pass over the whole cloud)."""
    from jaxnormals import baselines, checks
    from jaxnormals.inference import stages
    from jaxnormals.sampling import patches

    calls = []

    def counted(*args, **kwargs):
        calls.append(kwargs)
        return checks.check_cloud(*args, **kwargs)

    for module in (stages, patches, baselines):
        monkeypatch.setattr(module, "check_cloud", counted)
    pts = _sphere(2000)  # dense enough that no ball is empty (no PCA fallback)
    for model, options in ((tiny, PredictOptions()), (tiny_knn, PredictOptions()),
                           (tiny, PredictOptions(neighbourhood="radius:0.2"))):
        calls.clear()
        inference.cloud_normals(model, pts, options)
        assert len(calls) == 1 and calls[0].get("plane"), (model.name, options, calls)
    # a sampler made on its own still checks its cloud
    calls.clear()
    with pytest.raises(InputError, match="zero extent"):
        tiny.sampler(np.ones((50, 3)))
    assert len(calls) == 1


def test_bad_arguments(tiny):
    pts = _sphere(100)
    for settings, options, match in [((), {"batch_size": 0}, "batch_size"),
                                     ((), {"seed": -1}, "seed"),
                                     (("inference.chunk_size=0",), {}, "chunk_size")]:
        with pytest.raises(InputError, match=match):
            _normals(tiny, pts, None, *settings, **options)
    with pytest.raises(InputError, match="query_indices"):
        _normals(tiny, pts, np.zeros(0, dtype=int))


def test_average_models_is_the_leafwise_mean(tiny):
    other = random_model(tiny.config, seed=1)
    soup = average_models([tiny, other], name="soup")
    assert soup.name == "soup" and soup.config == tiny.config
    leaves = zip(jax.tree.leaves(tiny.variables), jax.tree.leaves(other.variables),
                 jax.tree.leaves(soup.variables), strict=True)
    for a, b, m in leaves:
        assert m.dtype == np.asarray(a).dtype
        np.testing.assert_allclose(m, (np.asarray(a, np.float64) + b) / 2, rtol=1e-6, atol=1e-7)
    # The two random inits differ, so the mean is a third model (zero biases aside).
    assert any(not np.allclose(a, m) for a, m in zip(jax.tree.leaves(tiny.variables["params"]),
                                                     jax.tree.leaves(soup.variables["params"]),
                                                     strict=True))
    # The average of a model with itself predicts exactly what the model does.
    pts = _sphere(400)
    np.testing.assert_array_equal(_normals(average_models([tiny, tiny]), pts),
                                  _normals(tiny, pts))


def test_average_models_refuses_other_architectures_and_radii(tiny):
    from jaxnormals.inference import at_radii

    with pytest.raises(InputError, match="at least one"):
        average_models([])
    wider = dataclasses.replace(tiny.config, model=dataclasses.replace(
        tiny.config.model, head_widths=(8, 4)))
    with pytest.raises(InputError, match="architectures or patch radii differ"):
        average_models([tiny, random_model(wider)])
    moved = at_radii(tiny, tuple(s * 2 for s in tiny.scales))
    with pytest.raises(InputError, match="architectures or patch radii differ"):
        average_models([tiny, moved])


def test_fast_bf16_reads_the_platform_and_the_cpu_flags():
    from jaxnormals.inference import fast_bf16

    assert fast_bf16("gpu") and fast_bf16("tpu")
    assert fast_bf16("cpu", "flags : fpu sse2 avx512f amx_bf16 amx_tile")
    assert fast_bf16("cpu", "flags : fpu avx512_bf16")
    assert not fast_bf16("cpu", "flags : fpu sse2 avx2 avx512f")
    assert not fast_bf16("cpu", "")


def test_the_compute_dtype_reaches_the_network(tiny, monkeypatch):
    from jaxnormals.inference import Model, compute_dtype
    from jaxnormals.inference import prediction as prediction_module

    points = _sphere(3000)
    query = np.arange(0, 3000, 7)
    no_tiers = ("inference.fast_variation=0.0", "inference.wide_variation=0.0")
    model_dtype = _normals(tiny, points, query, *no_tiers)
    f32 = _normals(tiny, points, query, *no_tiers, dtype="float32")
    bf16 = _normals(tiny, points, query, *no_tiers, dtype="bfloat16")
    np.testing.assert_array_equal(model_dtype, f32)            # tiny's model.dtype
    cos = np.abs(np.sum(f32.astype(np.float64) * bf16, axis=1))
    assert not np.array_equal(f32, bf16) and np.degrees(np.arccos(np.clip(cos, 0, 1))).mean() < 2
    # "auto" follows the hardware; the model's inference.dtype is the default
    auto = Model(dataclasses.replace(tiny.config, inference=dataclasses.replace(
        tiny.config.inference, dtype="auto")), tiny.variables, "auto")
    for fast, expected in ((True, bf16), (False, f32)):
        monkeypatch.setattr(prediction_module, "fast_bf16", lambda fast=fast: fast)
        assert compute_dtype(auto) == ("bfloat16" if fast else "float32")
        np.testing.assert_array_equal(
            _normals(auto, points, query, *no_tiers), expected)
    with pytest.raises(InputError, match="dtype must be one of"):
        _normals(tiny, points, query, dtype="half")


def test_inference_dtype_is_checked_in_configs_and_files(tmp_path):
    from jaxnormals import config, predict

    with pytest.raises(config.ConfigError, match="inference.dtype must be one of"):
        config.validate(dataclasses.replace(config.Config(), inference=config.InferenceConfig(
            dtype="half")))
    cloud = tmp_path / "c.xyz"
    np.savetxt(cloud, _sphere(100))
    with pytest.raises(InputError, match="dtype must be one of"):
        predict.write_normals([cloud], tmp_path / "out.xyz", predict.PredictOptions(dtype="half"))
    assert not (tmp_path / "out.xyz").exists()
