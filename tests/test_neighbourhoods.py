"""Density-following patches (model.neighbourhood="knn") and the neighbourhood overrides."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from jaxnormals.config import Config, ConfigError, knn_neighbour_counts, load_preset, validate
from jaxnormals.errors import InputError
from jaxnormals.inference import (
    Model,
    cloud_normals,
    load_default_model,
    random_model,
    run_network,
)
from jaxnormals.options import PredictOptions
from jaxnormals.sampling import PatchSampler

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def _summary(model: Model, points, query=None, **options) -> dict:
    """The summary of `cloud_normals` with ``PredictOptions(**options)``."""
    return cloud_normals(model, points, PredictOptions(**options), query_indices=query).summary


def _knn(model: Model, **fields) -> Model:
    mc = dataclasses.replace(model.config.model, neighbourhood="knn", **fields)
    return Model(dataclasses.replace(model.config, model=mc), model.variables, "knn")


@pytest.fixture(scope="module")
def tiny_knn():
    return _knn(random_model(load_preset(CONFIGS / "tiny.py"), seed=0), neighbours=(48,))


def _noisy_sphere(n, sigma, seed=0):
    rng = np.random.default_rng(seed)
    p = rng.standard_normal((n, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    return p + rng.standard_normal((n, 3)) * sigma * 2 * np.sqrt(3), p.copy()


def _angles(a, b):
    """Unoriented angles in degrees, in float64 (float32 dot products of equal unit vectors
    read up to 0.04 degrees)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    cos = np.abs(np.sum(a * b, axis=1)) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
    return np.degrees(np.arccos(np.clip(cos, 0, 1)))


def test_a_knn_patch_on_a_uniform_grid_holds_exactly_its_k_nearest_points():
    g = np.arange(30, dtype=np.float64)
    grid = np.stack(np.meshgrid(g, g, [0.0], indexing="ij"), -1).reshape(-1, 3)
    k = 40
    sampler = PatchSampler(grid, scales=(0.05,), num_points=k, neighbourhood="knn",
                           neighbours=(k,))
    centres = np.array([15 * 30 + 15, 0, 29 * 30 + 29])
    idx = sampler.point_indices(centres, np.random.default_rng(0))
    patches = sampler.patches(centres, np.random.default_rng(0))
    for row, c in enumerate(centres):
        chosen = idx[row, 0]
        assert len(set(chosen.tolist())) == k                      # K distinct points
        d = np.linalg.norm(grid - grid[c], axis=1)
        assert np.sort(d[chosen]).max() <= np.sort(d)[k - 1] + 1e-12  # the K nearest
        # divided by the distance to the K-th: the farthest point lies on the unit sphere
        assert np.isclose(np.linalg.norm(patches[row, 0], axis=1).max(), 1.0)


def test_smaller_neighbourhoods_than_k_resample_and_clouds_smaller_than_k_use_all_points():
    rng = np.random.default_rng(0)
    pts = rng.standard_normal((30, 3))
    sampler = PatchSampler(pts, scales=(0.03, 0.04), num_points=64, neighbourhood="knn",
                           neighbours=(10, 500))
    assert sampler.neighbours == (10, 30)
    idx = sampler.point_indices(np.arange(5), np.random.default_rng(1))
    assert idx.shape == (5, 2, 64)
    d = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    for row in range(5):
        assert set(idx[row, 0]) <= set(np.argsort(d[row])[:10].tolist())
        assert len(set(idx[row, 1].tolist())) == 30


def test_knn_patches_ignore_translation_rescaling_and_far_stray_points():
    pts, _ = _noisy_sphere(3000, 0.002)
    kw = dict(scales=(0.03, 0.04), num_points=64, neighbourhood="knn", neighbours=(64, 100))
    query = np.arange(0, 3000, 7)
    ref = PatchSampler(pts, **kw).patches(query, np.random.default_rng(4))
    moved = PatchSampler(pts * 250.0 + 1e4, **kw).patches(query, np.random.default_rng(4))
    np.testing.assert_allclose(moved, ref, atol=2e-5)
    far = np.random.default_rng(9).standard_normal((20, 3)) * 1e3
    stray = PatchSampler(np.concatenate([pts, far]), **kw).patches(query,
                                                                   np.random.default_rng(4))
    np.testing.assert_array_equal(stray, ref)
    # the paper's rule is not invariant to strays: the bounding box, hence every radius, grows
    bbox = dict(scales=(0.03, 0.04), num_points=64)
    assert not np.allclose(PatchSampler(np.concatenate([pts, far]), **bbox).patches(
        query, np.random.default_rng(4)), PatchSampler(pts, **bbox).patches(
        query, np.random.default_rng(4)), atol=1e-3)


def test_far_stray_points_leave_the_other_normals_unchanged(tiny_knn):
    pts, _ = _noisy_sphere(4000, 0.003)
    far = np.random.default_rng(3).standard_normal((20, 3)) * 100
    query = np.arange(1000)
    ref = cloud_normals(tiny_knn, pts, query_indices=query).normals
    with_strays = cloud_normals(tiny_knn, np.concatenate([pts, far]), query_indices=query).normals
    np.testing.assert_array_equal(with_strays, ref)  # the same patches, so the same bits


def test_far_stray_points_leave_a_whole_cloud_unchanged_without_the_shared_tier(tiny_knn):
    # The network everywhere, then the neighbour filter: no patch and no neighbour list of a
    # cloud point changes, so neither does its normal; the shared tier's anchors follow the
    # tree's leaf order, which the strays change (docs/NEIGHBOURHOODS.md).
    pts, _ = _noisy_sphere(3000, 0.003)
    far = np.random.default_rng(5).standard_normal((20, 3)) * 100
    options = PredictOptions(preset="exact", settings=("inference.filter_neighbours=12",))
    ref = cloud_normals(tiny_knn, pts, options)
    with_strays = cloud_normals(tiny_knn, np.concatenate([pts, far]), options)
    assert ref.summary["shares"].get("network", 0.0) == 1.0
    np.testing.assert_array_equal(with_strays.normals[:3000], ref.normals)


def test_rescaled_or_translated_clouds_get_the_same_normals(tiny_knn):
    pts, _ = _noisy_sphere(4000, 0.003)
    query = np.arange(0, 4000, 5)
    ref = cloud_normals(tiny_knn, pts, query_indices=query).normals
    for moved in (pts * 1000.0, pts * 1e-3, pts + 1e5, pts * 37.0 - 250.0):
        moved_normals = cloud_normals(tiny_knn, moved, query_indices=query).normals
        assert _angles(ref, moved_normals).max() < 0.05


def test_a_noisy_10k_sphere_gets_normals_within_a_few_degrees():
    pts, truth = _noisy_sphere(10_000, 0.005)
    query = np.arange(0, 10_000, 10)
    # the shipped network with knn patches (its own rule once the shipped model is knn)
    normals = cloud_normals(load_default_model(), pts, PredictOptions(neighbourhood="knn:256"),
                            query_indices=query).normals
    rmse = np.sqrt(np.mean(_angles(normals, truth[query]) ** 2))
    assert rmse < 4.0, rmse


def test_the_neighbourhood_overrides_and_summary(tiny_knn):
    pts, _ = _noisy_sphere(4000, 0.0)
    summary = _summary(tiny_knn, pts, np.arange(200))
    assert summary["rule"] == "knn 48" and summary["points"] == [48]
    assert summary["warnings"] == []
    summary = _summary(tiny_knn, pts, np.arange(200), neighbourhood="radius:0.2")
    assert summary["rule"].startswith("radius ") and np.isclose(summary["radii"][0], 0.2)
    summary = _summary(tiny_knn, pts, np.arange(200), neighbourhood="knn:100")
    assert summary["rule"] == "knn 100"
    # a radius that holds a handful of points warns and says what to do
    summary = _summary(tiny_knn, pts, np.arange(200), neighbourhood="radius:0.02")
    assert any("too sparse" in w and "radius:R" in w for w in summary["warnings"])
    with pytest.raises(InputError, match="radius:R needs a finite R > 0"):
        _summary(tiny_knn, pts, neighbourhood="radius:-1.0")
    with pytest.raises(InputError, match="knn:K needs an integer K >= 3"):
        _summary(tiny_knn, pts, neighbourhood="knn:2")
    # one neighbourhood is one value; the sampler refuses a radius and a count together
    with pytest.raises(InputError, match="not both"):
        tiny_knn.sampler(pts, radius=0.1, neighbours=50)


def test_a_small_cloud_warns_that_patches_span_it(tiny_knn):
    pts, _ = _noisy_sphere(200, 0.0)
    summary = _summary(tiny_knn, pts)
    assert any("only 200 points" in w for w in summary["warnings"])


def test_knn_counts_follow_the_scales_and_are_validated():
    cfg = Config()
    mc = dataclasses.replace(cfg.model, scales=(0.03, 0.04), neighbourhood="knn")
    assert knn_neighbour_counts(mc) == (256, 455)
    assert knn_neighbour_counts(dataclasses.replace(mc, neighbours=(100, 200))) == (100, 200)
    with pytest.raises(ConfigError, match="one count >= 1 per scale"):
        validate(dataclasses.replace(cfg, model=dataclasses.replace(mc, neighbours=(5,))))
    with pytest.raises(ConfigError, match="model.neighbourhood must be one of"):
        validate(dataclasses.replace(cfg, model=dataclasses.replace(mc, neighbourhood="ball")))
    with pytest.raises(InputError, match="one neighbour count >= 1 per scale"):
        PatchSampler(np.random.default_rng(0).standard_normal((50, 3)), scales=(0.03,),
                     neighbourhood="knn", neighbours=(0,))


def test_distinct_points_are_the_knn_counts_that_divide_k_and_lead_each_patch():
    rng = np.random.default_rng(3)
    pts = rng.standard_normal((400, 3))
    sampler = PatchSampler(pts, scales=(0.02, 0.03, 0.04), num_points=64,
                           neighbourhood="knn", neighbours=(16, 48, 100))
    assert sampler.distinct_points == (16, 64, 64)  # 48 does not divide 64; 100 >= 64
    idx = sampler.point_indices(np.arange(7), np.random.default_rng(0))
    first = idx[:, 0, :16]
    np.testing.assert_array_equal(idx[:, 0], np.tile(first, (1, 4)))  # tiled, in order
    assert all(len(set(row.tolist())) == 16 for row in first)
    bbox = PatchSampler(pts, scales=(0.2,), num_points=64)
    assert bbox.distinct_points == (64,)


def test_prediction_on_distinct_points_equals_the_network_on_tiled_patches():
    # The fast inference of K_s < K (each subnetwork on its K_s distinct points) must give
    # the network's output on the tiled K-point patches.
    from jaxnormals import nets

    tiny = load_preset(CONFIGS / "tiny.py")
    config = dataclasses.replace(tiny, model=dataclasses.replace(
        tiny.model, scales=(0.02, 0.04), neighbourhood="knn", neighbours=(8, 32), num_points=32))
    model = random_model(validate(config), seed=4)
    rng = np.random.default_rng(5)
    pts, _ = _noisy_sphere(3000, 0.002)
    sampler = model.sampler(pts)
    assert sampler.distinct_points == (8, 32)
    patches = sampler.patches(rng.choice(3000, 40, replace=False), rng)
    mc = model.config.model
    full, full_extras = nets.apply(model.variables, patches, config=mc)
    fast, fast_extras = nets.apply(model.variables, patches, config=mc,
                                   distinct_points=sampler.distinct_points)
    assert _angles(full, fast).max() < 1e-3
    for key in ("scale_weights", "point_logits", "scale_normals"):
        np.testing.assert_allclose(fast_extras[key], full_extras[key], atol=1e-4)
    # ... and it is a real shortcut: on untiled patches the two differ.
    shuffled = patches.copy()
    shuffled[:, 0] = patches[:, 1]
    other, _ = nets.apply(model.variables, shuffled, config=mc, distinct_points=(8, 32))
    reference, _ = nets.apply(model.variables, shuffled, config=mc)
    assert _angles(other, reference).max() > 1e-2
    with pytest.raises(ValueError, match="divisor"):
        nets.apply(model.variables, patches, config=mc, distinct_points=(5, 32))


def test_knn_prediction_in_tree_order_returns_each_row_at_its_query_position(tiny_knn):
    # run_network cuts knn patches in the tree's spatial order and puts the rows back: row
    # i must be the network's output on query[i]'s own patch, whatever the query order.
    from jaxnormals import nets

    pts, _ = _noisy_sphere(4000, 0.002)
    query = np.random.default_rng(7).permutation(4000)[:300]
    sampler = tiny_knn.sampler(pts)
    pred = run_network(tiny_knn, pts, query, sampler=sampler, seed=3, keep_patches=True)
    patches = sampler.patches(query, np.random.default_rng(3))
    np.testing.assert_array_equal(pred.patches, patches)
    normals, _ = nets.apply(tiny_knn.variables, patches, config=tiny_knn.config.model)
    assert _angles(pred.normals, normals).max() < 1e-3
    reversed_ = run_network(tiny_knn, pts, query[::-1], sampler=sampler, seed=3)
    np.testing.assert_array_equal(reversed_.normals[::-1], pred.normals)
