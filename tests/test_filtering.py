"""The neighbour filter (inference.filtering) and its stage in inference.cloud_normals."""

import dataclasses
import re

import numpy as np
import pytest
from scipy.spatial import cKDTree

from jaxnormals import inference
from jaxnormals.config import Config, validate
from jaxnormals.errors import InputError
from jaxnormals.evaluation.methods import model_method
from jaxnormals.inference import filtering
from jaxnormals.inference.stages import FLAT_PCA, NETWORK

from .conftest import NO_TIERS, plane_cloud, predict_with, tiny_model_config

FILTER = ("inference.filter_neighbours=8",)


def _unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _tilted(degrees: float, flip: bool = False) -> list[float]:
    a = np.radians(degrees)
    n = [np.sin(a), 0.0, np.cos(a)]
    return [-x for x in n] if flip else n


def test_the_rule_means_aligned_neighbours_within_the_angle_by_the_weight():
    own = _unit([[0.0, 0.0, 1.0]] * 3)
    # +10 degrees, -10 degrees given with the opposite sign, and a crease at 60 degrees.
    around = np.array([[_tilted(10), _tilted(-10, flip=True), _tilted(60)]] * 3)
    out = filtering.filter_normals(own, around, np.array([0.0, 1.0, 0.5]), max_angle=25)
    np.testing.assert_array_equal(out[0], own[0])  # weight 0: unchanged
    np.testing.assert_allclose(out[1], [0.0, 0.0, 1.0], atol=1e-7)  # the two cancel; 60 out
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), 1.0, rtol=1e-6)
    # Without the threshold the crease pulls the mean over, and half the weight half as far.
    wide = filtering.filter_normals(own, around, np.array([0.0, 1.0, 0.5]), max_angle=89)
    assert wide[1, 0] > 0.15 and 0 < wide[2, 0] < wide[1, 0]


def test_the_neighbours_of_a_point_leave_out_the_point_even_behind_a_duplicate():
    points = np.array([[0.0, 0, 0], [0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0], [3.0, 0, 0]])
    rows = filtering.neighbour_rows(cKDTree(points), points, np.array([0, 1, 3]), 2)
    assert rows.shape == (3, 2)
    assert 0 not in rows[0] and set(rows[0]) == {1, 2}
    assert 1 not in rows[1] and set(rows[1]) == {0, 2}
    assert 3 not in rows[2] and set(rows[2]) == {2, 4}


def _noisy_plane(n=1500, seed=3):
    rng = np.random.default_rng(seed)
    return plane_cloud(n, seed=seed) + rng.normal(scale=0.01, size=(n, 3))


def test_the_stage_is_the_rule_where_the_query_holds_every_neighbour(tiny_knn):
    pts = _noisy_plane()
    plain = predict_with(tiny_knn, pts, None, *NO_TIERS)
    whole = predict_with(tiny_knn, pts, None, *NO_TIERS, *FILTER)
    around = filtering.neighbour_rows(cKDTree(pts), pts, np.arange(len(pts)), 8)
    # One scale: the gate's weight is 1 everywhere, so the whole mean is taken.
    expected = filtering.filter_normals(plain.normals, plain.normals[around],
                                        np.ones(len(pts)), 25.0)
    np.testing.assert_allclose(whole.normals, expected, atol=1e-6)
    assert np.abs(np.sum(whole.normals * plain.normals, axis=1)).min() < 0.9999
    assert whole.summary["stages"][-1].startswith("filter: 100% (towards the mean of the 8")
    # A sparse query adds no patch: its points keep the network's normals.
    query = np.array([5, 700, 3, 1499, 5])
    sparse = predict_with(tiny_knn, pts, query, *NO_TIERS, *FILTER)
    np.testing.assert_array_equal(sparse.normals, plain.normals[query])
    assert sparse.normals.shape == (5, 3) and sparse.sources.shape == (5,)
    assert sparse.summary["stages"][-1].startswith("filter: 0% (no asked point has its 8")
    # A query without some points: filtered exactly where the 8 nearest are all asked.
    asked = np.setdiff1d(np.arange(len(pts)), np.arange(0, len(pts), 7))
    part = predict_with(tiny_knn, pts, asked, *NO_TIERS, *FILTER)
    complete = np.isin(around[asked], asked).all(axis=1)
    assert 0 < complete.sum() < asked.size
    np.testing.assert_allclose(part.normals[complete], whole.normals[asked[complete]], atol=1e-6)
    np.testing.assert_array_equal(part.normals[~complete], plain.normals[asked[~complete]])


COMPLETE = ("inference.filter_complete_weight=0.5",)


def test_missing_neighbours_are_those_outside_the_query_of_the_points_above_the_weight():
    points = np.arange(10.0)[:, None] * np.array([[1.0, 0.0, 0.0]])  # a line, 1 apart
    tree = cKDTree(points)
    query, weight = np.array([2, 3, 8]), np.array([0.9, 0.9, 0.1])
    np.testing.assert_array_equal(
        filtering.missing_neighbours(tree, points, query, weight, 2, 0.5), [1, 4])
    np.testing.assert_array_equal(
        filtering.missing_neighbours(tree, points, query, weight, 2, 0.05), [1, 4, 7, 9])
    every = np.arange(10)
    assert filtering.missing_neighbours(tree, points, every, np.ones(10), 2, 0.5).size == 0


def test_a_completed_sparse_query_is_filtered_as_the_whole_cloud(tiny_knn):
    pts = _noisy_plane()
    whole = predict_with(tiny_knn, pts, None, *NO_TIERS, *FILTER)
    query = np.array([5, 700, 3, 1499, 5])
    sparse = predict_with(tiny_knn, pts, query, *NO_TIERS, *FILTER, *COMPLETE)
    # One scale: the weight is 1 everywhere, so every asked point is completed.
    np.testing.assert_allclose(sparse.normals, whole.normals[query], atol=1e-6)
    plain = predict_with(tiny_knn, pts, query, *NO_TIERS, *FILTER)
    assert np.abs(np.sum(sparse.normals * plain.normals, axis=1)).min() < 0.9999
    added = np.setdiff1d(filtering.neighbour_rows(cKDTree(pts), pts, query, 8), query).size
    assert f"were predicted too: {added} more points" in sparse.summary["stages"][-1]
    assert sparse.summary["stages"][-1].startswith("filter: 100% ")
    assert sparse.sources.shape == (5,)


def test_only_the_points_above_the_weight_are_completed():
    config = validate(dataclasses.replace(Config(), model=tiny_model_config(
        scales=(0.03, 0.05), neighbourhood="knn", neighbours=(24, 48))))
    model = inference.random_model(config, seed=1)
    pts = _noisy_plane(900)
    weight = filtering.filter_weight(inference.run_network(model, pts).scale_weights)
    query = np.arange(0, 900, 9)
    above = weight[query] > 0.5
    assert 0 < above.sum() < query.size  # an untrained gate: mixed weights
    whole = predict_with(model, pts, None, *NO_TIERS, *FILTER)
    plain = predict_with(model, pts, query, *NO_TIERS, *FILTER)
    sparse = predict_with(model, pts, query, *NO_TIERS, *FILTER, *COMPLETE)
    np.testing.assert_allclose(sparse.normals[above], whole.normals[query[above]], atol=1e-6)
    np.testing.assert_array_equal(sparse.normals[~above], plain.normals[~above])


def test_evaluation_completes_a_sparse_query_as_the_exact_preset_does(tiny_knn):
    from jaxnormals.evaluation.methods import EvalCloud
    from jaxnormals.io.pcpnet import PCPNetShape

    on = dataclasses.replace(tiny_knn, config=dataclasses.replace(
        tiny_knn.config, inference=dataclasses.replace(
            tiny_knn.config.inference, filter_neighbours=8, filter_complete_weight=0.5)))
    pts = _noisy_plane().astype(np.float32)
    cloud = PCPNetShape(name="plane", points=pts, normals=None, curvatures=None, pidx=None)
    sparse = np.array([3, 500, 1200])
    method = model_method(on)
    np.testing.assert_allclose(
        method.predict(EvalCloud(cloud, sparse)).normals,
        predict_with(on, pts, None, preset="exact").normals[sparse], atol=1e-6)
    assert method.fingerprint["filter"] == [8, 25.0, "complete", 0.5]


@pytest.mark.parametrize("neighbours", [(24, 48), (16, 32, 64)], ids=["two", "three"])
def test_each_point_moves_by_the_gate_weight_of_the_larger_scales(neighbours):
    scales = (0.03, 0.05, 0.07)[:len(neighbours)]
    config = validate(dataclasses.replace(Config(), model=tiny_model_config(
        scales=scales, neighbourhood="knn", neighbours=neighbours)))
    model = inference.random_model(config, seed=1)
    pts = _noisy_plane(900)
    plain = predict_with(model, pts, None, *NO_TIERS)
    gate = inference.run_network(model, pts).scale_weights
    weight = 1.0 - gate[:, 0]  # every scale after the smallest
    np.testing.assert_allclose(filtering.filter_weight(gate), weight, atol=1e-6)
    assert 0.05 < weight.min() and weight.max() < 0.95  # an untrained gate: mixed weights
    around = filtering.neighbour_rows(cKDTree(pts), pts, np.arange(len(pts)), 8)
    expected = filtering.filter_normals(plain.normals, plain.normals[around], weight, 25.0)
    np.testing.assert_allclose(predict_with(model, pts, None, *NO_TIERS, *FILTER).normals,
                               expected, atol=1e-6)


def test_normals_from_a_classical_stage_are_left_as_they_are(tiny_knn):
    pts = plane_cloud(1500, seed=4)  # one half flat, the other noisy
    rough = pts[:, 0] > np.median(pts[:, 0])
    pts[rough] += np.random.default_rng(0).normal(scale=0.02, size=(rough.sum(), 3))
    tiers = ("inference.fast_variation=0.01",)
    plain = predict_with(tiny_knn, pts, None, *tiers)
    filtered = predict_with(tiny_knn, pts, None, *tiers, *FILTER)
    flat, network = plain.sources == FLAT_PCA, plain.sources == NETWORK
    assert flat.any() and network.any() and (plain.sources == filtered.sources).all()
    np.testing.assert_array_equal(filtered.normals[flat], plain.normals[flat])
    assert not np.array_equal(filtered.normals[network], plain.normals[network])


@pytest.mark.parametrize("setting, message", [
    ("inference.filter_neighbours=-1", "filter_neighbours must be >= 0"),
    ("inference.filter_angle=0", "filter_angle must be in (0, 90)"),
    ("inference.filter_angle=90", "filter_angle must be in (0, 90)"),
    ("inference.filter_complete_weight=1", "filter_complete_weight must be in [0, 1)"),
    ("inference.filter_complete_weight=-0.1", "filter_complete_weight must be in [0, 1)"),
])
def test_out_of_range_filter_settings_are_refused(tiny_knn, setting, message):
    with pytest.raises(InputError, match=re.escape(message)):
        predict_with(tiny_knn, plane_cloud(200), None, setting)


def test_an_evaluated_model_with_the_filter_on_records_it(tiny_knn):
    on = dataclasses.replace(tiny_knn, config=dataclasses.replace(
        tiny_knn.config, inference=dataclasses.replace(tiny_knn.config.inference,
                                                       filter_neighbours=12)))
    assert "filter" not in model_method(tiny_knn).fingerprint
    assert model_method(on).fingerprint["filter"] == [12, 25.0, "complete"]


def test_evaluation_filters_as_the_exact_preset_does(tiny_knn):
    from jaxnormals.evaluation.methods import EvalCloud
    from jaxnormals.io.pcpnet import PCPNetShape

    on = dataclasses.replace(tiny_knn, config=dataclasses.replace(
        tiny_knn.config, inference=dataclasses.replace(tiny_knn.config.inference,
                                                       filter_neighbours=8)))
    pts = _noisy_plane().astype(np.float32)
    cloud = PCPNetShape(name="plane", points=pts, normals=None, curvatures=None, pidx=None)
    every, sparse = np.arange(len(pts)), np.array([3, 500, 1200])
    method = model_method(on)
    np.testing.assert_allclose(
        method.predict(EvalCloud(cloud, every)).normals,
        predict_with(on, pts, None, preset="exact").normals, atol=1e-6)
    np.testing.assert_array_equal(  # a sparse query: the network's own normals
        method.predict(EvalCloud(cloud, sparse)).normals,
        inference.run_network(tiny_knn, pts, sparse).normals)


def test_ball_patches_say_the_filter_is_off(tiny):
    result = predict_with(tiny, _noisy_plane(400), None, *NO_TIERS, *FILTER)
    assert result.summary["stages"][-1] == "filter: off (it needs knn patches; these are balls)"
    plain = predict_with(tiny, _noisy_plane(400), None, *NO_TIERS)
    np.testing.assert_array_equal(result.normals, plain.normals)


def test_the_filter_runs_in_pieces_to_the_same_result(tiny_knn, monkeypatch):
    from jaxnormals.inference import stages

    pts = _noisy_plane()
    whole = predict_with(tiny_knn, pts, None, *NO_TIERS, *FILTER)
    monkeypatch.setattr(stages, "FILTER_PIECE", 100)  # 15 pieces
    np.testing.assert_array_equal(
        predict_with(tiny_knn, pts, None, *NO_TIERS, *FILTER).normals, whole.normals)


def test_the_fast_preset_turns_a_models_filter_off_unless_set_again(tiny_knn):
    on = dataclasses.replace(tiny_knn, config=dataclasses.replace(
        tiny_knn.config, inference=dataclasses.replace(tiny_knn.config.inference,
                                                       filter_neighbours=8)))
    pts = _noisy_plane()
    balanced = predict_with(on, pts, None, *NO_TIERS)
    fast = predict_with(on, pts, None, *NO_TIERS, preset="fast")
    again = predict_with(on, pts, None, *NO_TIERS, *FILTER, preset="fast")
    assert balanced.summary["stages"][-1].startswith("filter: ")
    assert not any(line.startswith("filter") for line in fast.summary["stages"])
    np.testing.assert_array_equal(fast.normals, predict_with(tiny_knn, pts, None,
                                                             *NO_TIERS, preset="fast").normals)
    assert again.summary["stages"][-1].startswith("filter: ")
    assert not np.array_equal(again.normals, fast.normals)
