"""Tests of the evaluation metrics against hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jaxnormals.errors import InputError
from jaxnormals.metrics import (
    angle_errors_deg,
    category_table,
    pgp,
    plane_accuracy,
    rmse_deg,
)


def _rotated(normals, degrees, seed=0):
    """Rotate each normal by the given angle about a random axis perpendicular to it."""
    rng = np.random.default_rng(seed)
    axes = np.cross(normals, rng.normal(size=normals.shape))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    return Rotation.from_rotvec(axes * np.radians(degrees)[:, None]).apply(normals)


def test_rmse_of_known_angles():
    true = Rotation.random(3, random_state=1).apply([0.0, 0.0, 1.0])
    pred = _rotated(true, np.array([0.0, 30.0, 60.0]))
    np.testing.assert_allclose(angle_errors_deg(pred, true), [0, 30, 60], atol=1e-6)
    assert rmse_deg(pred, true) == pytest.approx(math.sqrt((0 + 900 + 3600) / 3), abs=1e-6)


def test_angle_is_unoriented_and_scale_free():
    rng = np.random.default_rng(2)
    true = rng.normal(size=(500, 3))
    pred = _rotated(true / np.linalg.norm(true, axis=1, keepdims=True),
                    rng.uniform(0, 89, 500), seed=3)
    base = angle_errors_deg(pred, true)
    signs = rng.choice([-1.0, 1.0], size=(500, 1))
    np.testing.assert_allclose(angle_errors_deg(-pred, true), base, atol=1e-6)
    np.testing.assert_allclose(angle_errors_deg(pred * signs * 7.0, true * 0.1), base, atol=1e-6)
    # An obtuse angle counts as its supplement.
    assert angle_errors_deg([[1.0, 0, 0]], [[-1.0, 1.0, 0]])[0] == pytest.approx(45.0)


def test_zero_prediction_counts_as_90_degrees():
    pred = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 2.0]])
    true = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    err = angle_errors_deg(pred, true)
    assert err.dtype == np.float64 and not np.any(np.isnan(err))
    np.testing.assert_allclose(err, [90.0, 0.0])
    assert rmse_deg(pred, true) == pytest.approx(math.sqrt(8100 / 2))


def test_bad_inputs():
    with pytest.raises(InputError, match="shape"):
        angle_errors_deg(np.zeros((4, 3)), np.zeros((5, 3)))
    with pytest.raises(InputError, match="NaN"):
        angle_errors_deg([[np.nan, 0, 1]], [[0, 0, 1]])
    with pytest.raises(InputError, match="zero points"):
        rmse_deg(np.zeros((0, 3)), np.zeros((0, 3)))


def test_pgp():
    true = np.tile([[0.0, 1.0, 0.0]], (4, 1))
    pred = _rotated(true, np.array([1.0, 4.9, 7.0, 20.0]))
    assert pgp(pred, true, thresholds=(5, 10, 30)) == pytest.approx({5.0: 50.0, 10.0: 75.0,
                                                                     30.0: 100.0})


def test_plane_accuracy():
    logits = np.array([[2.0, -1.0, 0.5], [-3.0, 0.0, 1.0]])
    labels = np.array([[1, 0, 0], [0, 1, 1]])
    # Correct: (T,T,F) and (T,F,T) -> 4 of 6.
    assert plane_accuracy(logits, labels) == pytest.approx(4 / 6)
    assert plane_accuracy(logits, labels.astype(bool)) == pytest.approx(4 / 6)
    with pytest.raises(InputError):
        plane_accuracy(logits, labels[:, :2])


def test_category_table_hand_computed():
    rmse = {"a": 10.0, "b": 20.0, "c": 5.0, "d": 7.0, "e": 9.0, "unused": 99.0}
    cats = {"High": ["d", "e"], "No noise": ["a", "b"], "Low": ["c"], "Gradient": []}
    table = category_table(rmse, cats)
    assert list(table) == ["No noise", "Low", "High", "Average"]
    assert table["No noise"] == pytest.approx(15.0)
    assert table["Low"] == pytest.approx(5.0)
    assert table["High"] == pytest.approx(8.0)
    assert table["Average"] == pytest.approx((15.0 + 5.0 + 8.0) / 3)


def test_category_table_names_missing_clouds():
    with pytest.raises(InputError, match=r"2 cloud\(s\) have no result: x, y"):
        category_table({"a": 1.0}, {"No noise": ["a", "y"], "Low": ["x"]})
