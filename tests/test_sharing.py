"""The shared tier: the network at anchors, their agreeing mean at the points between."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from jaxnormals import predict
from jaxnormals.config import ConfigError, InferenceConfig, load_preset, validate
from jaxnormals.errors import InputError
from jaxnormals.inference import random_model, sharing

from .conftest import NO_TIERS, predict_with

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def _roof(n_side=60, seed=0):
    """Two planes meeting at a 90-degree crease along x = 0 (z = |x|), jittered grid."""
    rng = np.random.default_rng(seed)
    x, y = np.meshgrid(np.linspace(-1, 1, 2 * n_side), np.linspace(-1, 1, n_side))
    xy = np.column_stack([x.ravel(), y.ravel()]) + 1e-3 * rng.standard_normal((x.size, 2))
    pts = np.column_stack([xy, np.abs(xy[:, 0])])
    normals = np.column_stack([-np.sign(xy[:, 0]), np.zeros(len(xy)), np.ones(len(xy))])
    return pts, normals / np.sqrt(2)


def test_anchors_are_every_stride_th_point_and_spread_evenly():
    rng = np.random.default_rng(0)
    line = np.column_stack([np.arange(400.0), np.zeros(400), np.zeros(400)])
    tree = cKDTree(line)
    centres = rng.permutation(400)
    anchors = sharing.anchor_positions(tree, centres, 4)
    assert anchors.size == 100 and np.all(np.diff(anchors) > 0)
    xs = np.sort(line[centres[anchors], 0])
    # even at the scale of a tree leaf (16 points; the order inside a leaf is the tree's)
    assert np.diff(xs).max() <= 3 * 4
    windows = np.histogram(xs, bins=np.arange(0, 401, 16))[0]
    assert windows.min() >= 2 and windows.max() <= 6
    with pytest.raises(InputError, match="stride must be >= 2"):
        sharing.anchor_positions(tree, centres, 1)


def test_shared_normals_are_the_anchors_mean_and_a_crease_is_left_to_the_network():
    pts, truth = _roof()
    tree = cKDTree(pts)
    query = np.arange(len(pts))
    anchors = query[sharing.anchor_positions(tree, query, 2)]
    rest = np.setdiff1d(query, anchors)
    # unoriented: half the anchors' normals flipped; the mean must align them first
    flips = np.where(np.random.default_rng(1).random(anchors.size) < 0.5, -1.0, 1.0)
    normals, shared = sharing.share_from_anchors(
        pts, tree, rest, anchors, truth[anchors] * flips[:, None], neighbours=16,
        min_anchors=2, max_angle=5.0)
    spacing = 2 / 119
    crease = np.abs(pts[rest, 0]) < spacing
    away = np.abs(pts[rest, 0]) > 4 * spacing
    assert shared[away].mean() > 0.99
    assert not shared[crease].any()
    cosine = np.abs(np.sum(normals[shared] * truth[rest[shared]], axis=1))
    assert cosine.min() > 1 - 1e-6
    # at least min_anchors anchors near: none can have more than the neighbours looked at
    _, none = sharing.share_from_anchors(pts, tree, rest, anchors, truth[anchors],
                                         neighbours=16, min_anchors=17, max_angle=5.0)
    assert not none.any()


def test_a_sparse_query_has_no_anchors_near_its_points():
    pts, truth = _roof()
    tree = cKDTree(pts)
    query = np.random.default_rng(2).choice(len(pts), size=len(pts) // 50, replace=False)
    positions = sharing.anchor_positions(tree, query, 2)
    rest = np.setdiff1d(query, query[positions])
    _, shared = sharing.share_from_anchors(pts, tree, rest, query[positions],
                                           truth[query[positions]], neighbours=16,
                                           min_anchors=2, max_angle=45.0)
    assert shared.mean() < 0.02


def test_anchor_normals_must_match_the_anchors():
    pts, truth = _roof(10)
    tree = cKDTree(pts)
    with pytest.raises(InputError, match=r"anchor_normals has shape \(5, 3\), expected \(4, 3\)"):
        sharing.share_from_anchors(pts, tree, np.arange(10), np.arange(10, 14), truth[:5],
                                   neighbours=8, min_anchors=1, max_angle=5.0)


def test_a_flat_test_is_shared_from_the_anchors_by_their_majority():
    """`share_flat` on the roof with a made-up verdict: flat where x < 0.5."""
    pts, truth = _roof()
    tree = cKDTree(pts)
    centres = np.arange(len(pts))
    flat_side = pts[:, 0] < 0.5
    calls = []

    def flat_pca(rows):
        calls.append(rows)
        return truth[centres[rows]].astype(np.float32), flat_side[centres[rows]]

    normals, flat, shared = sharing.share_flat(pts, tree, centres, flat_pca, stride=4,
                                               neighbours=16, min_anchors=2, max_angle=5.0)
    anchors = sharing.anchor_positions(tree, centres, 4)
    np.testing.assert_array_equal(calls[0], anchors)
    is_anchor = np.isin(centres, anchors)
    np.testing.assert_array_equal(flat[is_anchor], flat_side[is_anchor])
    assert not shared[is_anchor].any()
    # a non-anchor: flat where at least 2 of its anchors are, more than half of them, and
    # they agree (away from the crease they do); not flat at the crease
    rest = centres[~is_anchor]
    _, near = tree.query(pts[rest], k=16)
    near_anchor = np.isin(near, anchors)
    votes = (near_anchor & flat_side[near]).sum(axis=1)
    expected = (votes >= 2) & (2 * votes > near_anchor.sum(axis=1))
    # only the anchors were tested, and the few points with fewer than 2 anchors near
    few = near_anchor.sum(axis=1) < 2
    np.testing.assert_array_equal(np.sort(np.concatenate(calls[1:])), rest[few])
    assert 0 < few.sum() < 0.03 * len(pts)
    expected[few] = flat_side[rest][few]
    spacing = 2 / 119
    away = np.abs(pts[rest, 0]) > 4 * spacing
    np.testing.assert_array_equal(flat[rest][away], expected[away])
    assert 0 < (expected[away] != flat_side[rest][away]).sum() < 0.02 * away.sum()
    # at the crease, where its anchors lie on both planes, they disagree: not flat
    crease = np.abs(pts[rest, 0]) < spacing
    both = (near_anchor & (pts[near, 0] < 0)).any(axis=1) & \
        (near_anchor & (pts[near, 0] > 0)).any(axis=1)
    assert (crease & both & ~few).sum() > 40 and not flat[rest][crease & both & ~few].any()
    np.testing.assert_array_equal(shared[rest], flat[rest] & ~few)
    # away from the crease, the mean of equal normals (near it, anchors all on one plane
    # may lend theirs to a point on the other, as in the shared tier)
    off_crease = flat & (np.abs(pts[:, 0]) > 4 * spacing)
    cosine = np.abs(np.sum(normals[off_crease] * truth[off_crease], axis=1))
    assert cosine.min() > 1 - 1e-6


def _smooth_sheet(n=4000, seed=0):
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-1, 1, (n, 2))
    return np.column_stack([xy, 0.3 * np.sin(2 * xy[:, 0]) + 1e-3 * rng.standard_normal(n)])


def test_the_shared_tier_runs_the_network_at_anchors_and_unshared_points(tiny_knn):
    pts = _smooth_sheet()
    full = predict_with(tiny_knn, pts, None, *NO_TIERS, "inference.share_angle=0.0").normals
    result = predict_with(tiny_knn, pts, None, *NO_TIERS, "inference.share_angle=10.0")
    out, summary = result.normals, result.summary
    # what the tier must give, from the full network's normals alone
    tree, query = cKDTree(pts), np.arange(len(pts))
    tier = tiny_knn.config.inference
    anchors = sharing.anchor_positions(tree, query, tier.share_stride)
    rest = np.setdiff1d(query, anchors)
    means, shared = sharing.share_from_anchors(
        pts, tree, rest, anchors, full[anchors], neighbours=tier.share_neighbours,
        min_anchors=tier.share_min_anchors, max_angle=10.0)
    assert 0.2 < shared.mean() < 1.0
    assert summary["shared_share"] == pytest.approx(shared.sum() / len(pts))
    np.testing.assert_array_equal(out[anchors], full[anchors])
    np.testing.assert_array_equal(out[rest[~shared]], full[rest[~shared]])
    np.testing.assert_allclose(out[rest[shared]], means[shared], atol=1e-6)
    # each shared normal is within the angle of the network's own normal there
    cosine = np.abs(np.sum(out[rest[shared]] * full[rest[shared]], axis=1))
    assert np.degrees(np.arccos(np.clip(cosine, 0, 1))).max() < 2 * 10.0


def test_the_shared_tier_leaves_bbox_models_alone():
    m = random_model(load_preset(CONFIGS / "tiny.py"), seed=0)
    pts = _smooth_sheet(1500)
    result = predict_with(m, pts, None, *NO_TIERS, "inference.share_angle=10.0")
    out, summary = result.normals, result.summary
    np.testing.assert_array_equal(out, predict_with(m, pts, None, *NO_TIERS).normals)
    assert summary["shared_share"] == 0.0


def test_the_share_angle_is_checked(tiny_knn):
    with pytest.raises(InputError, match=r"share_angle must be in \[0, 90\) degrees"):
        predict_with(tiny_knn, _smooth_sheet(200), None, "inference.share_angle=90.0")
    config = load_preset(CONFIGS / "tiny.py")
    for bad in ({"share_angle": -1.0}, {"share_stride": 1}, {"share_min_anchors": 0},
                {"share_min_anchors": 49}):
        with pytest.raises(ConfigError, match="inference.share_"):
            validate(dataclasses.replace(
                config, inference=dataclasses.replace(InferenceConfig(), **bad)))


def test_the_command_reports_the_shared_tier(tiny_knn, tmp_path, capsys):
    from jaxnormals import cli

    run = predict.export_model(tiny_knn, tmp_path / "run")
    cloud = tmp_path / "sheet.xyz"
    np.savetxt(cloud, _smooth_sheet(3000))
    assert cli.main(["predict", str(cloud), "-o", str(tmp_path / "out.xyz"), "--ckpt", str(run),
                     "--set", "inference.share_angle=10"]) == 0
    assert ", shared " in capsys.readouterr().out


def test_the_summary_names_the_anchors_stride_in_words(tiny_knn):
    from jaxnormals.inference import stages

    assert [stages._ordinal(n) for n in (2, 3, 4, 11, 12, 21, 22, 101)] == \
        ["2nd", "3rd", "4th", "11th", "12th", "21st", "22nd", "101st"]
    lines = predict_with(tiny_knn, _smooth_sheet(3000), None, "inference.share_angle=10",
                         "inference.share_stride=2").summary["stages"]
    assert any("at every 2nd point" in line for line in lines)


@pytest.mark.parametrize("wide", [(), ("inference.wide_variation=0.006",)],
                         ids=["", "wide-shared"])
def test_one_progress_bar_counts_every_point_once(tiny_knn, monkeypatch, wide):
    from tqdm.auto import tqdm

    from jaxnormals.inference import stages

    closed = []

    class Bar(tqdm):
        def close(self):
            closed.append((self.n, self.total))
            super().close()

    monkeypatch.setattr(stages, "tqdm", Bar)
    pts = _smooth_sheet(3000)
    rough = pts[:, 0] > 0  # noisy there: the fast path takes the other half
    pts[rough, 2] += 0.02 * np.random.default_rng(3).standard_normal(rough.sum())
    summary = predict_with(tiny_knn, pts, None, "inference.fast_variation=0.002",
                           "inference.share_angle=10.0", *wide, progress=True).summary
    assert 0 < summary["fast_share"] < 1 and summary["shared_share"] > 0  # all three count
    if wide:  # and the wide tier, tested at anchors and shared
        assert 0 < summary["shares"]["wide PCA"] < 1 and "and shared" in summary["stages"][1]
    assert closed[0] == (len(pts), len(pts))  # (tqdm may close again when collected)
