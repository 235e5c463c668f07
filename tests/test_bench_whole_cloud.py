"""bench/whole_cloud.py's variants and tables, and the machine kind every bench line names."""

import importlib.util
from pathlib import Path

import pytest

from jaxnormals.options import Preset

ROOT = Path(__file__).resolve().parents[1]


def _load(name):
    spec = importlib.util.spec_from_file_location(f"bench_{name}", ROOT / "bench" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


whole_cloud = _load("whole_cloud")
sampler = _load("sampler")


def test_a_variant_is_a_preset_and_settings():
    name, options = whole_cloud.parse_variant(
        "default+filter=balanced,inference.filter_neighbours=12,inference.filter_angle=20")
    assert name == "default+filter"
    assert options.preset is Preset.BALANCED
    assert options.settings == ("inference.filter_neighbours=12", "inference.filter_angle=20")
    assert whole_cloud.parse_variant("network=exact")[1].preset is Preset.EXACT


def test_a_variant_without_a_name_is_refused():
    with pytest.raises(SystemExit, match="NAME=PRESET"):
        whole_cloud.parse_variant("exact")


def test_the_table_is_cut_by_point_count_and_category():
    names = ["skull100k", "skull100k_noise_white_1.00e-01", "spot25k_noise_white_1.00e-01",
             "abc8_00000007100k_ddist_minmax", "abc8_00000007100k_ddist_minmax_layers"]
    rows = [{"rmse": 2.0}, {"rmse": 10.0}, {"rmse": 30.0}, {"rmse": 4.0}, {"rmse": 6.0}]
    table = whole_cloud.summarise(rows, names, "rmse")
    assert table == {"all": 10.4, "100k": 5.5, "clean": 2.0, "high": 20.0, "25k": 30.0,
                     "gradient": 4.0, "stripes": 6.0}


@pytest.mark.parametrize("flags, kind", [
    ({"avx2", "avx512f", "avx512_bf16", "amx_tile"}, " (AMX)"),
    ({"avx2", "avx512f", "avx512_bf16"}, " (AVX512-BF16)"),
    ({"avx2", "avx512f"}, " (AVX-512)"),
    ({"avx2", "fma"}, " (AVX2 only)"),
    ({"sse2"}, ""),
])
def test_the_machine_names_its_widest_cpu_feature(flags, kind):
    assert sampler.cpu_kind(flags) == kind
