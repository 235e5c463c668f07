"""The fast path: PCA normals on flat, clean neighbourhoods, the network elsewhere."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from jaxnormals import baselines, predict
from jaxnormals.errors import InputError
from jaxnormals.inference import stages
from jaxnormals.metrics import angle_errors_deg

from .conftest import NO_TIERS, predict_with

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def _plane_with_a_bump(n=6000, seed=0):
    """A flat square (z = 0) with a Gaussian bump in one corner, slightly noisy."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-1, 1, (n, 2))
    z = 0.4 * np.exp(-((xy[:, 0] - 0.5) ** 2 + (xy[:, 1] - 0.5) ** 2) / 0.02)
    return np.column_stack([xy, z + 1e-4 * rng.standard_normal(n)])


def test_checked_points_are_not_checked_again_and_give_the_same_normals(monkeypatch):
    """The tiers query a large cloud piece by piece: `checked` skips re-checking all N
    points on every piece."""
    pts = _plane_with_a_bump(2000)
    query = np.arange(0, len(pts), 7)
    expected = baselines.pca_with_variation(pts, query, k=16)

    def refuse(*args, **kwargs):
        raise AssertionError("check_cloud ran")

    monkeypatch.setattr(baselines, "check_cloud", refuse)
    got = baselines.pca_with_variation(pts, query, k=16, checked=True)
    np.testing.assert_array_equal(got[0], expected[0])
    np.testing.assert_array_equal(got[1], expected[1])
    with pytest.raises(AssertionError, match="check_cloud ran"):
        baselines.pca_with_variation(pts, query, k=16)


def test_the_fast_path_is_the_network_where_it_runs_and_pca_where_flat(tiny_knn):
    pts = _plane_with_a_bump()
    query = np.arange(0, len(pts), 3)
    full = predict_with(tiny_knn, pts, query, *NO_TIERS).normals
    result = predict_with(tiny_knn, pts, query, "inference.fast_variation=0.01")
    fast, summary = result.normals, result.summary
    pca, variation = baselines.pca_with_variation(pts, query, k=16)
    flat = variation < 0.01
    assert summary["fast_share"] == pytest.approx(flat.mean())
    assert 0.5 < flat.mean() < 0.999
    np.testing.assert_array_equal(fast[~flat], full[~flat])   # the network, bit for bit
    np.testing.assert_array_equal(fast[flat], pca[flat])
    # and it claims only what is flat: its normals there are the plane's
    far_from_bump = np.linalg.norm(pts[query, :2] - 0.5, axis=1) > 0.6
    assert flat[far_from_bump].mean() > 0.95
    assert np.abs(fast[flat & far_from_bump, 2]).min() > np.cos(np.radians(1.0))
    # the bump's slopes are curved: they go to the network
    slope = np.abs(np.linalg.norm(pts[query, :2] - 0.5, axis=1) - 0.12) < 0.03
    assert (~flat[slope]).mean() > 0.5


def test_the_fast_path_threshold_is_checked(tiny_knn):
    with pytest.raises(InputError, match=r"fast_variation must be in \[0, 1/3\]"):
        predict_with(tiny_knn, _plane_with_a_bump(500), None, "inference.fast_variation=0.5")


def test_surface_variation_is_zero_on_a_plane_and_one_third_for_isotropic_noise():
    rng = np.random.default_rng(1)
    plane = np.column_stack([rng.uniform(-1, 1, (2000, 2)), np.zeros(2000)])
    normals, variation = baselines.pca_with_variation(plane, np.arange(100), k=16)
    assert variation.max() < 1e-12 and np.allclose(np.abs(normals[:, 2]), 1)
    blob = rng.standard_normal((20000, 3))
    _, variation = baselines.pca_with_variation(blob, np.arange(200), k=256)
    assert 0.2 < np.median(variation) <= 1 / 3


def test_export_sets_the_fast_threshold_but_not_the_parameter_layout(tiny_knn, tmp_path, capsys):
    from jaxnormals import cli
    from jaxnormals.inference import load_model

    run = predict.export_model(tiny_knn, tmp_path / "run")
    assert cli.main(["export", str(run), "-o", str(tmp_path / "out"),
                     "--set", "inference.fast_variation=0.01"]) == 0
    out = load_model(tmp_path / "out")
    assert out.config.inference.fast_variation == 0.01
    assert out.config.model == tiny_knn.config.model
    assert cli.main(["export", str(run), "-o", str(tmp_path / "bad"),
                     "--set", "model.head_widths=8"]) == 2
    assert "changes the network's parameters" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def _noisy_plane_with_a_ridge(n=8000, seed=0):
    """A plane (z = 0) with noise as large as the point spacing, and a 90-degree ridge."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-1, 1, (n, 2))
    z = np.where(xy[:, 0] > 0.5, xy[:, 0] - 0.5, 0.0)
    return np.column_stack([xy, z + 0.01 * rng.standard_normal(n)])


def test_the_wide_tier_takes_noisy_flat_points_with_their_wide_pca_normal(tiny_knn):
    pts = _noisy_plane_with_a_ridge()
    query = np.arange(0, len(pts), 4)
    full = predict_with(tiny_knn, pts, query, *NO_TIERS).normals
    result = predict_with(tiny_knn, pts, query, "inference.fast_variation=0.01",
                          "inference.wide_variation=0.01")
    fast, summary = result.normals, result.summary
    small_pca, small = baselines.pca_with_variation(pts, query, k=16)
    wide_pca, wide = baselines.pca_with_variation(
        pts, query, k=tiny_knn.config.inference.wide_neighbours)
    first = small < 0.01
    second = ~first & (wide < 0.01)
    # The noise hides the plane from 16 points, not from 512.
    assert first.mean() < 0.05 and second.mean() > 0.5
    assert summary["fast_shares"] == pytest.approx([first.mean(), second.mean()])
    assert summary["fast_share"] == pytest.approx((first | second).mean())
    np.testing.assert_array_equal(fast[first], small_pca[first])
    np.testing.assert_array_equal(fast[second], wide_pca[second])
    rest = ~(first | second)
    np.testing.assert_array_equal(fast[rest], full[rest])     # the network, bit for bit
    # what it takes lies on one of the two planes, near its normal (a wide neighbourhood
    # close to the crease tilts a little), ...
    slope = pts[query, 0] > 0.5
    truth = np.where(slope[:, None], np.array([-1.0, 0, 1]) / np.sqrt(2), np.array([0.0, 0, 1]))
    error = angle_errors_deg(fast[second], truth[second])
    assert error.max() < 10 and np.quantile(error, 0.9) < 3
    # ... and the ridge's crease goes to the network
    crease = np.abs(pts[query, 0] - 0.5) < 0.05
    assert rest[crease].mean() > 0.9
    # the stages are independent: a fast_variation of 0 leaves the wide one on its own, a
    # wide_variation of 0 the small one
    result = predict_with(tiny_knn, pts, query, "inference.fast_variation=0.0",
                          "inference.wide_variation=0.01")
    alone, summary = result.normals, result.summary
    assert summary["fast_tiers"] == [[512, 0.01]]
    assert summary["fast_shares"] == pytest.approx([(wide < 0.01).mean()])
    np.testing.assert_array_equal(alone[wide < 0.01], wide_pca[wide < 0.01])
    summary = predict_with(tiny_knn, pts, query, "inference.fast_variation=0.01",
                           "inference.wide_variation=0.0").summary
    assert summary["fast_shares"] == pytest.approx([first.mean()])


def _counting_pca(monkeypatch) -> list[int]:
    """Patch the tiers' PCA to record how many points each call tests; returns the list."""
    tested: list[int] = []
    pca = baselines.pca_with_variation

    def counted(points, query_indices=None, **kwargs):
        tested.append(len(points) if query_indices is None else len(query_indices))
        return pca(points, query_indices, **kwargs)

    monkeypatch.setattr(baselines, "pca_with_variation", counted)
    return tested


def test_the_wide_tier_tests_at_the_shared_tiers_anchors_and_shares_their_verdict(
        tiny_knn, monkeypatch):
    pts = _noisy_plane_with_a_ridge()
    n = len(pts)
    wide_pca, wide = baselines.pca_with_variation(
        pts, None, k=tiny_knn.config.inference.wide_neighbours)
    exact = wide < 0.01
    settings = ("inference.fast_variation=0.0", "inference.wide_variation=0.01")
    sharing_on = ("inference.share_angle=16", "inference.share_stride=4",
                  "inference.share_neighbours=48", "inference.share_min_anchors=6")
    tested = _counting_pca(monkeypatch)
    result = predict_with(tiny_knn, pts, None, *settings, *sharing_on)
    # the PCA ran at a quarter of the points (the anchors) and a few at the square's edge
    # (fewer than 6 anchors among their 48 nearest), not at all of them
    assert 0.25 * n <= sum(tested) < 0.32 * n
    taken = result.sources == stages.WIDE_PCA
    assert "tested at every 4th point and shared" in " ".join(result.summary["stages"])
    # the same points as the test at every point, within a few at the border of the flat
    # part, with nearly the same normals
    assert (taken == exact).mean() > 0.97
    error = angle_errors_deg(result.normals[taken & exact], wide_pca[taken & exact])
    assert np.quantile(error, 0.95) < 1.0 and error.max() < 5.0
    # the shared tier's settings off: the test at every point, exactly
    tested.clear()
    alone = predict_with(tiny_knn, pts, None, *settings, "inference.share_angle=0")
    assert sum(tested) == n
    np.testing.assert_array_equal(alone.sources == stages.WIDE_PCA, exact)
    np.testing.assert_array_equal(alone.normals[exact], wide_pca[exact])


def test_on_a_sparse_query_the_shared_wide_tier_tests_each_point_itself(tiny_knn,
                                                                        monkeypatch):
    """Every 8th point: too few anchors near any of them, so each gets its own test (the
    verdict of the test at every point) instead of none."""
    pts = _noisy_plane_with_a_ridge()
    query = np.arange(0, len(pts), 8)
    wide_pca, wide = baselines.pca_with_variation(
        pts, query, k=tiny_knn.config.inference.wide_neighbours)
    tested = _counting_pca(monkeypatch)
    result = predict_with(tiny_knn, pts, query, "inference.fast_variation=0.0",
                          "inference.wide_variation=0.01", "inference.share_angle=16")
    assert sum(tested) > 0.95 * query.size
    taken = result.sources == stages.WIDE_PCA
    assert (wide < 0.01).mean() > 0.5
    assert (taken == (wide < 0.01)).mean() > 0.99
    own = taken & np.all(result.normals == wide_pca, axis=1)
    assert own.sum() > 0.95 * taken.sum()


def test_the_wide_tier_is_dropped_on_clouds_smaller_than_its_neighbourhood(tiny_knn):
    pts = _noisy_plane_with_a_ridge(200)
    result = predict_with(tiny_knn, pts, None, "inference.fast_variation=0.01",
                          "inference.wide_variation=0.3")
    out, summary = result.normals, result.summary
    assert len(summary["fast_shares"]) == 1 and np.isfinite(out).all()


def test_the_wide_threshold_is_checked(tiny_knn):
    with pytest.raises(InputError, match=r"wide_variation must be in \[0, 1/3\]"):
        predict_with(tiny_knn, _plane_with_a_bump(500), None, "inference.wide_variation=-0.1")
    with pytest.raises(Exception, match=r"inference.wide_variation must be in \[0, 1/3\]"):
        from jaxnormals import config
        config.validate(dataclasses.replace(tiny_knn.config, inference=dataclasses.replace(
            tiny_knn.config.inference, wide_variation=0.4)))


def test_the_command_reports_each_tier_and_a_knn_models_counts(tiny_knn, tmp_path, capsys):
    from jaxnormals import cli

    run = predict.export_model(tiny_knn, tmp_path / "run")
    cloud = tmp_path / "plane.xyz"
    np.savetxt(cloud, _noisy_plane_with_a_ridge(), fmt="%.6f")
    assert cli.main(["predict", str(cloud), "-o", str(tmp_path / "out.xyz"), "--ckpt", str(run),
                     "--set", "inference.fast_variation=0.01", "--set",
                     "inference.wide_variation=0.01"]) == 0
    first, second = capsys.readouterr().out.splitlines()
    assert "normals from network " in first and ", flat PCA " in first
    assert ", wide PCA " in first
    assert "model run (knn 48)" in second
    assert cli.main(["predict", str(cloud), "-o", str(tmp_path / "off.xyz"), "--ckpt", str(run),
                     "-q", "--set", "inference.wide_variation=0.5"]) == 2
    assert "wide_variation must be in [0, 1/3]" in capsys.readouterr().err


def _mostly_noisy_plane(n, clean_share, seed=0):
    """A plane whose points have noise 2.5% of its width, but for `clean_share` of them: a
    clean square apart in one corner."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-1, 0.6, (n, 2))
    z = 0.05 * rng.standard_normal(n)
    clean = np.arange(n) < round(clean_share * n)
    xy[clean] = rng.uniform(0.8, 1.0, (clean.sum(), 2))
    z[clean] = 0.0
    return np.column_stack([xy, z]), clean


def test_a_tier_is_skipped_when_its_probe_finds_almost_nothing_flat(monkeypatch):
    n = stages.TIER_PROBE_FROM + 5000
    pts, clean = _mostly_noisy_plane(n, clean_share=0.004)
    query = np.arange(n)
    _, variation = baselines.pca_with_variation(pts, query, k=16)
    assert (variation[clean] < 0.016).mean() > 0.9   # the full pass would take the square
    assert (variation[~clean] < 0.016).mean() < 0.001
    rows = []
    real = baselines.pca_with_variation
    monkeypatch.setattr(baselines, "pca_with_variation",
                        lambda p, q, **kw: rows.append(len(q)) or real(p, q, **kw))
    out = np.zeros((n, 3), np.float32)
    taken, counts = stages.run_tiers(pts, query, [(16, 0.016)], out)
    assert counts == [0] and not taken.any() and not out.any()
    assert rows == [stages.TIER_PROBE]   # the probe only, no pass over every point


def test_a_tier_whose_probe_finds_flat_points_runs_the_full_rule():
    n = stages.TIER_PROBE_FROM + 5000
    pts, clean = _mostly_noisy_plane(n, clean_share=0.2)
    query = np.arange(n)
    pca, variation = baselines.pca_with_variation(pts, query, k=16)
    out = np.zeros((n, 3), np.float32)
    taken, counts = stages.run_tiers(pts, query, [(16, 0.016)], out)
    np.testing.assert_array_equal(taken, variation < 0.016)
    assert counts == [int(taken.sum())] and taken[clean].mean() > 0.9
    np.testing.assert_array_equal(out[taken], pca[taken])
    # a small query is never probed: the full rule, even where almost nothing is flat
    small, small_clean = _mostly_noisy_plane(20_000, clean_share=0.004)
    taken, _ = stages.run_tiers(small, np.arange(20_000), [(16, 0.016)],
                                np.zeros((20_000, 3), np.float32))
    assert taken[small_clean].mean() > 0.9
