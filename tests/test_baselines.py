"""Tests of the PCA and jet baselines against analytic surfaces and per-point references."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from jaxnormals.baselines import DEFAULT_K_SWEEP, jet_normals, pca_normals
from jaxnormals.errors import InputError

from .conftest import unit_sphere


def _angles_deg(a, b):
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    # atan2 of |cross| and |dot| stays accurate for tiny angles (arccos does not).
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), np.abs((a * b).sum(1))))


def _unit_sphere(n, seed):
    return unit_sphere(n, seed, dtype=np.float64)


def _paraboloid(n, a, b, seed):
    """Points on z = a x^2 + b y^2 over [-1, 1]^2 and their analytic normals."""
    xy = np.random.default_rng(seed).uniform(-1, 1, (n, 2))
    pts = np.c_[xy, a * xy[:, 0] ** 2 + b * xy[:, 1] ** 2]
    nrm = np.c_[-2 * a * xy[:, 0], -2 * b * xy[:, 1], np.ones(n)]
    inner = np.flatnonzero((np.abs(xy) < 0.6).all(axis=1))
    return pts, nrm, inner


def _rms(x):
    return float(np.sqrt(np.mean(np.square(x))))


def test_pca_recovers_plane_normal():
    rng = np.random.default_rng(1)
    rot = Rotation.random(random_state=2)
    uv = rng.uniform(-1, 1, (3000, 2))
    pts = rot.apply(np.c_[uv, np.zeros(len(uv))]) + rng.normal(size=3)
    truth = rot.apply([0.0, 0.0, 1.0])[None].repeat(200, axis=0)
    q = rng.choice(len(pts), 200, replace=False)
    for fn in (pca_normals, jet_normals):
        got = fn(pts, q, k=20)
        assert got.shape == (200, 3) and got.dtype == np.float32
        np.testing.assert_allclose(np.linalg.norm(got, axis=1), 1.0, atol=1e-6)
        assert _angles_deg(got.astype(np.float64), truth).max() < 1e-4


def test_sphere_accuracy():
    pts = _unit_sphere(10_000, 3)
    pca = pca_normals(pts, None, k=20)
    jet = jet_normals(pts, None, k=20)
    assert _rms(_angles_deg(pca, pts)) < 1.0
    assert _rms(_angles_deg(jet, pts)) < 0.5
    # The jet is clearly better than the plane on a curved surface.
    assert _rms(_angles_deg(jet, pts)) < 0.2 * _rms(_angles_deg(pca, pts))


def test_jet_beats_pca_on_paraboloid():
    pts, truth, inner = _paraboloid(50_000, 1.5, -0.8, seed=4)
    q = inner[:400]
    pca = _rms(_angles_deg(pca_normals(pts, q, k=64), truth[q]))
    jet2 = _rms(_angles_deg(jet_normals(pts, q, k=64, order=2), truth[q]))
    jet3 = _rms(_angles_deg(jet_normals(pts, q, k=64, order=3), truth[q]))
    # Measured: PCA 0.30, jet2 0.030, jet3 0.0004 degrees (errors O(r), O(r^2), O(r^3)).
    assert pca > 0.2                 # the plane fit is visibly biased by curvature
    assert jet2 < 0.05 and jet2 < pca / 5
    assert jet3 < jet2 / 10          # a cubic captures the tilted quadric better still


def test_jet_order1_is_pca():
    # In the PCA frame the least-squares plane has zero slope: order 1 == PCA exactly.
    pts = _unit_sphere(2000, 5) + np.random.default_rng(5).normal(scale=0.01, size=(2000, 3))
    q = np.arange(0, 2000, 37)
    ang = _angles_deg(jet_normals(pts, q, k=30, order=1), pca_normals(pts, q, k=30))
    assert ang.max() < 1e-3


def _reference(points, q, k, order):
    """Per-point loop: brute-force kNN, SVD frame, np.linalg.lstsq (no shared code)."""
    out_pca, out_jet = [], []
    exps = [(d - j, j) for d in range(order + 1) for j in range(d + 1)]
    for i in q:
        d2 = ((points - points[i]) ** 2).sum(1)
        nb = points[np.argsort(d2, kind="stable")[:k]]
        _, _, vt = np.linalg.svd(nb - nb.mean(0))
        e_n, e_y, e_x = vt[2], vt[1], vt[0]
        out_pca.append(e_n)
        rel = nb - points[i]
        x, y, z = rel @ e_x, rel @ e_y, rel @ e_n
        a = np.stack([x**p * y**s for p, s in exps], axis=1)
        coef = np.linalg.lstsq(a, z, rcond=None)[0]
        out_jet.append(e_n - coef[exps.index((1, 0))] * e_x - coef[exps.index((0, 1))] * e_y)
    return np.array(out_pca), np.array(out_jet)


@pytest.mark.parametrize("order", [2, 3])
def test_vectorised_equals_per_point_reference(order):
    rng = np.random.default_rng(6)
    pts = _unit_sphere(3000, 6) * [1.0, 0.7, 0.4] + rng.normal(scale=0.005, size=(3000, 3))
    q = rng.choice(3000, 20, replace=False)
    ref_pca, ref_jet = _reference(pts, q, 40, order)
    # chunk=7 exercises several chunks including a ragged last one.
    assert _angles_deg(pca_normals(pts, q, k=40, chunk=7), ref_pca).max() < 1e-4
    assert _angles_deg(jet_normals(pts, q, k=40, order=order, chunk=7), ref_jet).max() < 1e-3


@pytest.mark.parametrize("fn", [pca_normals, jet_normals])
def test_invariant_to_point_order_and_similarity(fn):
    rng = np.random.default_rng(7)
    pts = _unit_sphere(4000, 7) * [1.0, 0.8, 0.5] + rng.normal(scale=0.01, size=(4000, 3))
    q = rng.choice(4000, 300, replace=False)
    base = fn(pts, q, k=32)
    perm = rng.permutation(4000)
    inv = np.argsort(perm)
    permuted = fn(pts[perm], inv[q], k=32)
    assert _angles_deg(base, permuted).max() < 1e-3
    rot = Rotation.random(random_state=8)
    moved = fn(rot.apply(pts) * 37.5 + [100.0, -5.0, 3.0], q, k=32)
    assert _angles_deg(rot.apply(base.astype(np.float64)), moved).max() < 1e-2


def test_shared_tree_and_workers_give_same_result():
    pts = _unit_sphere(3000, 9)
    tree = cKDTree(pts)
    q = np.arange(0, 3000, 10)
    a = jet_normals(pts, q, k=25)
    b = jet_normals(pts, q, k=25, tree=tree, workers=2)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(pca_normals(pts, q, k=25),
                                  pca_normals(pts, q, k=25, tree=tree, workers=-1))


def test_precomputed_neighbours_serve_a_sweep():
    pts = _unit_sphere(3000, 11) + np.random.default_rng(11).normal(scale=0.01, size=(3000, 3))
    q = np.arange(0, 3000, 7)
    _, nbrs = cKDTree(pts).query(pts[q], k=60)
    for k in (10, 25, 60):  # the first k columns of one K=60 query are the kNN of every k
        np.testing.assert_allclose(pca_normals(pts, q, k=k, neighbours=nbrs),
                                   pca_normals(pts, q, k=k), atol=1e-6)
        np.testing.assert_allclose(jet_normals(pts, q, k=k, neighbours=nbrs),
                                   jet_normals(pts, q, k=k), atol=1e-6)
    with pytest.raises(InputError, match="neighbours must be"):
        pca_normals(pts, q, k=61, neighbours=nbrs)
    with pytest.raises(InputError, match="outside"):
        pca_normals(pts, q, k=10, neighbours=nbrs + 3000)


def test_errors():
    pts = _unit_sphere(100, 10)
    with pytest.raises(InputError, match="k must be >= 3"):
        pca_normals(pts, None, k=2)
    with pytest.raises(InputError, match="exceeds the number of points"):
        pca_normals(pts, None, k=101)
    bad = pts.copy()
    bad[17, 1] = np.nan
    with pytest.raises(InputError, match="NaN.*point 17"):
        jet_normals(bad, None, k=10)
    with pytest.raises(InputError, match="needs k >= 6"):
        jet_normals(pts, None, k=5, order=2)
    with pytest.raises(InputError, match="needs k >= 10"):
        jet_normals(pts, None, k=9, order=3)
    with pytest.raises(InputError, match="order must be 1, 2 or 3"):
        jet_normals(pts, None, k=20, order=4)
    with pytest.raises(InputError, match="out of range"):
        pca_normals(pts, [0, 100], k=10)
    with pytest.raises(InputError, match=r"shape \(N, 3\)"):
        pca_normals(pts[:, :2], None, k=10)
    with pytest.raises(InputError, match="same"):
        pca_normals(pts, None, k=10, tree=cKDTree(pts[:50]))
    with pytest.raises(InputError, match="^bunny.xyz: "):
        pca_normals(bad, None, k=10, source="bunny.xyz")


def test_degenerate_neighbourhood_stays_finite():
    pts = np.zeros((50, 3))
    pts[25:] = 1.0
    for fn in (pca_normals, jet_normals):
        assert np.all(np.isfinite(fn(pts, [0, 30], k=10)))


def test_default_sweep():
    assert 3 <= len(DEFAULT_K_SWEEP) <= 4
    assert list(DEFAULT_K_SWEEP) == sorted(DEFAULT_K_SWEEP) and DEFAULT_K_SWEEP[0] >= 10
