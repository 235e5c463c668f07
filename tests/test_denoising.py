"""The denoised view (inference.denoising): the projection, the blend, and the view inside the
network stage of inference.cloud_normals and of the evaluation."""

import dataclasses

import numpy as np
import pytest
from scipy.spatial import cKDTree

from jaxnormals import baselines, inference
from jaxnormals.config import Config, validate
from jaxnormals.errors import InputError
from jaxnormals.evaluation.methods import EvalCloud, model_method
from jaxnormals.inference import denoising, filtering
from jaxnormals.io.pcpnet import PCPNetShape

from .conftest import NO_TIERS, plane_cloud, predict_with, tiny_model_config

VIEW = ("inference.denoise_neighbours=16",)


def _noisy_plane(n=1200, seed=5, noise=0.02):
    rng = np.random.default_rng(seed)
    pts = plane_cloud(n, seed=seed)
    return pts + rng.normal(scale=noise, size=(n, 3))


def _offset_from_plane(pts):
    """Distance of each point from the plane z = 0.3 x - 0.2 y of `plane_cloud`."""
    normal = np.array([-0.3, 0.2, 1.0]) / np.linalg.norm([-0.3, 0.2, 1.0])
    return pts @ normal


def _with_view(model, k=16, min_weight=0.99):
    return dataclasses.replace(model, config=dataclasses.replace(
        model.config, inference=dataclasses.replace(
            model.config.inference, denoise_neighbours=k, denoise_min_weight=min_weight)))


def test_the_projection_moves_points_onto_their_neighbours_plane():
    rng = np.random.default_rng(0)
    uv = rng.uniform(-1, 1, (2000, 2))
    flat = np.stack([uv[:, 0], uv[:, 1], 0.3 * uv[:, 0] - 0.2 * uv[:, 1]], axis=1)
    # On an exact plane every point stays where it is.
    np.testing.assert_allclose(baselines.pca_projection(flat, k=16), flat, atol=1e-9)
    noisy = flat + rng.normal(scale=0.02, size=flat.shape)
    moved = baselines.pca_projection(noisy, k=32)
    assert moved.dtype == np.float64 and moved.shape == noisy.shape
    before, after = np.std(_offset_from_plane(noisy)), np.std(_offset_from_plane(moved))
    assert after < 0.5 * before
    # Each point moves along its neighbourhood's normal only: onto the plane through their
    # centroid, so its offset from that plane is 0.
    idx = cKDTree(noisy).query(noisy[:50], 32)[1]
    nb = noisy[idx]
    normal = baselines.pca_normals(noisy, np.arange(50), k=32).astype(np.float64)
    offset = np.einsum("mc,mc->m", moved[:50] - nb.mean(axis=1), normal)
    np.testing.assert_allclose(offset, 0.0, atol=1e-6)
    np.testing.assert_allclose(np.cross(moved[:50] - noisy[:50], normal), 0.0, atol=1e-6)


def test_the_blend_weighs_the_aligned_view_by_the_weight():
    own = np.array([[0.0, 0.0, 1.0]] * 3)
    a = np.radians(40)
    view = np.array([[np.sin(a), 0.0, np.cos(a)], [-np.sin(a), 0.0, -np.cos(a)],
                     [np.sin(a), 0.0, np.cos(a)]])
    out = denoising.blend(own, view, np.array([0.0, 1.0, 0.5]))
    np.testing.assert_allclose(out[0], own[0], atol=1e-7)
    # Weight 1: the bisector, whatever the view's sign; weight 0.5: a third of the way.
    np.testing.assert_allclose(np.degrees(np.arccos(out[1, 2])), 20.0, atol=1e-4)
    half = np.degrees(np.arctan2(0.5 * np.sin(a), 1 + 0.5 * np.cos(a)))
    np.testing.assert_allclose(np.degrees(np.arccos(out[2, 2])), half, atol=1e-4)
    assert out.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), 1.0, rtol=1e-6)


def test_the_network_stage_averages_in_the_network_on_the_projected_cloud(tiny_knn):
    pts = _noisy_plane()
    plain = predict_with(tiny_knn, pts, None, *NO_TIERS)
    viewed = predict_with(tiny_knn, pts, None, *NO_TIERS, *VIEW)
    moved = denoising.projected_cloud(pts, cKDTree(pts), 16)
    view = inference.run_network(tiny_knn, moved)
    # One scale: the gate's weight is 1 everywhere, so the view joins every point.
    expected = denoising.blend(plain.normals, view.normals, np.ones(len(pts)))
    np.testing.assert_allclose(viewed.normals, expected, atol=1e-6)
    assert np.abs(np.sum(viewed.normals * plain.normals, axis=1)).min() < 0.9999
    assert viewed.summary["stages"][-1].startswith(
        "denoised view: 100% (the network also on the cloud projected onto the planes of 16")
    # A knn patch depends on its centre alone: a sparse query gets the same normals.
    query = np.array([7, 1100, 3, 640])
    sparse = predict_with(tiny_knn, pts, query, *NO_TIERS, *VIEW)
    np.testing.assert_allclose(sparse.normals, viewed.normals[query], atol=1e-6)


def test_the_view_is_the_same_far_from_the_origin(tiny_knn):
    # A georeferenced scan: coordinates of millions of units around a cloud of a few units.
    pts = _noisy_plane()
    offset = np.array([2.5e6, -4.0e6, 3.0e5])
    near = predict_with(tiny_knn, pts, None, *NO_TIERS, *VIEW)
    far = predict_with(tiny_knn, pts + offset, None, *NO_TIERS, *VIEW)
    np.testing.assert_allclose(np.abs(np.sum(near.normals * far.normals, axis=1)), 1.0,
                               atol=1e-4)


def test_the_view_runs_only_where_the_larger_scales_weigh_enough():
    config = validate(dataclasses.replace(Config(), model=tiny_model_config(
        scales=(0.03, 0.05), neighbourhood="knn", neighbours=(24, 48))))
    model = inference.random_model(config, seed=1)
    pts = _noisy_plane(900)
    plain = predict_with(model, pts, None, *NO_TIERS)
    weight = filtering.filter_weight(inference.run_network(model, pts).scale_weights)
    cut = float(np.median(weight))
    viewed = predict_with(model, pts, None, *NO_TIERS, "inference.denoise_neighbours=16",
                          f"inference.denoise_min_weight={cut}")
    passes = weight > cut
    assert 0 < passes.sum() < len(pts)
    np.testing.assert_array_equal(viewed.normals[~passes], plain.normals[~passes])
    view = inference.run_network(model, denoising.projected_cloud(pts, cKDTree(pts), 16),
                                 np.flatnonzero(passes))
    np.testing.assert_allclose(
        viewed.normals[passes],
        denoising.blend(plain.normals[passes], view.normals, weight[passes]), atol=1e-6)
    share = passes.mean()
    assert viewed.summary["stages"][-1].startswith(f"denoised view: {share:.0%} ")


def test_evaluation_runs_the_view_as_the_exact_preset_does(tiny_knn):
    on = _with_view(tiny_knn)
    pts = _noisy_plane().astype(np.float32)
    cloud = PCPNetShape(name="plane", points=pts, normals=None, curvatures=None, pidx=None)
    query = np.array([3, 500, 1100])
    np.testing.assert_allclose(
        model_method(on).predict(EvalCloud(cloud, query)).normals,
        predict_with(on, pts, query, preset="exact").normals, atol=1e-6)
    assert "denoise" not in model_method(tiny_knn).fingerprint
    assert model_method(on).fingerprint["denoise"] == [16, 0.99]


def test_the_fast_preset_and_ball_patches_leave_the_view_out(tiny, tiny_knn):
    pts = _noisy_plane(600)
    plain = predict_with(tiny_knn, pts, None, preset="fast")
    fast = predict_with(_with_view(tiny_knn), pts, None, preset="fast")
    np.testing.assert_array_equal(fast.normals, plain.normals)
    assert not any(line.startswith("denoised view") for line in fast.summary["stages"])
    balls = predict_with(tiny, pts, None, *NO_TIERS, *VIEW)
    assert balls.summary["stages"][-1] == ("denoised view: off (it needs knn patches; these "
                                           "are balls)")
    np.testing.assert_array_equal(balls.normals, predict_with(tiny, pts, None,
                                                              *NO_TIERS).normals)


@pytest.mark.parametrize("setting, message", [
    ("inference.denoise_neighbours=-1", "denoise_neighbours must be 0 (off) or >= 3"),
    ("inference.denoise_neighbours=2", "denoise_neighbours must be 0 (off) or >= 3"),
    ("inference.denoise_min_weight=1", r"denoise_min_weight must be in \[0, 1\)"),
    ("inference.denoise_stride=0", r"denoise_stride must be >= 1 \(1 = the view at every"),
])
def test_out_of_range_view_settings_are_refused(tiny_knn, setting, message):
    with pytest.raises(InputError, match=message.replace("(off)", r"\(off\)")):
        predict_with(tiny_knn, plane_cloud(200), None, setting)


def _shared_views(points, tree, full_view, query, stride):
    """The view rule of `denoising.View` with ``denoise_stride`` = `stride`, recomputed from
    the view at every point (`full_view`, (N, 3)): an anchor's own, else the aligned mean of
    its nearest anchors' where they agree, else its own. Returns ((M, 3), (M,) shared,
    (M,) margin): margin is the smallest cosine to the mean less the angle test's cosine."""
    rank = np.empty(tree.n, dtype=np.int64)
    rank[tree.indices] = np.arange(tree.n)
    anchors = np.flatnonzero(rank % stride == 0)
    _, near = cKDTree(points[anchors]).query(points[query], k=denoising.SHARE_NEIGHBOURS)
    out = np.empty((query.size, 3))
    shared = np.zeros(query.size, dtype=bool)
    margin = np.empty(query.size)
    for i, (q, nb) in enumerate(zip(query, near, strict=True)):
        views = full_view[anchors[nb]].astype(np.float64)
        views[views @ views[0] < 0] *= -1
        mean = views.sum(axis=0) / np.linalg.norm(views.sum(axis=0))
        margin[i] = np.min(views @ mean) - np.cos(np.radians(denoising.SHARE_ANGLE))
        shared[i] = margin[i] >= 0 and rank[q] % stride != 0
        out[i] = mean if shared[i] else full_view[q]
    return out, shared, margin


def test_a_strided_view_runs_at_anchors_and_shares_their_mean_where_they_agree(tiny_knn):
    pts = _noisy_plane(1500, seed=2, noise=0.01)
    plain = predict_with(tiny_knn, pts, None, *NO_TIERS)
    strided = predict_with(tiny_knn, pts, None, *NO_TIERS, *VIEW,
                           "inference.denoise_stride=8")
    tree = cKDTree(pts)
    full_view = inference.run_network(
        tiny_knn, denoising.projected_cloud(pts, tree, 16)).normals
    views, shared, margin = _shared_views(pts, tree, full_view, np.arange(len(pts)), 8)
    # Both branches are exercised: shared means, and points of their own view.
    assert 0.2 < shared.mean() < 0.95
    # The anchors' views are batched differently from `full_view`'s, so on another CPU a
    # point whose test lies within float32 rounding of the angle could go either way:
    # such points are left out (none on the machines measured so far; at most a few).
    decided = np.abs(margin) > 1e-5
    assert decided.mean() > 0.99
    np.testing.assert_allclose(
        strided.normals[decided],
        denoising.blend(plain.normals, views, np.ones(len(pts)))[decided], atol=1e-5)
    line = strided.summary["stages"][-1]
    assert "its network at every 8th point, shared to the others, on " in line
    # The rule is the cloud's: a sparse query gets the same normals as the whole cloud.
    query = np.array([1400, 5, 777, 6, 300])
    sparse = predict_with(tiny_knn, pts, query, *NO_TIERS, *VIEW, "inference.denoise_stride=8")
    np.testing.assert_allclose(sparse.normals, strided.normals[query], atol=1e-6)


def test_a_strided_view_is_the_same_in_the_evaluation(tiny_knn):
    on = dataclasses.replace(_with_view(tiny_knn), config=dataclasses.replace(
        tiny_knn.config, inference=dataclasses.replace(
            _with_view(tiny_knn).config.inference, denoise_stride=4)))
    pts = _noisy_plane().astype(np.float32)
    cloud = PCPNetShape(name="plane", points=pts, normals=None, curvatures=None, pidx=None)
    query = np.array([3, 500, 1100, 20])
    np.testing.assert_allclose(
        model_method(on).predict(EvalCloud(cloud, query)).normals,
        predict_with(on, pts, query, preset="exact").normals, atol=1e-6)
    assert model_method(on).fingerprint["denoise"] == [16, 0.99, 4]
