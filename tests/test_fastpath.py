"""The fast path: PCA normals on flat, clean neighbourhoods, the network elsewhere."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from jaxnormals import baselines, predict
from jaxnormals.config import load_preset
from jaxnormals.errors import InputError
from jaxnormals.inference import Model, random_model

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


@pytest.fixture(scope="module")
def tiny_knn():
    m = random_model(load_preset(CONFIGS / "tiny.py"), seed=0)
    mc = dataclasses.replace(m.config.model, neighbourhood="knn", neighbours=(48,))
    return Model(dataclasses.replace(m.config, model=mc), m.variables, "knn")


def _plane_with_a_bump(n=6000, seed=0):
    """A flat square (z = 0) with a Gaussian bump in one corner, slightly noisy."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-1, 1, (n, 2))
    z = 0.4 * np.exp(-((xy[:, 0] - 0.5) ** 2 + (xy[:, 1] - 0.5) ** 2) / 0.02)
    return np.column_stack([xy, z + 1e-4 * rng.standard_normal(n)])


def test_the_fast_path_is_the_network_where_it_runs_and_pca_where_flat(tiny_knn):
    pts = _plane_with_a_bump()
    query = np.arange(0, len(pts), 3)
    full = predict.predict_normals(tiny_knn, pts, query, fast_variation=0.0)
    summary = {}
    fast = predict.predict_normals(tiny_knn, pts, query, fast_variation=0.01, summary=summary)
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
        predict.predict_normals(tiny_knn, _plane_with_a_bump(500), fast_variation=0.5)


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
