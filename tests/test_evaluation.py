"""Tests of the evaluation pipeline and evaluate.py on a small generated PCPNet-layout set."""

from __future__ import annotations

import json
import os
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jaxnormals import evaluation, metrics
from jaxnormals.datasets import TEST_CATEGORIES, generate_builtin
from jaxnormals.datasets.pcpnet import VALIDATION_LIST
from jaxnormals.errors import ConfigError, InputError
from jaxnormals.evaluation import Method, MethodOutput
from jaxnormals.io import PCPNetShape, read_shape_list, write_pcpnet_cloud, write_shape_list

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import evaluate  # noqa: E402  (the top-level script)

CATS = [c for c, _ in TEST_CATEGORIES]


@pytest.fixture(scope="session")
def dataset(tmp_path_factory) -> Path:
    """The built-in benchmark, tiny: 3000 points and 200 evaluated points per cloud."""
    root = tmp_path_factory.mktemp("builtin")
    generate_builtin(root, seed=0, num_points=3000, num_pidx=200, progress=False)
    # A short test list: two shapes in every category (the category lists stay complete).
    names = []
    for _, lst in TEST_CATEGORIES:
        names += read_shape_list(root / lst)[:2]
    write_shape_list(root / "mini.txt", names)
    return root


@pytest.fixture
def data_copy(dataset, tmp_path) -> Path:
    """A private copy of the dataset that a test may modify."""
    return Path(shutil.copytree(dataset, tmp_path / "data"))


def _rotated_by(normals: np.ndarray, angles_deg: np.ndarray, seed: int) -> np.ndarray:
    """Each normal rotated by exactly its angle about a random axis perpendicular to it."""
    rng = np.random.default_rng(seed)
    axis = np.cross(normals, rng.normal(size=normals.shape))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    return Rotation.from_rotvec(axis * np.radians(angles_deg)[:, None]).apply(normals)


def _angle_method(angle_of, *, flip_signs: bool = False, calls: list | None = None) -> Method:
    """A fake method: the ground truth rotated by angle_of(cloud name) degrees at every point
    (optionally with random sign flips); records the clouds it was called on."""

    def predict(ec):
        if calls is not None:
            calls.append(ec.cloud.name)
        gt = ec.cloud.normals[ec.query_indices].astype(np.float64)
        pred = _rotated_by(gt, np.full(len(gt), angle_of(ec.cloud.name)), seed=1)
        if flip_signs:
            pred *= np.where(np.random.default_rng(2).random(len(pred)) < 0.5, -1, 1)[:, None]
        return MethodOutput(normals=3.0 * pred)  # not unit on purpose
    return Method(name="fake", predict=predict, fingerprint={"fake": 1})


def _angle_for(name: str) -> float:
    """A known, cloud-dependent angle in degrees."""
    return 2.0 + (sum(map(ord, name)) % 17)


def _category_clouds(data: Path, names) -> dict[str, list[str]]:
    wanted = set(names)
    return {c: [n for n in read_shape_list(data / lst) if n in wanted]
            for c, lst in TEST_CATEGORIES if (data / lst).exists()}


def test_rmse_equals_hand_computation(dataset, tmp_path):
    out = tmp_path / "out"
    res = evaluation.evaluate_methods(dataset, "mini.txt", [_angle_method(_angle_for)],
                                      out_dir=out, plots=False, progress=False)
    names = read_shape_list(dataset / "mini.txt")
    per = res.per_cloud["fake"]
    for n in names:  # every point is off by the same angle: the RMSE is that angle
        assert per[n]["rmse"] == pytest.approx(_angle_for(n), abs=1e-4)
        assert per[n]["num_points"] == 200
    cats = _category_clouds(dataset, names)
    want = {c: np.mean([_angle_for(n) for n in cats[c]]) for c in CATS}
    want["Average"] = np.mean([want[c] for c in CATS])
    assert list(res.table["fake"]) == [*CATS, "Average"]
    for c, v in want.items():
        assert res.table["fake"][c] == pytest.approx(v, abs=1e-4)
    # The written normals: unit, one row per .pidx point, the same angle from the truth.
    n0 = names[0]
    written = np.loadtxt(out / "per_cloud" / "fake" / f"{n0}.normals")
    gt = np.loadtxt(dataset / f"{n0}.normals")[np.loadtxt(dataset / f"{n0}.pidx", dtype=int)]
    assert written.shape == (200, 3)
    np.testing.assert_allclose(np.linalg.norm(written, axis=1), 1.0, atol=1e-5)
    cos = np.abs((written * gt).sum(1)) / np.linalg.norm(gt, axis=1)
    np.testing.assert_allclose(np.degrees(np.arccos(np.clip(cos, 0, 1))), _angle_for(n0),
                               atol=0.01)


def test_sign_flips_do_not_change_the_error(dataset, tmp_path):
    a = evaluation.evaluate_methods(dataset, "mini.txt", [_angle_method(_angle_for)],
                                    out_dir=tmp_path / "a", plots=False, progress=False)
    b = evaluation.evaluate_methods(dataset, "mini.txt",
                                    [_angle_method(_angle_for, flip_signs=True)],
                                    out_dir=tmp_path / "b", plots=False, progress=False)
    for c, v in a.table["fake"].items():
        assert b.table["fake"][c] == pytest.approx(v, abs=1e-9)


def test_categories_follow_the_list_files(data_copy, tmp_path):
    (data_copy / "testset_high_noise.txt").unlink()
    (data_copy / "testset_vardensity_striped.txt").unlink()
    res = evaluation.evaluate_methods(data_copy, "mini.txt", [_angle_method(_angle_for)],
                                      out_dir=tmp_path / "out", plots=False, progress=False)
    table = res.table["fake"]
    present = ["No noise", "Low", "Med", "Gradient"]
    assert list(table) == [*present, "Average"]
    assert table["Average"] == pytest.approx(np.mean([table[c] for c in present]))
    assert any("High" in n and "Stripes" in n for n in res.notes)
    doc = json.loads((tmp_path / "out" / "results.json").read_text())
    assert list(doc["methods"]["fake"]) == [*present, "Average"]


def test_a_list_outside_every_category_is_one_all_row(dataset, tmp_path):
    # The validation clouds are in no test category list: the table still scores them.
    res = evaluation.evaluate_methods(dataset, VALIDATION_LIST, [_angle_method(_angle_for)],
                                      out_dir=tmp_path / "out", plots=False, progress=False)
    names = read_shape_list(dataset / VALIDATION_LIST)
    assert res.categories == {"All": names}
    assert res.table["fake"]["All"] == pytest.approx(np.mean([_angle_for(n) for n in names]),
                                                     abs=1e-4)
    assert not any("no category" in n for n in res.notes)


def test_results_json_and_md_format(dataset, tmp_path):
    out = tmp_path / "out"
    res = evaluation.evaluate_methods(dataset, "mini.txt", [_angle_method(_angle_for)],
                                      out_dir=out, baseline_kinds=["pca", "jet"],
                                      k_sweep=(18, 64), plots=False, progress=False)
    doc = json.loads((out / "results.json").read_text())
    assert set(doc) == {"methods"}
    # One entry per method: the fake model and each baseline at its best k.
    assert list(doc["methods"]) == ["fake", f"PCA (k={res.best_k['PCA']})",
                                    f"Jet (k={res.best_k['Jet']})"]
    for row in doc["methods"].values():
        assert list(row) == [*CATS, "Average"]
        assert all(isinstance(v, float) and 0 <= v <= 90 for v in row.values())
    # The reported k is the sweep's minimum Average.
    sweep = res.baseline_sweep["PCA"]
    assert res.best_k["PCA"] == min(sweep, key=lambda k: sweep[k]["Average"])
    md = (out / "results.md").read_text()
    assert "| **Average** |" in md and "PCA k=18" in md and "PCA k=64" in md
    details = json.loads((out / "details.json").read_text())
    assert set(details["baseline_sweep"]["PCA"]) == {"18", "64"}


def test_best_k_baseline():
    tables = {18: {"Low": 5.0, "Average": 9.0}, 64: {"Low": 3.0, "Average": 7.0},
              112: {"Average": 7.0}}
    assert evaluation.best_k_baseline(tables) == 64  # tie with 112: the smaller k
    assert evaluation.best_k_baseline({18: {}, 64: {}}) is None


def test_pca_through_the_pipeline_on_a_plane_and_sphere(tmp_path):
    rng = np.random.default_rng(0)
    rot = Rotation.random(random_state=3)
    uv = rng.uniform(-1, 1, (2000, 2))
    plane = rot.apply(np.c_[uv, np.zeros(2000)])
    plane_n = np.repeat(rot.apply([[0.0, 0, 1]]), 2000, axis=0)
    sphere = rng.normal(size=(4000, 3))
    sphere /= np.linalg.norm(sphere, axis=1, keepdims=True)
    data = tmp_path / "data"
    write_pcpnet_cloud(data, PCPNetShape("plane", plane.astype(np.float32),
                                        plane_n.astype(np.float32), None, np.arange(0, 2000, 7)))
    write_pcpnet_cloud(data, PCPNetShape("sphere", sphere.astype(np.float32),
                                        (-sphere).astype(np.float32), None, None))
    write_shape_list(data / "testset_no_noise.txt", ["plane"])
    write_shape_list(data / "testset_low_noise.txt", ["sphere"])
    write_shape_list(data / "all.txt", ["plane", "sphere"])
    res = evaluation.evaluate_methods(data, "all.txt", [], out_dir=tmp_path / "out",
                                      baseline_kinds=["pca"], k_sweep=(18,), plots=False,
                                      progress=False)
    per = res.per_cloud["PCA (k=18)"]
    assert per["plane"]["rmse"] < 1e-2 and per["plane"]["num_points"] == len(range(0, 2000, 7))
    assert per["sphere"]["rmse"] < 2.0 and per["sphere"]["num_points"] == 4000  # no .pidx
    assert list(res.table["PCA (k=18)"]) == ["No noise", "Low", "Average"]


def test_resume_skips_done_clouds(dataset, tmp_path):
    out = tmp_path / "out"
    calls: list[str] = []
    method = _angle_method(_angle_for, calls=calls)
    first = evaluation.evaluate_methods(dataset, "mini.txt", [method], out_dir=out,
                                        plots=False, progress=False)
    n = len(read_shape_list(dataset / "mini.txt"))
    assert len(calls) == n
    # Interrupted run: one cloud's record is gone; only that cloud is recomputed.
    victim = read_shape_list(dataset / "mini.txt")[3]
    (out / "per_cloud" / "fake" / f"{victim}.json").unlink()
    again = evaluation.evaluate_methods(dataset, "mini.txt", [method], out_dir=out,
                                        plots=False, progress=False)
    assert calls[n:] == [victim]
    assert again.table == first.table
    evaluation.evaluate_methods(dataset, "mini.txt", [method], out_dir=out, plots=False,
                                progress=False, resume=False)
    assert len(calls) == 2 * n + 1
    # Other settings (all points) are not mixed with the saved .pidx results.
    evaluation.evaluate_methods(dataset, "mini.txt", [method], out_dir=out, plots=False,
                                progress=False, all_points=True)
    assert len(calls) == 3 * n + 1


def test_missing_shape_is_a_clear_error(data_copy, tmp_path, capsys):
    write_shape_list(data_copy / "bad.txt", ["sphere100k", "nope100k"])
    with pytest.raises(InputError, match=r"bad\.txt:2: shape 'nope100k' is listed"):
        evaluation.evaluate_methods(data_copy, "bad.txt", [], out_dir=tmp_path / "o",
                                    baseline_kinds=["pca"], progress=False)
    rc = evaluate.main(["--baselines-only", "--data", str(data_copy), "--testset", "bad.txt",
                        "--out", str(tmp_path / "o"), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("error: ") and "nope100k" in err
    assert "Traceback" not in err


def test_clouds_without_normals_are_predicted_not_scored(data_copy, tmp_path, capsys):
    names = read_shape_list(data_copy / "mini.txt")[:3]
    for n in names:
        (data_copy / f"{n}.normals").unlink()
    write_shape_list(data_copy / "nogt.txt", names)
    out = tmp_path / "out"
    rc = evaluate.main(["--baselines-only", "--baselines", "pca", "--k-sweep", "18,64",
                        "--data", str(data_copy), "--testset", "nogt.txt", "--out", str(out),
                        "--no-progress", "--no-plots"])
    cap = capsys.readouterr()
    assert rc == 0
    assert "no error can be computed" in cap.err and "no ground-truth normals" in cap.err
    assert "no error computed" in cap.out
    for n in names:  # normals predicted and written at the .pidx points
        got = np.loadtxt(out / "per_cloud" / f"pca_k{evaluation.FALLBACK_K}" / f"{n}.normals")
        assert got.shape == (200, 3)
    doc = json.loads((out / "results.json").read_text())
    assert doc == {"methods": {f"PCA (k={evaluation.FALLBACK_K})": {}}}


def test_checkpoint_errors_exit_2(tmp_path, capsys):
    assert evaluate.main(["--ckpt", str(tmp_path / "missing"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "missing" in err and "Traceback" not in err
    # An incomplete run folder: a config but no checkpoint.
    from jaxnormals.checkpoints import write_run_header
    from jaxnormals.config import Config
    from tests.conftest import tiny_model_config

    run = tmp_path / "run"
    write_run_header(run, Config(model=tiny_model_config()))
    assert evaluate.main(["--ckpt", str(run), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "Traceback" not in err


def test_end_to_end_baselines_only(dataset, tmp_path, capsys):
    out = tmp_path / "out"
    rc = evaluate.main(["--baselines-only", "--data", str(dataset), "--testset", "mini.txt",
                        "--k-sweep", "18,64", "--out", str(out), "--no-progress"])
    text = capsys.readouterr().out
    assert rc == 0
    assert "PCA (k=" in text and "Jet (k=" in text and "Average" in text
    assert all(c in text for c in CATS)
    doc = json.loads((out / "results.json").read_text())
    assert len(doc["methods"]) == 2
    index = (out / "index.md").read_text()
    pngs = sorted((out / "plots").rglob("*.png"))
    assert len(pngs) == 2 * len(CATS)  # one error picture per category and baseline
    assert all(os.path.getsize(p) < 150_000 for p in pngs)
    assert os.path.relpath(pngs[0], out) in index and "| **Average** |" in index


def test_random_model_end_to_end(data_copy, tmp_path):
    from jaxnormals.config import Config
    from jaxnormals.inference import random_model, run_network
    from jaxnormals.io import read_pcpnet_cloud
    from tests.conftest import tiny_model_config

    model = random_model(Config(model=tiny_model_config(scales=(0.03, 0.08), num_points=32)),
                         seed=0, name="tiny-ms")
    data = data_copy
    names = read_shape_list(data / "mini.txt")[::6]
    write_shape_list(data / "model_list.txt", names)
    out = tmp_path / "out"
    res = evaluation.evaluate_methods(data, "model_list.txt",
                                      [evaluation.model_method(model, batch_size=64)],
                                      out_dir=out, plots=True, progress=False)
    rec = res.per_cloud["tiny-ms"][names[0]]
    # Independent check of the wiring: the .pidx points, the GT normals, the same seed.
    cloud = read_pcpnet_cloud(data, names[0])
    pred = run_network(model, cloud.points, cloud.pidx, batch_size=64, seed=0,
                       normals=cloud.normals)
    cos = np.abs((pred.normals * cloud.normals[cloud.pidx]).sum(1))
    want = np.sqrt(np.mean(np.degrees(np.arccos(np.clip(cos, 0, 1))) ** 2))
    assert rec["rmse"] == pytest.approx(want, abs=1e-3)
    assert rec["plane_accuracy"] == pytest.approx(
        np.mean((pred.point_logits > 0) == (pred.plane_labels > 0.5)), abs=1e-6)
    assert rec["scale_counts"] == np.bincount(pred.selected_scale, minlength=2).tolist()
    assert set(res.plane_accuracy["tiny-ms"]) >= {"Average"}
    shares = res.scale_selection["tiny-ms"]
    assert shares["scales"] == [0.03, 0.08]
    for cat in res.categories:
        assert sum(shares[cat]) == pytest.approx(100.0)
    pics = {p.name for p in (out / "plots" / "tiny-ms").glob("*.png")}
    assert f"{names[0]}_error.png" in pics and f"{names[0]}_scales.png" in pics
    assert f"{names[0]}_planes.png" in pics
    assert "main-plane classification" in (out / "index.md").read_text()


def test_plots_are_small_and_subsampled(tmp_path):
    from jaxnormals import plots

    rng = np.random.default_rng(0)
    pts = rng.normal(size=(20_000, 3))
    p = plots.plot_error_cloud(pts, rng.uniform(0, 90, 20_000), tmp_path / "e.png", title="t")
    assert os.path.getsize(p) < 150_000
    p = plots.plot_scale_selection(pts[:500], rng.integers(0, 3, 500), tmp_path / "s.png",
                                   scales=(0.01, 0.03, 0.05), title="t")
    assert os.path.getsize(p) < 150_000
    with pytest.raises(InputError):
        plots.plot_scale_selection(pts[:5], np.array([0, 1, 2, 3, 0]), tmp_path / "x.png",
                                   scales=(0.01, 0.03), title="t")
    assert metrics.AVERAGE == "Average"


def test_radii_runs_the_same_networks_at_other_radii(data_copy, tmp_path, capsys):
    from jaxnormals.config import Config
    from jaxnormals.inference import at_radii, load_model, random_model, run_network
    from jaxnormals.io import read_pcpnet_cloud
    from jaxnormals.predict import export_model
    from tests.conftest import tiny_model_config

    model = random_model(Config(model=tiny_model_config(scales=(0.03, 0.08), num_points=32)),
                         seed=0, name="tiny-ms")
    export_model(model, tmp_path / "tiny-ms")
    names = read_shape_list(data_copy / "mini.txt")[:2]
    write_shape_list(data_copy / "two.txt", names)
    out = tmp_path / "out"
    rc = evaluate.main(["--ckpt", str(tmp_path / "tiny-ms"), "--radii", "0.02,0.05",
                        "--data", str(data_copy), "--testset", "two.txt", "--baselines", "none",
                        "--no-plots", "--out", str(out), "--no-progress"])
    assert rc == 0
    doc = json.loads((out / "details.json").read_text())
    assert list(doc["methods"]) == ["tiny-ms@0.02,0.05"]
    assert doc["scale_selection"]["tiny-ms@0.02,0.05"]["scales"] == [0.02, 0.05]
    # The errors are those of the loaded variables run at the new radii (not the trained ones).
    moved = at_radii(load_model(tmp_path / "tiny-ms"), (0.02, 0.05))
    assert moved.scales == (0.02, 0.05) and moved.variables is not None
    cloud = read_pcpnet_cloud(data_copy, names[0])
    got = {}
    for m in (moved, model):
        pred = run_network(m, cloud.points, cloud.pidx, batch_size=64, seed=0)
        got[m.scales] = metrics.rmse_deg(pred.normals, cloud.normals[cloud.pidx])
    per_cloud = json.loads((out / "per_cloud" / "tiny-ms_0.02_0.05" / f"{names[0]}.json")
                           .read_text())
    assert per_cloud["rmse"] == pytest.approx(got[(0.02, 0.05)], abs=1e-3)
    assert got[(0.02, 0.05)] != pytest.approx(got[(0.03, 0.08)], abs=1e-3)
    # One radius per subnetwork, and only with a checkpoint.
    assert evaluate.main(["--ckpt", str(tmp_path / "tiny-ms"), "--radii", "0.02",
                          "--data", str(data_copy), "--testset", "two.txt",
                          "--no-progress"]) == 2
    assert "has 2 scales" in capsys.readouterr().err
    assert evaluate.main(["--radii", "0.02", "--no-progress"]) == 2
    assert "--radii applies to checkpoints" in capsys.readouterr().err
    with pytest.raises(ConfigError, match=r"-1.0 is not in \(0, 1\)"):
        at_radii(model, (0.02, -1.0))


def _write_normals(folder: Path, name: str, rows: np.ndarray) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    np.savetxt(folder / f"{name}.normals", rows, fmt="%.9f")


def test_stored_normals_are_scored_like_any_method(dataset, tmp_path):
    # Three folders for the mini list, half the files one row per point, half per .pidx
    # point: the ground truth (error 0), the same with random signs (still 0: unoriented),
    # and the truth turned by a known per-cloud angle at every point (error = that angle).
    from jaxnormals.io import read_pcpnet_cloud

    names = read_shape_list(dataset / "mini.txt")
    rng = np.random.default_rng(5)
    for i, n in enumerate(names):
        c = read_pcpnet_cloud(dataset, n)
        gt = c.normals.astype(np.float64)
        signs = np.where(rng.random(len(gt)) < 0.5, -1.0, 1.0)[:, None]
        turned = _rotated_by(gt, np.full(len(gt), _angle_for(n)), seed=i)
        rows = slice(None) if i % 2 else c.pidx  # per point, or per .pidx point
        _write_normals(tmp_path / "exact", n, gt[rows])
        _write_normals(tmp_path / "flipped", n, (2.5 * signs * gt)[rows])
        _write_normals(tmp_path / "turned", n, turned[rows])
    methods = [evaluation.normals_folder_method(tmp_path / f, name=f)
               for f in ("exact", "flipped", "turned")]
    res = evaluation.evaluate_methods(dataset, "mini.txt", methods, out_dir=tmp_path / "out",
                                      baseline_kinds=["pca"], k_sweep=(18,), plots=False,
                                      progress=False)
    cats = _category_clouds(dataset, names)
    assert list(res.table) == ["exact", "flipped", "turned", "PCA (k=18)"]
    for f in ("exact", "flipped"):
        assert list(res.table[f]) == [*CATS, "Average"]
        assert max(res.table[f].values()) < 1e-3
    want = {c: np.mean([_angle_for(n) for n in cats[c]]) for c in CATS}
    for c in CATS:
        assert res.table["turned"][c] == pytest.approx(want[c], abs=1e-3)
    assert res.table["turned"]["Average"] == pytest.approx(np.mean(list(want.values())),
                                                           abs=1e-3)
    assert all(res.per_cloud["turned"][n]["num_points"] == 200 for n in names)


def test_normals_flag_adds_a_column_and_resume_follows_the_files(data_copy, tmp_path, capsys):
    from jaxnormals.io import read_pcpnet_cloud

    names = read_shape_list(data_copy / "mini.txt")[1:3]  # No noise, Low
    write_shape_list(data_copy / "two_stored.txt", names)
    for n in names:
        c = read_pcpnet_cloud(data_copy, n)
        _write_normals(tmp_path / "peer", n, _rotated_by(c.normals.astype(np.float64),
                                                          np.full(len(c.points), 7.0), seed=0))
    out = tmp_path / "out"
    argv = ["--normals", f"peer k=7={tmp_path / 'peer'}", "--baselines", "pca",
            "--k-sweep", "18", "--data", str(data_copy), "--testset", "two_stored.txt",
            "--out", str(out), "--no-progress", "--no-plots"]
    assert evaluate.main(argv) == 0
    assert "peer k=7" in capsys.readouterr().out
    doc = json.loads((out / "results.json").read_text())
    assert list(doc["methods"]) == ["peer k=7", "PCA (k=18)"]
    assert list(doc["methods"]["peer k=7"]) == ["No noise", "Low", "Average"]
    assert doc["methods"]["peer k=7"]["Low"] == pytest.approx(7.0, abs=1e-3)
    assert doc["methods"]["peer k=7"]["Average"] == pytest.approx(7.0, abs=1e-3)
    # New files in the folder: the saved records are not reused.
    for n in names:
        c = read_pcpnet_cloud(data_copy, n)
        _write_normals(tmp_path / "peer", n, c.normals[c.pidx])
    assert evaluate.main(argv) == 0
    doc = json.loads((out / "results.json").read_text())
    assert doc["methods"]["peer k=7"]["Average"] == pytest.approx(0.0, abs=1e-3)


def test_stored_normals_errors_name_the_file(data_copy, tmp_path, capsys):
    from jaxnormals.io import read_pcpnet_cloud

    names = read_shape_list(data_copy / "mini.txt")[:2]
    write_shape_list(data_copy / "two.txt", names)
    peer = tmp_path / "peer"
    clouds = {n: read_pcpnet_cloud(data_copy, n) for n in names}
    for n in names:
        _write_normals(peer, n, clouds[n].normals)

    def fails(*extra: str) -> str:
        rc = evaluate.main(["--normals", f"peer={peer}", "--baselines", "none", "--data",
                            str(data_copy), "--testset", "two.txt", "--out",
                            str(tmp_path / "out"), "--no-progress", "--no-plots",
                            "--recompute", *extra])
        err = capsys.readouterr().err
        assert rc == 2 and err.startswith("error: ") and "Traceback" not in err
        return err

    # A missing file: named, before any work.
    (peer / f"{names[1]}.normals").unlink()
    err = fails()
    assert f"{peer / names[1]}.normals" in err and repr(names[1]) in err
    assert not (tmp_path / "out").exists()
    # A row count that is neither N nor the .pidx count: the file, both counts expected, found.
    _write_normals(peer, names[1], clouds[names[1]].normals[:-1])
    err = fails()
    assert f"{names[1]}.normals" in err and "expected 3000" in err and "or 200" in err
    assert "found 2999" in err
    # A NaN row (evaluated or not): the file and its line.
    bad = clouds[names[1]].normals.copy()
    bad[41] = np.nan
    _write_normals(peer, names[1], bad)
    err = fails()
    assert f"{names[1]}.normals:42: NaN or infinite normal" in err
    # One row per .pidx point cannot be scored at every point.
    _write_normals(peer, names[1], clouds[names[1]].normals[clouds[names[1]].pidx])
    err = fails("--all-points")
    assert "one per .pidx point" in err and "all its 3000 points" in err
    # Malformed flags.
    assert evaluate.main(["--normals", str(peer), "--no-progress"]) == 2
    assert "--normals expects NAME=DIR" in capsys.readouterr().err
    assert evaluate.main(["--normals", f"x={tmp_path / 'nowhere'}", "--no-progress"]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert evaluate.main(["--normals", f"x={peer}", "--baselines-only", "--no-progress"]) == 2
    assert "cannot be combined" in capsys.readouterr().err
