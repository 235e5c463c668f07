"""The library entry point and the command's checks: estimate_normals, --scales, shipped weights."""

from pathlib import Path

import numpy as np
import pytest

from jaxnormals import predict
from jaxnormals.errors import InputError
from jaxnormals.orientation import orient_mst
from tests.conftest import unit_sphere as _sphere


def test_check_scales(tiny):
    predict.check_scales(tiny, None)
    predict.check_scales(tiny, [0.05])
    with pytest.raises(InputError, match="trained with scales 0.05"):
        predict.check_scales(tiny, [0.02])
    with pytest.raises(InputError, match="trained with scales"):
        predict.check_scales(tiny, [0.05, 0.1])


def test_estimate_normals_composes_prediction_and_orientation(tiny, exported):
    pts = _sphere(2000, seed=3)
    raw = predict.estimate_normals(pts, model=tiny)
    assert raw.dtype == np.float32 and raw.shape == (2000, 3)
    np.testing.assert_array_equal(raw, predict.predict_normals(tiny, pts))
    np.testing.assert_array_equal(predict.estimate_normals(pts, model=str(exported),
                                                           orient=True),
                                  orient_mst(pts, raw))
    facing = predict.estimate_normals(pts, model=tiny, viewpoint=(0, 0, 0))
    assert (np.sum(facing * -pts, axis=1) >= 0).all()


def test_jax_example_runs():
    import runpy

    runpy.run_path(str(Path(__file__).resolve().parents[1] / "docs" / "jax_example.py"))


# --- the shipped weights: geometry accuracy (a random model cannot do this) -------------

SHIPPED = (predict.default_model_path() / "config.json").is_file()


def _angles(pred, truth):
    cos = np.clip(np.abs(np.sum(pred * truth, axis=1)), 0, 1)
    return np.degrees(np.arccos(cos))


@pytest.mark.skipif(not SHIPPED, reason="no shipped weights in jaxnormals/weights/default "
                                        "(the lead ships them after training)")
def test_shipped_model_on_a_sphere_and_a_cube():
    model = predict.load_default_model()
    rng = np.random.default_rng(0)
    sphere = _sphere(50_000)
    q = rng.choice(sphere.shape[0], 2000, replace=False)
    err = _angles(predict.predict_normals(model, sphere, q), sphere[q])
    assert np.median(err) < 3.0 and np.percentile(err, 90) < 6.0, (np.median(err), err.mean())
    # Cube [-1, 1]^3 surface: the six face normals; only points away from the edges count.
    face = rng.integers(0, 6, 60_000)
    axis, side = face % 3, np.where(face < 3, -1.0, 1.0)
    cube = rng.uniform(-1, 1, size=(60_000, 3))
    cube[np.arange(60_000), axis] = side
    truth = np.zeros_like(cube)
    truth[np.arange(60_000), axis] = side
    radius = max(model.scales) * np.sqrt(12)  # patch radius: scale * bbox diagonal
    inner = np.abs(np.where(truth != 0, 0, cube)).max(axis=1) < 1 - 1.2 * radius
    q = rng.choice(np.flatnonzero(inner), 2000, replace=False)
    err = _angles(predict.predict_normals(model, cube, q), truth[q])
    assert np.median(err) < 3.0 and np.percentile(err, 90) < 6.0, (np.median(err), err.mean())
    # The whole pipeline with orientation, on a smaller sphere (every point is predicted).
    small = _sphere(6_000)
    oriented = predict.estimate_normals(small, model=model, orient=True)
    assert (np.sum(oriented * small, axis=1) > 0).mean() > 0.999
