"""bench/inference_variants.py: the neighbour filter and the cloud-name groups."""

import importlib.util
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("bench_inference_variants",
                                               ROOT / "bench" / "inference_variants.py")
variants = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(variants)


def _unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def test_the_filter_averages_sign_aligned_neighbours_within_the_angle():
    own = _unit([[0.0, 0.0, 1.0]])
    tilt = np.radians(10.0)
    # Two neighbours tilted 10 degrees either way (one given flipped), one at 60 degrees.
    around = np.array([[[np.sin(tilt), 0.0, np.cos(tilt)],
                        [np.sin(tilt), 0.0, -np.cos(tilt)],
                        [np.sin(np.radians(60)), 0.0, np.cos(np.radians(60))]]])
    filtered = variants.neighbour_filter(own, around, max_angle=25.0)
    # The flipped neighbour becomes (-sin, 0, cos): the two cancel in x; the 60-degree one is out.
    np.testing.assert_allclose(filtered, [[0.0, 0.0, 1.0]], atol=1e-12)
    wide = variants.neighbour_filter(own, around, max_angle=90.0)
    assert wide[0, 0] > 0.1  # now the 60-degree neighbour pulls it over
    np.testing.assert_allclose(np.linalg.norm(wide, axis=1), 1.0)


def test_the_filter_keeps_a_point_with_no_neighbour_within_the_angle():
    own = _unit([[0.0, 1.0, 0.0]])
    around = _unit([[[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]])
    np.testing.assert_allclose(variants.neighbour_filter(own, around, 15.0), own)


def test_cloud_names_give_their_point_count_and_noise_level():
    assert variants.groups_of("skull100k_noise_white_1.00e-01") == ("100k", "high")
    assert variants.groups_of("spot25k_noise_white_5.00e-02") == ("25k", "med")
    assert variants.groups_of("angle_block5k_noise_white_1.00e-02") == ("5k", "low")
    assert variants.groups_of("validationroom0_300k") == ("300k", "clean")
    assert variants.groups_of("abc8_00000007100k") == ("100k", "clean")
    assert variants.groups_of("abc8_0000000725k_noise_white_1.00e-01") == ("25k", "high")
    assert variants.groups_of("abc8_000000075k_ddist_minmax") == ("5k", "clean")
