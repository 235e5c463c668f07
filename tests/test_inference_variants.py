"""bench/inference_variants.py: the groups its table is cut by."""

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("bench_inference_variants",
                                               ROOT / "bench" / "inference_variants.py")
variants = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(variants)


def test_cloud_names_give_their_point_count_and_category():
    assert variants.groups_of("skull100k_noise_white_1.00e-01") == ("100k", "high")
    assert variants.groups_of("spot25k_noise_white_5.00e-02") == ("25k", "med")
    assert variants.groups_of("angle_block5k_noise_white_1.00e-02") == ("5k", "low")
    assert variants.groups_of("validationroom0_300k") == ("300k", "clean")
    assert variants.groups_of("abc8_00000007100k") == ("100k", "clean")
    assert variants.groups_of("abc8_0000000725k_noise_white_1.00e-01") == ("25k", "high")
    assert variants.groups_of("abc8_000000075k_ddist_minmax") == ("5k", "gradient")
    assert variants.groups_of("spot100k_ddist_minmax_layers") == ("100k", "stripes")
