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
                                             "bbox", "fit", "fit-residual", "fit-no-plane"]
    changes = {name: _changed(base, ablations.variant_config(base, name))
               for name in ablations.variant_names(base)}
    assert changes["base"] == {}
    assert changes["no-plane"] == {"model.plane_classifier": (True, False)}
    # A single scale keeps that scale's neighbour count and LPFC threshold.
    assert changes["scale-0.04"] == {"model.scales": ((0.03, 0.04), (0.04,)),
                                     "model.neighbours": ((64, 256), (256,)),
                                     "data.thetas": ((0.8, 0.5), (0.5,))}
    assert changes["bbox"] == {"model.neighbourhood": ("knn", "bbox"),
                               "model.neighbours": ((64, 256), ())}
    assert changes["fit"] == {"model.normal_head": ("regress", "weighted_fit")}
    assert changes["fit-residual"] == {"model.normal_head": ("regress", "weighted_fit"),
                                       "model.fit_residual": (False, True)}
    assert changes["fit-no-plane"] == {"model.normal_head": ("regress", "weighted_fit"),
                                       "train.plane_loss_weight": (1.0, 0.0)}
    for name in ablations.variant_names(base):
        cfg.validate(ablations.variant_config(base, name))


def test_a_ball_config_has_no_bbox_variant(base):
    balls = cfg.validate(dataclasses.replace(base, model=dataclasses.replace(
        base.model, neighbourhood="bbox", neighbours=())))
    assert "bbox" not in ablations.variant_names(balls)
    with pytest.raises(ConfigError, match="must be knn ones"):
        ablations.variant_config(balls, "bbox")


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
    with pytest.raises(ConfigError, match="an angle in"):
        ablations.main(["--data", str(tmp_path), "--filter", "12", "--filter-angle", "90",
                        "--out", str(tmp_path)])
    with pytest.raises(ConfigError, match="and --filter with it"):
        ablations.main(["--data", str(tmp_path), "--view", "64", "--out", str(tmp_path)])


def test_the_table_gives_each_variants_seeds_and_spread():
    results = {"base": {0: {"mean": 10.0}, 1: {"mean": 12.0}},
               "fit": {0: {"mean": 9.0}, 1: {"mean": 10.0}}}
    markdown, summary = ablations.table(results)
    assert "| fit | 9.00 | 10.00 | 9.50 | 0.71 | 1.00 | -13.6% |" in markdown
    assert summary["base"]["sd"] == pytest.approx(2 ** 0.5)


def test_the_filter_score_is_the_whole_cloud_prediction_at_the_scored_points(tmp_path):
    """`score` with a filter: at the scored points, the filtered normals equal those of a
    whole-cloud prediction with the network everywhere (`cloud_normals`, the exact preset
    with the filter on), and the unfiltered ones the network's alone."""
    from jaxnormals.datasets.builtin import ensure_builtin
    from jaxnormals.inference import cloud_normals, export_model, random_model, run_network
    from jaxnormals.io import read_pcpnet_cloud
    from jaxnormals.metrics import rmse_deg
    from jaxnormals.options import options_from

    data = ensure_builtin(tmp_path / "data", num_points=1500, num_pidx=40, progress=False)
    (data / "val1.txt").write_text("capsule100k_noise_white_1.00e-02\n")
    config = cfg.override(cfg.load_preset(ROOT / "configs" / "tiny.py"),
                          ["model.scales=0.03,0.05", "model.neighbourhood=knn",
                           "model.neighbours=16,32"])
    model = random_model(config, seed=3)
    export_model(model, tmp_path / "run")
    plain, filtered, _ = ablations.score(tmp_path / "run", data, "val1.txt", points=30,
                                         filter_k=6, filter_angle=40.0)
    cloud = read_pcpnet_cloud(data, "capsule100k_noise_white_1.00e-02", require_normals=True)
    query = cloud.pidx[:30]
    alone = run_network(model, cloud.points, query).normals
    assert plain["capsule100k_noise_white_1.00e-02"] == pytest.approx(
        rmse_deg(alone, cloud.normals[query]), abs=1e-5)
    options = options_from(preset="exact", settings=[
        "inference.filter_neighbours=6", "inference.filter_angle=40"])
    whole = cloud_normals(model, cloud.points, options).normals[query]
    assert filtered["capsule100k_noise_white_1.00e-02"] == pytest.approx(
        rmse_deg(whole, cloud.normals[query]), abs=1e-4)
    assert filtered["capsule100k_noise_white_1.00e-02"] != pytest.approx(
        plain["capsule100k_noise_white_1.00e-02"], abs=1e-3)


def test_the_view_score_is_the_whole_cloud_prediction_with_the_view(tmp_path):
    """`score` with the view: at the scored points, the normals equal those of a whole-cloud
    prediction with the view and the filter on (the view's threshold the model's own)."""
    from jaxnormals.datasets.builtin import ensure_builtin
    from jaxnormals.inference import cloud_normals, export_model, random_model
    from jaxnormals.io import read_pcpnet_cloud
    from jaxnormals.metrics import rmse_deg
    from jaxnormals.options import options_from

    data = ensure_builtin(tmp_path / "data", num_points=1500, num_pidx=40, progress=False)
    name = "capsule100k_noise_white_1.00e-02"
    (data / "val1.txt").write_text(name + "\n")
    config = cfg.override(cfg.load_preset(ROOT / "configs" / "tiny.py"),
                          ["model.scales=0.03,0.05", "model.neighbourhood=knn",
                           "model.neighbours=16,32", "inference.denoise_min_weight=0"])
    model = random_model(config, seed=3)
    export_model(model, tmp_path / "run")
    plain, filtered, viewed = ablations.score(tmp_path / "run", data, "val1.txt", points=30,
                                              filter_k=6, filter_angle=40.0, view_k=12)
    cloud = read_pcpnet_cloud(data, name, require_normals=True)
    query = cloud.pidx[:30]
    options = options_from(preset="exact", settings=[
        "inference.filter_neighbours=6", "inference.filter_angle=40",
        "inference.denoise_neighbours=12"])
    whole = cloud_normals(model, cloud.points, options).normals[query]
    assert viewed[name] == pytest.approx(rmse_deg(whole, cloud.normals[query]), abs=1e-4)
    assert viewed[name] != pytest.approx(filtered[name], abs=1e-3)
    assert ablations.score(tmp_path / "run", data, "val1.txt", points=30, filter_k=6,
                           filter_angle=40.0)[2] is None
