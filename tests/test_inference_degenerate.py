"""`inference.run_network` and `estimate_normals` on degenerate clouds (unit normals or a
clear error), at isolated points (a unit normal), and on scaled and translated clouds (the
same normals: patch radii are fractions of the bounding-box diagonal).

The model is the session's untrained `tiny` (configs/tiny.py, K = 64, one scale): its
normals are arbitrary but must be finite unit vectors. test_sampling holds the sampler's
side of the degenerate clouds; test_neighbourhoods the knn rule's invariances.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from jaxnormals import inference, predict
from jaxnormals.errors import InputError

from .conftest import plane_cloud, unit_sphere

BATCH = 32  # one compiled batch size for every prediction in this file

# float32 unit vectors normalised in float32: each norm is 1 within a few roundings
# (u = 2^-24 = 6e-8; observed deficits to 1.5e-7). 1e-5 leaves a wide margin and still
# refuses any normal that was not normalised.
UNIT_ATOL = 1e-5


def isolated(points: np.ndarray, scale: float) -> np.ndarray:
    """(N,) bool: the points whose patch ball (radius scale * bbox diagonal) holds only them."""
    radius = scale * np.linalg.norm(points.max(axis=0) - points.min(axis=0))
    counts = cKDTree(points).query_ball_point(points, radius, return_length=True)
    return counts == 1


def assert_unit(normals: np.ndarray, count: int) -> None:
    assert normals.shape == (count, 3)
    assert np.isfinite(normals).all(), "NaN/inf normals"
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=UNIT_ATOL)


DEGENERATE = {
    "all_equal": lambda: np.ones((50, 3)),
    "collinear": lambda: np.outer(np.linspace(0, 1, 40), [1.0, 2.0, 3.0]),
    "two_points": lambda: np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]]),
    "smaller_than_a_patch": lambda: plane_cloud(10),
    "scale_1e6": lambda: 1e6 * plane_cloud(300),
    "scale_1e-6": lambda: 1e-6 * plane_cloud(300),
    "far_outlier": lambda: np.concatenate([plane_cloud(300), [[1e6, -1e6, 1e6]]]),
}


@pytest.mark.parametrize("case", list(DEGENERATE))
def test_degenerate_clouds_give_unit_normals_or_a_clear_error(tiny, case):
    points = DEGENERATE[case]()
    n = points.shape[0]
    try:
        pred = inference.run_network(tiny, points, batch_size=BATCH, name=case)
    except InputError as exc:
        assert case in ("all_equal", "two_points"), exc
        if case == "two_points":
            assert "at least 3 points" in str(exc)
    else:
        assert np.isfinite(pred.scale_weights).all()
        assert_unit(pred.normals, n)
    try:
        normals = predict.estimate_normals(points, model=tiny, batch_size=BATCH)
    except InputError as exc:
        assert case in ("all_equal", "collinear", "two_points"), exc
    else:
        assert_unit(normals, n)


def test_isolated_point_gets_a_unit_normal(tiny):
    for case in ("far_outlier", "smaller_than_a_patch"):
        points = DEGENERATE[case]()
        assert isolated(points, tiny.config.model.scales[0]).any()
        pred = inference.run_network(tiny, points, batch_size=BATCH)
        assert_unit(pred.normals, points.shape[0])
    # Two points span no plane: a clear error, not a made-up normal.
    with pytest.raises(InputError, match="at least 3 points"):
        inference.run_network(tiny, DEGENERATE["two_points"](), batch_size=BATCH)


def _on_a_grid(points: np.ndarray) -> np.ndarray:
    """`points` rounded to multiples of 2^-20 (float64)."""
    return np.round(np.asarray(points, np.float64) * 2.0**20) / 2.0**20


@pytest.mark.parametrize("cloud", [plane_cloud, lambda n, seed: unit_sphere(n, seed, np.float64)],
                         ids=["plane", "sphere"])
def test_scaled_and_translated_cloud_gives_the_same_normals(tiny, cloud):
    """Scaled by 1024 and moved by (123, -4567, 89), a cloud of points on a 2^-20 grid gets
    the same normals.

    Exact by construction where the network answers: every coordinate of the moved cloud
    is a multiple of 2^-10 below 2^14, so it and every difference of two of them are exact
    in float64; squared distances and the bounding-box diagonal scale by exactly 2^20 and
    2^10 (powers of two); so each ball holds the same points, the same seeded draws pick
    them, and each patch (p - c) / r is the same float64 quotient, rounded to the same
    float32. At isolated points (the PCA fallback) and in estimate_normals' flat-region PCA
    a neighbourhood's mean is one float64 rounding (2^-53 relative) away from the image of
    the original's, which moves a normal by ~1e-15 rad: below float32's resolution, but a
    cast may then round one component the other way. The dot product of two float32 unit
    vectors in the same direction is 1 within their norms' errors (UNIT_ATOL's comment:
    < 2e-7 each), so |cos| > 1 - 1e-6.
    """
    points = _on_a_grid(cloud(400, seed=1))
    moved = 1024.0 * points + np.array([123.0, -4567.0, 89.0])
    lonely = isolated(points, tiny.config.model.scales[0])
    np.testing.assert_array_equal(lonely, isolated(moved, tiny.config.model.scales[0]))
    a = inference.run_network(tiny, points, batch_size=BATCH, seed=5).normals
    b = inference.run_network(tiny, moved, batch_size=BATCH, seed=5).normals
    assert_unit(a, len(points))
    np.testing.assert_array_equal(a[~lonely], b[~lonely])
    a = predict.estimate_normals(points, model=tiny, batch_size=BATCH, seed=5)
    b = predict.estimate_normals(moved, model=tiny, batch_size=BATCH, seed=5)
    assert_unit(a, len(points))
    cos = np.abs(np.sum(a.astype(np.float64) * b, axis=1))
    assert cos.min() > 1 - 1e-6, f"normals moved by {np.degrees(np.arccos(cos.min())):.2e} deg"
