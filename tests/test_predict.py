"""The library entry point: estimate_normals, its options, the stages of a whole-cloud
prediction (sources, presets, tiny clouds, overrides), and the shipped weights."""

from pathlib import Path

import numpy as np
import pytest

from jaxnormals import baselines, inference, predict
from jaxnormals.errors import InputError
from jaxnormals.options import FAST_WIDE_VARIATION, Neighbourhood, PredictOptions, Preset, Rule
from jaxnormals.orientation import orient_mst
from tests.conftest import plane_cloud
from tests.conftest import unit_sphere as _sphere


def test_estimate_normals_composes_prediction_and_orientation(tiny, exported):
    pts = _sphere(2000, seed=3)
    raw = predict.estimate_normals(pts, model=tiny)
    assert raw.dtype == np.float32 and raw.shape == (2000, 3)
    np.testing.assert_array_equal(raw, inference.cloud_normals(tiny, pts).normals)
    np.testing.assert_array_equal(predict.estimate_normals(pts, model=str(exported),
                                                           orient=True),
                                  orient_mst(pts, raw))
    facing = predict.estimate_normals(pts, model=tiny, orient=(0, 0, 0))
    assert (np.sum(facing * -pts, axis=1) >= 0).all()


def _bumpy_plane(n: int, seed: int = 0) -> np.ndarray:
    """A plane with a bump in its middle: flat PCA takes the plane, the network the bump."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-1, 1, size=(n, 2))
    z = 0.3 * np.exp(-np.sum(xy ** 2, axis=1) / 0.05)
    return np.column_stack([xy, z])


# A random network agrees with itself only loosely: a wide angle lets the shared tier share.
STAGES_ON = ("inference.fast_variation=0.01", "inference.share_angle=89")


def test_options_are_checked_once_and_read_strings():
    options = PredictOptions(neighbourhood="radius:0.5", preset="fast", orient="consistent",
                             settings="inference.chunk_size=1000")
    assert options.neighbourhood == Neighbourhood(Rule.RADIUS, 0.5)
    assert options.preset is Preset.FAST and str(options.orient) == "consistent"
    assert options.settings == ("inference.chunk_size=1000",)
    assert Neighbourhood.parse("knn=12").neighbours == 12 and str(Neighbourhood()) == "model"
    with pytest.raises(InputError, match="take no value|takes no value"):
        Neighbourhood(Rule.MODEL, 3)
    with pytest.raises(InputError, match="unknown config field 'fast'"):
        PredictOptions(settings=("inference.fast=1",))


def test_presets_resolve_the_models_settings():
    from jaxnormals.config import InferenceConfig

    shipped = InferenceConfig(fast_variation=0.004, share_angle=16.0)
    assert PredictOptions().inference(shipped) == shipped
    exact = PredictOptions(preset="exact").inference(shipped)
    assert (exact.fast_variation, exact.wide_variation, exact.share_angle) == (0, 0, 0)
    assert PredictOptions(preset="fast").inference(shipped).wide_variation == FAST_WIDE_VARIATION
    # The expert settings come after the preset, the dtype last.
    mixed = PredictOptions(preset="exact", dtype="float32",
                           settings=("inference.share_angle=5", "inference.dtype=bfloat16"))
    resolved = mixed.inference(shipped)
    assert resolved.share_angle == 5 and resolved.fast_variation == 0
    assert resolved.dtype == "float32"


def _with_stages(model):
    """`model` whose own settings turn flat PCA and the shared tier on."""
    import dataclasses

    settings = dataclasses.replace(model.config.inference, fast_variation=0.01, share_angle=89.0)
    return inference.Model(dataclasses.replace(model.config, inference=settings),
                           model.variables, model.name)


def test_exact_preset_is_the_network_at_every_point(tiny_knn):
    pts = _bumpy_plane(3000)
    model = _with_stages(tiny_knn)
    normals, sources, names = predict.estimate_normals(pts, model=model, preset="exact",
                                                       return_sources=True)
    assert set(sources.tolist()) == {names.index("network")}
    np.testing.assert_array_equal(normals, inference.run_network(model, pts).normals)
    # ... as every classical stage turned off by its setting gives; balanced runs the
    # model's stages.
    every_stage_off = PredictOptions(settings=("inference.fast_variation=0.0",
                                               "inference.wide_variation=0.0",
                                               "inference.share_angle=0.0"))
    np.testing.assert_array_equal(
        normals, inference.cloud_normals(model, pts, every_stage_off).normals)
    _, sources, _ = predict.estimate_normals(pts, model=model, return_sources=True)
    assert len(set(sources.tolist())) == 3


def test_sources_say_which_stage_answered_each_point(tiny_knn):
    pts = _bumpy_plane(3000)
    model = inference.Model(tiny_knn.config, tiny_knn.variables, "knn")
    result = inference.cloud_normals(model, pts, PredictOptions(settings=STAGES_ON))
    names = result.source_names
    flat = result.sources == names.index("flat PCA")
    shared = result.sources == names.index("shared")
    network = result.sources == names.index("network")
    assert flat.any() and shared.any() and network.any()
    assert (flat | shared | network).all()
    # Flat PCA's normals are the 16-point PCA normals; the network's are the full network's.
    np.testing.assert_allclose(result.normals[flat], baselines.pca_normals(
        pts, np.flatnonzero(flat), k=16), atol=1e-6)
    full = inference.run_network(model, pts).normals
    np.testing.assert_array_equal(result.normals[network], full[network])
    # The summary in plain words, its shares from the sources.
    summary = result.summary
    assert summary["shares"]["flat PCA"] == pytest.approx(flat.mean())
    assert summary["sources_text"].startswith("network ") and "flat PCA" in summary["sources_text"]
    assert summary["patches"].startswith("48 nearest points (the model's rule")
    assert [line.split(":")[0] for line in summary["stages"]] == [
        "flat PCA", "wide PCA", "shared"]


def test_fast_preset_turns_the_wide_tier_on(tiny_knn):
    rng = np.random.default_rng(1)
    pts = plane_cloud(4000, seed=2) + rng.normal(scale=0.004, size=(4000, 3))
    result = inference.cloud_normals(tiny_knn, pts, PredictOptions(
        preset="fast", settings=("inference.fast_variation=0.0001",)))
    assert "wide PCA" in result.summary["shares"]
    assert any(line.startswith("wide PCA: ") and "512 nearest" in line
               for line in result.summary["stages"])
    balanced = inference.cloud_normals(tiny_knn, pts, PredictOptions(
        settings=("inference.fast_variation=0.0001",)))
    assert "wide PCA" not in balanced.summary["shares"]


def test_a_cloud_smaller_than_the_smallest_patch_gets_classical_normals(tiny_knn):
    three = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [0.0, 2.0, 1.0]])
    with pytest.warns(UserWarning, match="fewer than the model's smallest patch"):
        normals, sources, names = predict.estimate_normals(three, model=tiny_knn,
                                                           return_sources=True)
    np.testing.assert_allclose(np.abs(normals), np.tile([0.0, 0.0, 1.0], (3, 1)), atol=1e-7)
    assert [names[s] for s in sources] == ["classical"] * 3
    small = plane_cloud(40)  # fewer than the 48 points of tiny_knn's patch
    result = inference.cloud_normals(tiny_knn, small)
    assert result.summary["stages"] == ["classical: 100% (PCA of the 10 nearest points)"]
    plane = np.array([-0.3, 0.2, 1.0]) / np.linalg.norm([-0.3, 0.2, 1.0])  # plane_cloud's
    assert np.degrees(np.arccos(np.abs(result.normals @ plane))).max() < 5


def test_k_larger_than_the_cloud_is_an_error_not_a_clamp(tiny_knn):
    pts = _sphere(500)
    with pytest.raises(InputError, match="knn:501: the cloud has only 500 points"):
        predict.estimate_normals(pts, model=tiny_knn, neighbourhood="knn:501")
    result = inference.cloud_normals(tiny_knn, pts, PredictOptions(neighbourhood="knn:500"))
    assert result.summary["rule"] == "knn 500"


def test_the_summary_names_the_stages_an_override_does_not_reach(tiny_knn):
    pts = _bumpy_plane(2000)
    result = inference.cloud_normals(tiny_knn, pts, PredictOptions(
        neighbourhood="knn:30", settings=STAGES_ON))
    unreached = [line for line in result.summary["stages"] if "override does not apply" in line]
    assert [line.split(":")[0] for line in unreached] == ["flat PCA", "shared"]
    assert result.summary["patches"].startswith("30 nearest points (neighbourhood knn:30")
    plain = inference.cloud_normals(tiny_knn, pts, PredictOptions(settings=STAGES_ON))
    assert not any("override" in line for line in plain.summary["stages"])


def test_the_shared_tier_says_why_it_is_off_on_ball_patches(tiny):
    result = inference.cloud_normals(tiny, _bumpy_plane(1000), PredictOptions(
        settings=("inference.share_angle=10",)))
    assert "shared: off (it needs knn patches; these are balls)" in result.summary["stages"]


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
    err = _angles(inference.cloud_normals(model, sphere, query_indices=q).normals, sphere[q])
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
    err = _angles(inference.cloud_normals(model, cube, query_indices=q).normals, truth[q])
    assert np.median(err) < 3.0 and np.percentile(err, 90) < 6.0, (np.median(err), err.mean())
    # The whole pipeline with orientation, on a smaller sphere (every point is predicted).
    small = _sphere(6_000)
    oriented = predict.estimate_normals(small, model=model, orient=True)
    assert (np.sum(oriented * small, axis=1) > 0).mean() > 0.999
