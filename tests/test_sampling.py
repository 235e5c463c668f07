"""Tests of the patch sampler, LPFC labels, training order and prefetch thread.

Truths used: brute-force balls (NumPy distances), hand-computed labels, symmetric grids,
chi-square uniformity tests (SciPy), and reconstruction of the original coordinates.
"""

from __future__ import annotations

import threading

import numpy as np
import pytest
from scipy import stats
from scipy.spatial import cKDTree

from jaxnormals.config import default_theta
from jaxnormals.errors import InputError
from jaxnormals.sampling import (
    PatchBatch,
    PatchSampler,
    TrainBatches,
    epoch_center_indices,
    leaf_rank,
    plane_labels,
    prefetch,
    tree_order,
)

from .conftest import plane_cloud, unit_sphere


def _sphere(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) float32 points on the unit sphere and their normals (the same array)."""
    points = unit_sphere(n, seed)
    return points, points.copy()


def _ball(points: np.ndarray, centre: int, radius: float) -> np.ndarray:
    d = np.linalg.norm(points.astype(np.float64) - points[centre].astype(np.float64), axis=1)
    return np.flatnonzero(d <= radius)


def _diag(points: np.ndarray) -> float:
    p = points.astype(np.float64)
    return float(np.linalg.norm(p.max(0) - p.min(0)))


def test_shapes_unit_ball_and_reconstruction():
    pts, nrm = _sphere(3000)
    s = PatchSampler(pts, nrm, scales=[0.05, 0.1, 0.2], num_points=64)
    idx = np.array([0, 5, 17, 2999])
    batch = s.sample(idx, np.random.default_rng(1))
    assert batch.patches.shape == (4, 3, 64, 3) and batch.patches.dtype == np.float32
    assert batch.point_normals.shape == (4, 3, 64, 3)
    assert batch.normals.shape == (4, 3) and batch.plane_labels.shape == (4, 3, 64)
    assert np.linalg.norm(batch.patches, axis=-1).max() <= 1 + 1e-6
    pidx = s.point_indices(idx, np.random.default_rng(1))
    radii = np.array([0.05, 0.1, 0.2]) * _diag(pts)
    # Patch = (p - centre) / r_s exactly, per scale; normals are those of the points.
    expect = (pts[pidx].astype(np.float64) - pts[idx][:, None, None]) / radii[:, None, None]
    np.testing.assert_allclose(batch.patches, expect, atol=1e-6)
    np.testing.assert_array_equal(batch.point_normals, nrm[pidx])
    np.testing.assert_array_equal(batch.normals, nrm[idx])
    for b, c in enumerate(idx):
        for si, r in enumerate(radii):
            assert set(pidx[b, si]) <= set(_ball(pts, c, r))


def test_small_ball_resamples_ball_points_only():
    pts, nrm = _sphere(2000, seed=3)
    s = PatchSampler(pts, nrm, scales=[0.05], num_points=500)
    idx = np.arange(10)
    pidx = s.point_indices(idx, np.random.default_rng(0))
    r = 0.05 * _diag(pts)
    for b, c in enumerate(idx):
        ball = set(_ball(pts, c, r))
        assert len(ball) < 500  # the case under test
        got = set(pidx[b, 0])
        assert got <= ball  # only ball points, no zero padding
        assert got == ball  # 500 draws from a few points hit every one of them
        assert c in got  # the centre itself belongs to its ball


def test_big_ball_distinct_points_inside():
    pts, nrm = _sphere(20000, seed=4)
    s = PatchSampler(pts, nrm, scales=[0.1], num_points=100)
    idx = np.arange(8)
    pidx = s.point_indices(idx, np.random.default_rng(0))
    r = 0.1 * _diag(pts)
    for b, c in enumerate(idx):
        ball = set(_ball(pts, c, r))
        assert len(ball) > 100
        assert len(set(pidx[b, 0])) == 100  # no duplicates
        assert set(pidx[b, 0]) <= ball


def test_ball_of_exactly_k_takes_every_point_once():
    pts = np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1], [5, 5, 5]], np.float32)
    s = PatchSampler(pts, scales=[0.2 / _diag(pts)], num_points=4)
    pidx = s.point_indices(np.array([0]), np.random.default_rng(0))
    assert sorted(pidx[0, 0]) == [0, 1, 2, 3]


def _line_cloud(n_ball: int) -> np.ndarray:
    # n_ball points at x = 0..(n_ball-1)*0.01 near the origin, one far point for extent.
    xs = np.arange(n_ball) * 0.01
    pts = np.zeros((n_ball + 1, 3), np.float32)
    pts[:n_ball, 0] = xs
    pts[n_ball] = [10.0, 0, 0]
    return pts


@pytest.mark.parametrize("k", [8, 60])  # without replacement (n=20 > 8), with (20 < 60)
def test_selection_is_uniform(k):
    n_ball = 20
    pts = _line_cloud(n_ball)
    s = PatchSampler(pts, scales=[0.5 / _diag(pts)], num_points=k)
    rng = np.random.default_rng(7)
    draws = 400
    pidx = s.point_indices(np.zeros(draws, np.int64), rng)[:, 0]
    assert set(np.unique(pidx)) == set(range(n_ball))
    freq = np.bincount(pidx.ravel(), minlength=n_ball)
    assert stats.chisquare(freq).pvalue > 1e-3
    if k < n_ball:  # every draw distinct, each point in with probability k/n
        assert all(len(set(row)) == k for row in pidx)
    # A wrong rule would fail this test: the first k of the ball (k < n), or the whole
    # ball padded with copies of the centre (k > n).
    wrong = np.arange(k) if k < n_ball else np.r_[np.arange(n_ball), np.zeros(k - n_ball)]
    biased = np.bincount(np.tile(wrong.astype(np.int64), draws), minlength=n_ball)
    assert stats.chisquare(biased).pvalue < 1e-3


def _plane_grid(side: int) -> np.ndarray:
    # side^2 random points on the unit square (random: no ties on a ball's boundary).
    xy = np.random.default_rng(side).random((side * side, 2))
    return np.c_[xy, np.zeros(side * side)].astype(np.float32)


def test_dense_ball_rejection_sampler_is_uniform_and_exact():
    # A dense plane: balls of ~314 points for K = 16, so the cell-grid rejection sampler
    # serves them (the enumerating path is not used).
    pts = _plane_grid(200)
    k, r = 16, 0.05
    s = PatchSampler(pts, scales=[r / _diag(pts)], num_points=k)
    assert s._grids[0] is not None
    centre = int(np.argmin(np.linalg.norm(pts - [0.5, 0.5, 0], axis=1)))
    draws = 3000
    centres = np.full(draws, centre, np.int64)
    rows, _ = s._grids[0].draw_distinct(s._points, s._points[centres], k,
                                        np.random.default_rng(0))
    assert rows.size > 0.99 * draws  # (almost) every row taken by the grid sampler
    pidx = s.point_indices(centres, np.random.default_rng(8))[:, 0]
    ball = _ball(pts, centre, r)
    assert ball.size > 4 * k
    assert set(np.unique(pidx)) <= set(ball)
    assert all(len(set(row)) == k for row in pidx)  # K distinct points per patch
    freq = np.bincount(pidx.ravel(), minlength=pts.shape[0])[ball]
    assert stats.chisquare(freq).pvalue > 1e-3  # each ball point in with prob. K/n
    first = np.bincount(pidx[:, 0], minlength=pts.shape[0])[ball]
    assert stats.chisquare(first).pvalue > 1e-3  # and in random order
    # The K picks of a patch are a uniform K-subset: the number of picks in a fixed half
    # of the ball is hypergeometric (not, e.g., clustered as for the K nearest).
    half = np.isin(pidx, ball[pts[ball, 0] < pts[centre, 0]]).sum(axis=1)
    n_half = int((pts[ball, 0] < pts[centre, 0]).sum())
    want = stats.hypergeom(ball.size, n_half, k).pmf(np.arange(k + 1)) * draws
    got = np.bincount(half, minlength=k + 1)
    keep = want > 5
    assert stats.chisquare(got[keep], want[keep] * got[keep].sum() / want[keep].sum()
                           ).pvalue > 1e-3


def test_dense_balls_match_brute_force_at_many_centres():
    pts = _plane_grid(150)
    s = PatchSampler(pts, scales=[0.05 / _diag(pts), 0.12 / _diag(pts)], num_points=20)
    assert all(g is not None for g in s._grids)
    idx = np.random.default_rng(1).integers(0, pts.shape[0], 200)
    pidx = s.point_indices(idx, np.random.default_rng(2))
    for b, c in enumerate(idx[:40]):
        for si, r in enumerate((0.05, 0.12)):
            assert set(pidx[b, si]) <= set(_ball(pts, c, r))
            assert len(set(pidx[b, si])) == 20
    patches = s.patches(idx, np.random.default_rng(2))
    assert np.linalg.norm(patches, axis=-1).max() <= 1 + 1e-6


def test_centre_translated_to_origin_and_scaled_by_r():
    g = np.arange(-3, 4, dtype=np.float32) * 0.1
    grid = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    grid = grid + np.float32(2.0)  # off the origin, so translation matters
    centre = int(np.flatnonzero(np.all(np.isclose(grid, 2.0), axis=1))[0])
    r = 0.25
    s = PatchSampler(grid, scales=[r / _diag(grid)], num_points=2000)
    patch = s.patches(np.array([centre]), np.random.default_rng(0))[0, 0]
    uniq = np.unique(np.round(patch.astype(np.float64), 5), axis=0)
    ball = _ball(grid, centre, r)
    expect = np.unique(np.round((grid[ball] - grid[centre]) / r, 5), axis=0)
    np.testing.assert_allclose(uniq, expect, atol=1e-5)
    np.testing.assert_allclose(uniq.mean(axis=0), 0.0, atol=1e-6)  # symmetric ball
    assert np.abs(uniq).max() == pytest.approx(0.2 / r, abs=1e-5)
    assert np.linalg.norm(patch, axis=-1).max() <= 1 + 1e-6


def test_labels_hand_computed():
    nt = np.array([[0.0, 0.0, 1.0]])
    s2 = np.sqrt(0.5)
    nj = np.array([[[0, 0, 1], [0, 0, -1], [1, 0, 0], [0, s2, s2]]], dtype=np.float64)
    # P = [0, 0, sqrt(2), sqrt(0.5 + (1 - sqrt(.5))^2) = 0.765367]
    # normalised by (sqrt(2) - 0 + 0.01) = 1.424214: [0, 0, 0.992979, 0.537397]
    np.testing.assert_array_equal(plane_labels(nt, nj, 0.5), [[1, 1, 0, 0]])
    np.testing.assert_array_equal(plane_labels(nt, nj, 0.8), [[1, 1, 0, 1]])
    np.testing.assert_array_equal(plane_labels(nt, nj, 0.53), [[1, 1, 0, 0]])
    np.testing.assert_array_equal(plane_labels(nt, nj, 0.54), [[1, 1, 0, 1]])
    out = plane_labels(nt, nj, 0.5)
    assert out.dtype == np.float32 and out.shape == (1, 4)
    # Per-scale thresholds broadcast over the leading axes: (B, S, K).
    both = plane_labels(np.stack([nt, nt], 1), np.stack([nj, nj], 1), np.array([0.5, 0.8]))
    np.testing.assert_array_equal(both, [[[1, 1, 0, 0], [1, 1, 0, 1]]])


def test_labels_match_direct_formula():
    # The spec's formula, written out in float64 (the sampler uses an equivalent form).
    rng = np.random.default_rng(1)
    nt = rng.normal(size=(20, 3))
    nt /= np.linalg.norm(nt, axis=-1, keepdims=True)
    nj = nt[:, None] + rng.normal(scale=0.4, size=(20, 100, 3))
    nj /= np.linalg.norm(nj, axis=-1, keepdims=True)
    p = np.minimum(np.linalg.norm(nj - nt[:, None], axis=-1),
                   np.linalg.norm(nj + nt[:, None], axis=-1))
    lo, hi = p.min(-1, keepdims=True), p.max(-1, keepdims=True)
    p = (p - lo) / (hi - lo + 0.01)
    for theta in (0.5, 0.8):
        got = plane_labels(nt.astype(np.float32), nj.astype(np.float32), theta)
        expect = (p <= theta).astype(np.float32)
        close = np.abs(p - theta) < 1e-4  # float32 rounding may flip exact ties only
        np.testing.assert_array_equal(got[~close], expect[~close])
        assert 0.05 < expect.mean() < 0.99  # both labels occur


def test_labels_invariant_to_normal_signs():
    rng = np.random.default_rng(0)
    nt = rng.normal(size=(6, 3))
    nj = rng.normal(size=(6, 50, 3))
    nt /= np.linalg.norm(nt, axis=-1, keepdims=True)
    nj /= np.linalg.norm(nj, axis=-1, keepdims=True)
    base = plane_labels(nt, nj, 0.5)
    assert 0 < base.mean() < 1
    flip_t = rng.choice([-1.0, 1.0], size=(6, 1))
    flip_j = rng.choice([-1.0, 1.0], size=(6, 50, 1))
    np.testing.assert_array_equal(plane_labels(nt * flip_t, nj * flip_j, 0.5), base)


def test_sampler_labels_and_default_theta():
    assert default_theta(0.01) == 0.8 and default_theta(0.03) == 0.8
    assert default_theta(0.05) == 0.5
    pts, nrm = _sphere(3000)
    s = PatchSampler(pts, nrm, scales=[0.02, 0.3], num_points=32)
    assert s.thetas == (0.8, 0.5)
    b = s.sample(np.arange(4), np.random.default_rng(0))
    expect = np.stack([plane_labels(b.normals, b.point_normals[:, i], t)
                       for i, t in enumerate(s.thetas)], axis=1)
    np.testing.assert_array_equal(b.plane_labels, expect)
    assert set(np.unique(b.plane_labels)) <= {0.0, 1.0}


def test_batch_is_a_pytree():
    import jax

    pts, nrm = _sphere(500)
    b = PatchSampler(pts, nrm, scales=[0.1], num_points=8).sample(np.arange(2),
                                                                np.random.default_rng(0))
    leaves = jax.tree.leaves(b)
    assert len(leaves) == 6
    on_device = jax.device_put(b)
    assert isinstance(on_device, PatchBatch)
    np.testing.assert_array_equal(np.asarray(on_device.patches), b.patches)


def test_no_normals_gives_patches_only():
    pts, _ = _sphere(500)
    s = PatchSampler(pts, scales=[0.1], num_points=16)
    b = s.sample(np.arange(3), np.random.default_rng(0))
    assert b.normals is None and b.point_normals is None and b.plane_labels is None
    np.testing.assert_array_equal(b.patches, s.patches(np.arange(3), np.random.default_rng(0)))


def test_seed_reproducibility():
    pts, nrm = _sphere(5000)
    s = PatchSampler(pts, nrm, scales=[0.1, 0.2], num_points=50)
    idx = np.arange(16)
    a = s.sample(idx, np.random.default_rng(3))
    b = s.sample(idx, np.random.default_rng(3))
    c = s.sample(idx, np.random.default_rng(4))
    np.testing.assert_array_equal(a.patches, b.patches)
    np.testing.assert_array_equal(a.plane_labels, b.plane_labels)
    assert not np.array_equal(a.patches, c.patches)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(points=np.zeros((0, 3))), "empty"),
        (dict(points=np.array([[0, 0, 0], [np.nan, 0, 0]])), "NaN"),
        (dict(points=np.zeros((4, 2))), "shape"),
        (dict(points=np.eye(3), normals=np.eye(3)[:2]), "2 normals for 3 points"),
        (dict(points=np.eye(3), scales=[0.0]), "> 0"),
        (dict(points=np.eye(3), scales=[-0.1]), "> 0"),
        (dict(points=np.eye(3), thetas=[0.5, 0.5]), "thetas"),
        (dict(points=np.ones((3, 3))), "zero extent"),
    ],
)
def test_constructor_errors(kwargs, match):
    kwargs.setdefault("scales", [0.1])
    with pytest.raises(InputError, match=match) as info:
        PatchSampler(name="data/x.xyz", **kwargs)
    assert str(info.value).startswith("data/x.xyz: ")


@pytest.mark.parametrize("bad", [np.array([3]), np.array([-1]), np.array([0.5]),
                                 np.zeros((2, 2), np.int64)])
def test_index_errors(bad):
    s = PatchSampler(np.eye(3), scales=[0.5])
    with pytest.raises(InputError):
        s.sample(bad, np.random.default_rng(0))


def _shapes(count: int = 3, n: int = 400) -> list[PatchSampler]:
    out = []
    for sid in range(count):
        pts, _ = _sphere(n, seed=sid)
        nrm = np.tile(np.eye(3, dtype=np.float32)[sid % 3], (n, 1))
        out.append(PatchSampler(pts, nrm, scales=[0.1, 0.2], num_points=20))
    return out


def test_train_batches_mix_and_cover():
    samplers = _shapes()
    it = TrainBatches(samplers, patches_per_shape=32, batch_size=16, seed=0, epoch=0)
    assert it.num_batches == 6 and len(it) == 6
    batches = list(it)
    assert len(batches) == 6 and all(b.patches.shape == (16, 2, 20, 3) for b in batches)
    sids = np.concatenate([b.shape_ids for b in batches])
    cids = np.concatenate([b.center_indices for b in batches])
    assert np.bincount(sids).tolist() == [32, 32, 32]
    assert all(len(np.unique(b.shape_ids)) > 1 for b in batches)  # shapes mixed
    for sid in range(3):  # without replacement when the cloud is big enough
        assert len(np.unique(cids[sids == sid])) == 32
    # Each entry was cut from its own shape: the normal identifies the shape.
    for b in batches:
        np.testing.assert_array_equal(b.normals, np.eye(3, dtype=np.float32)[b.shape_ids])
        np.testing.assert_array_equal(
            b.point_normals, np.broadcast_to(b.normals[:, None, None], b.point_normals.shape))
        for i in range(16):  # the points, moved back, are points of that shape's cloud
            pts, _ = _sphere(400, seed=int(b.shape_ids[i]))
            back = (b.patches[i] * samplers[b.shape_ids[i]].radii[:, None, None]
                    + pts[b.center_indices[i]]).reshape(-1, 3)
            dist = cKDTree(pts).query(back)[0]
            assert dist.max() < 1e-5
    # Epochs differ, and the order is a pure function of (seed, epoch).
    o1 = epoch_center_indices([400] * 3, patches_per_shape=32, seed=0, epoch=1)
    o0 = epoch_center_indices([400] * 3, patches_per_shape=32, seed=0, epoch=0)
    np.testing.assert_array_equal(o0[0][:96], sids)
    assert not np.array_equal(o0[1], o1[1])


def test_train_batches_small_cloud_with_replacement_and_drop_last():
    samplers = _shapes(count=2, n=10)
    it = TrainBatches(samplers, patches_per_shape=25, batch_size=8, seed=1, epoch=0)
    assert it.num_batches == 6  # 50 // 8, the last 2 entries dropped
    sids = np.concatenate([b.shape_ids for b in it])
    assert sids.size == 48


class _CountingSampler(PatchSampler):
    calls = 0

    def sample(self, center_indices, rng):
        type(self).calls += 1
        return super().sample(center_indices, rng)


def test_start_batch_matches_and_skips_sampling():
    pts, nrm = _sphere(300)
    samplers = [_CountingSampler(pts, nrm, scales=[0.2], num_points=16)]
    full = list(TrainBatches(samplers, patches_per_shape=64, batch_size=8, seed=5, epoch=2))
    _CountingSampler.calls = 0
    part = list(TrainBatches(samplers, patches_per_shape=64, batch_size=8, seed=5, epoch=2,
                             start_batch=5))
    assert _CountingSampler.calls == 3  # batches 5, 6, 7 only
    assert len(part) == 3
    for a, b in zip(full[5:], part, strict=True):
        np.testing.assert_array_equal(a.patches, b.patches)
        np.testing.assert_array_equal(a.plane_labels, b.plane_labels)
        np.testing.assert_array_equal(a.center_indices, b.center_indices)
    other = next(iter(TrainBatches(samplers, patches_per_shape=64, batch_size=8, seed=6,
                                   epoch=2)))
    assert not np.array_equal(other.patches, full[0].patches)


def test_prefetch_same_sequence_and_closes():
    samplers = _shapes()
    plain = list(TrainBatches(samplers, patches_per_shape=16, batch_size=8, seed=0, epoch=0))
    with prefetch(TrainBatches(samplers, patches_per_shape=16, batch_size=8, seed=0,
                               epoch=0), size=2) as it:
        got = list(it)
    assert len(got) == len(plain)
    for a, b in zip(plain, got, strict=True):
        assert isinstance(b, PatchBatch)
        np.testing.assert_array_equal(a.patches, b.patches)
    assert not it._thread.is_alive()


def test_prefetch_propagates_exception():
    def source():
        yield 1
        yield 2
        raise RuntimeError("boom in worker")

    it = prefetch(source())
    assert next(it) == 1 and next(it) == 2
    with pytest.raises(RuntimeError, match="boom in worker"):
        next(it)
    assert not it._thread.is_alive()
    with pytest.raises(StopIteration):
        next(it)


def test_prefetch_early_close_stops_thread():
    def endless():
        i = 0
        while True:
            yield i
            i += 1

    with prefetch(endless(), size=1) as it:
        assert [next(it) for _ in range(3)] == [0, 1, 2]
    assert not it._thread.is_alive()
    assert not any(t.name == "jaxnormals-prefetch" and t.is_alive()
                   for t in threading.enumerate())


def test_tree_order_is_a_permutation_that_keeps_neighbours_together():
    points, _ = _sphere(20_000, seed=3)
    tree = cKDTree(points)
    query = np.random.default_rng(0).permutation(20_000)[:5000]
    order = tree_order(tree, query)
    np.testing.assert_array_equal(np.sort(order), np.arange(5000))
    step = lambda q: np.linalg.norm(np.diff(points[q], axis=0), axis=1).mean()  # noqa: E731
    # consecutive queries lie close together, unlike the random order they came in
    assert step(query[order]) < 0.2 * step(query)
    assert tree_order(tree, np.zeros(0, np.int64)).size == 0


def test_leaf_rank_is_the_inverse_of_the_leaf_order_and_kept_by_the_sampler():
    points, _ = _sphere(5000, seed=4)
    sampler = PatchSampler(points, scales=[0.1], num_points=16, neighbourhood="knn",
                           neighbours=[16])
    rank = sampler.leaf_rank
    np.testing.assert_array_equal(rank[sampler.tree.indices], np.arange(5000))
    assert sampler.leaf_rank is rank  # made once, reused by every call of predict
    query = np.random.default_rng(1).permutation(5000)[:700]
    order = tree_order(sampler.tree, query, rank=rank)
    np.testing.assert_array_equal(order, tree_order(sampler.tree, query))
    assert np.all(np.diff(rank[query[order]]) > 0)
    np.testing.assert_array_equal(leaf_rank(sampler.tree), rank)


@pytest.mark.parametrize("case, points", [
    ("all_equal", np.ones((50, 3))),
    ("collinear", np.outer(np.linspace(0, 1, 40), [1.0, 2.0, 3.0])),
    ("two_points", np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])),
    ("smaller_than_a_patch", plane_cloud(10)),
    ("scale_1e6", 1e6 * plane_cloud(300)),
    ("scale_1e-6", 1e-6 * plane_cloud(300)),
    ("far_outlier", np.concatenate([plane_cloud(300), [[1e6, -1e6, 1e6]]])),
])
def test_degenerate_clouds_give_finite_patches_in_the_unit_ball_or_a_clear_error(case, points):
    """(test_inference_degenerate sends the same clouds through the networks.)"""
    n = points.shape[0]
    try:
        sampler = PatchSampler(points, scales=(0.05,), num_points=64, name=case)
    except InputError as exc:
        assert case == "all_equal" and "zero extent" in str(exc)
        return
    patches = sampler.patches(np.arange(n), np.random.default_rng(0))
    assert patches.shape == (n, 1, 64, 3) and np.isfinite(patches).all()
    # (p - c) / r in float64, rounded to float32, its norm taken in float32: a norm <= 1
    # comes out at most a few roundings (2^-24 = 6e-8 each) above 1.
    assert (np.linalg.norm(patches, axis=-1) <= 1 + 1e-6).all()
