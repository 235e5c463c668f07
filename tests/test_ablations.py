"""bench/ablations.py: each variant is its base config with exactly its one change."""

import dataclasses
import importlib.util
from pathlib import Path

import pytest

from jaxnormals import config as cfg
from jaxnormals.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("bench_ablations", ROOT / "bench" / "ablations.py")
ablations = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(ablations)


@pytest.fixture
def base():
    config = cfg.override(cfg.load_preset(ROOT / "configs" / "cpu.py"),
                          ["model.scales=0.03,0.04", "model.neighbourhood=knn",
                           "model.neighbours=64,256", "data.thetas=0.8,0.5"])
    return cfg.validate(config)


def _changed(a, b) -> dict:
    """{section.field: (a's, b's)} for every field that differs."""
    out = {}
    for section in ("model", "data", "train", "inference"):
        x, y = getattr(a, section), getattr(b, section)
        for f in dataclasses.fields(x):
            if getattr(x, f.name) != getattr(y, f.name):
                out[f"{section}.{f.name}"] = (getattr(x, f.name), getattr(y, f.name))
    return out


def test_each_variant_changes_only_its_field(base):
    assert ablations.variant_names(base) == ["base", "no-plane", "scale-0.03", "scale-0.04",
                                             "fit", "fit-residual", "fit-no-plane"]
    changes = {name: _changed(base, ablations.variant_config(base, name))
               for name in ablations.variant_names(base)}
    assert changes["base"] == {}
    assert changes["no-plane"] == {"model.plane_classifier": (True, False)}
    # A single scale keeps that scale's neighbour count and LPFC threshold.
    assert changes["scale-0.04"] == {"model.scales": ((0.03, 0.04), (0.04,)),
                                     "model.neighbours": ((64, 256), (256,)),
                                     "data.thetas": ((0.8, 0.5), (0.5,))}
    assert changes["fit"] == {"model.normal_head": ("regress", "weighted_fit")}
    assert changes["fit-residual"] == {"model.normal_head": ("regress", "weighted_fit"),
                                       "model.fit_residual": (False, True)}
    assert changes["fit-no-plane"] == {"model.normal_head": ("regress", "weighted_fit"),
                                       "train.plane_loss_weight": (1.0, 0.0)}
    for name in ablations.variant_names(base):
        cfg.validate(ablations.variant_config(base, name))


def test_unknown_variants_and_test_lists_are_refused(base, tmp_path):
    with pytest.raises(ConfigError, match="unknown variant 'jet'"):
        ablations.variant_config(base, "jet")
    with pytest.raises(ConfigError, match="not one of the config's scales"):
        ablations.variant_config(base, "scale-0.05")
    with pytest.raises(ConfigError, match="chosen on validation"):
        ablations.main(["--data", str(tmp_path), "--testset", "testset_all.txt",
                        "--out", str(tmp_path / "out")])
    with pytest.raises(ConfigError, match="at least two distinct seeds"):
        ablations.main(["--data", str(tmp_path), "--seeds", "0", "--out", str(tmp_path)])


def test_the_table_gives_each_variants_seeds_and_spread():
    results = {"base": {0: {"mean": 10.0}, 1: {"mean": 12.0}},
               "fit": {0: {"mean": 9.0}, 1: {"mean": 10.0}}}
    markdown, summary = ablations.table(results)
    assert "| fit | 9.00 | 10.00 | 9.50 | 0.71 | 1.00 | -13.6% |" in markdown
    assert summary["base"]["sd"] == pytest.approx(2 ** 0.5)
