"""Training end to end on tiny generated data: runs, checkpoints, resume, devices, and runs
that are stopped or fail (Ctrl-C, SIGTERM, a crash, SIGKILL, a NaN batch, a busy folder).

Resumed runs are compared with uninterrupted ones bit for bit: in one process (and in
processes that load the same compiled program from the persistent cache) the resumed run
executes the same program on the same restored bits and the same batches, so nothing may
differ. The default suite stops runs in this process (monkeypatched batches, signals sent
to itself); the real ``python train.py`` processes -- SIGTERM from outside, a second
process on the folder, the SIGKILL campaign, which kills at random moments, half of them
while orbax writes a checkpoint -- run with ``-m slow`` (``-s`` shows the campaign counts).
"""

from __future__ import annotations

import dataclasses
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import train as train_cli
from jaxnormals import checkpoints, nets, training
from jaxnormals import config as config_lib
from jaxnormals.datasets import pcpnet
from jaxnormals.errors import ConfigError, InputError
from jaxnormals.inference import Model, export_model, load_model
from jaxnormals.sampling import PatchBatch, TrainBatches

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "configs" / "tiny.py"
TMP_MARK = "orbax-checkpoint-tmp"


def tiny_config(data_dir, **overrides) -> config_lib.Config:
    config = config_lib.load_preset(TINY)
    items = [f"data.data_dir={data_dir}"] + [f"{k}={v}" for k, v in overrides.items()]
    return config_lib.override(config, items)


def _losses(run_dir):
    lines = [json.loads(x) for x in (Path(run_dir) / "metrics.jsonl").read_text().splitlines()]
    return [(r["step"], r["loss"]) for r in lines if "loss" in r]


def _saved_steps(run_dir) -> list[int]:
    return checkpoints.complete_steps(Path(run_dir) / "checkpoints" / "last")


def _last_variables(run_dir):
    return load_model(run_dir, which="last").variables


# 12 steps of the tiny preset without validation: the run the stopped-and-resumed runs
# below must end with.
SHORT = {"train.max_steps": 12, "data.val_list": ""}


@pytest.fixture(scope="module")
def short_run(builtin_data, tmp_path_factory):
    """An uninterrupted SHORT run on the built-in data (a run folder)."""
    run = tmp_path_factory.mktemp("short") / "run"
    training.train_and_evaluate(tiny_config(builtin_data, **SHORT), run, progress=False)
    assert _saved_steps(run) == [12]  # no time-based checkpoints by default: the final one
    return run


# --- runs ----------------------------------------------------------------------------------


def test_single_scale_run_end_to_end(builtin_data, tmp_path):
    summary = training.train_and_evaluate(tiny_config(builtin_data), tmp_path / "run",
                                          progress=False)
    assert summary["steps"] == 2 * (32 * 32 // 16)  # 2 epochs of 32 clouds x 32 patches
    assert np.isfinite(summary["val_rmse"]) and 0 < summary["val_rmse"] < 90
    assert (tmp_path / "run" / "config.json").is_file()
    # Restore gives bit-identical parameters.
    restored = load_model(tmp_path / "run", which="last")
    final = jax.device_get(summary["final_state"].variables)
    chex.assert_trees_all_equal(restored.variables, final)
    saved = config_lib.load_json(tmp_path / "run" / "config.json")
    # data.batch_shards=0 (auto) is saved resolved: the process count, 1 here.
    assert saved == training.validate(tiny_config(builtin_data, **{"data.batch_shards": 1}))


@pytest.fixture(scope="module")
def single_scale_runs(builtin_data, tmp_path_factory) -> dict[float, Path]:
    """8-step runs at scales 0.03 and 0.05: the sources of multi-scale runs."""
    root = tmp_path_factory.mktemp("single")
    runs = {}
    for scale in (0.03, 0.05):
        cfg = tiny_config(builtin_data, **{"model.scales": scale, "train.max_steps": 8})
        training.train_and_evaluate(cfg, root / f"s{scale}", progress=False)
        runs[scale] = root / f"s{scale}"
    return runs


def test_multiscale_from_single_scale_runs(builtin_data, single_scale_runs, tmp_path):
    runs = [str(single_scale_runs[s]) for s in (0.03, 0.05)]
    multi = tiny_config(builtin_data, **{"model.scales": "0.03,0.05", "train.max_steps": 8,
                                         "train.init_from": ",".join(runs)})
    fresh = training.create_train_state(multi, jax.random.key(0))
    stacked = training._init_from_runs(multi, multi.train.init_from, fresh.variables)
    for s, run in enumerate(runs):
        single = load_model(run).variables
        chex.assert_trees_all_equal(
            jax.tree.map(lambda x, s=s: x[s:s + 1], stacked["params"]["scales"]),
            single["params"]["scales"])
    summary = training.train_and_evaluate(multi, tmp_path / "multi", progress=False)
    assert summary["steps"] == 8 and np.isfinite(summary["val_rmse"])
    model = load_model(tmp_path / "multi")
    assert model.config.model.scales == (0.03, 0.05)
    assert "gate" in model.variables["params"]
    # One run at all the scales fine-tunes it: every variable, the gate included, restored.
    tune = tiny_config(builtin_data, **{"model.scales": "0.03,0.05",
                                        "train.init_from": str(tmp_path / "multi")})
    tuned = training._init_from_runs(tune, tune.train.init_from, fresh.variables)
    chex.assert_trees_all_equal(tuned, model.variables)
    # How the function is computed (fused pooling, bfloat16 matmuls) does not block it ...
    textbook = tiny_config(builtin_data, **{"model.scales": "0.03,0.05",
                                            "model.dtype": "bfloat16",
                                            "model.fused_pooling": "false",
                                            "train.init_from": str(tmp_path / "multi")})
    chex.assert_trees_all_equal(
        training._init_from_runs(textbook, textbook.train.init_from, fresh.variables),
        model.variables)
    # ... nor do other radii with as many scales (subnetwork s starts at the new r_s) ...
    radii = tiny_config(builtin_data, **{"model.scales": "0.025,0.04",
                                         "train.init_from": str(tmp_path / "multi")})
    chex.assert_trees_all_equal(
        training._init_from_runs(radii, radii.train.init_from, fresh.variables),
        model.variables)
    # ... and more scales grow it (nets.add_scales: new subnetworks copy the last one) ...
    three = tiny_config(builtin_data, **{"model.scales": "0.02,0.03,0.05",
                                         "train.init_from": str(tmp_path / "multi")})
    fresh3 = training.create_train_state(three, jax.random.key(0))
    chex.assert_trees_all_equal(
        training._init_from_runs(three, three.train.init_from, fresh3.variables),
        nets.add_scales(model.variables, 3))
    summary = training.train_and_evaluate(
        dataclasses.replace(three, train=dataclasses.replace(three.train, max_steps=2)),
        tmp_path / "three", progress=False)
    assert summary["steps"] == 2 and np.isfinite(summary["val_rmse"])
    # ... but fewer scales, or a different parameter tree, does not.
    two = tiny_config(builtin_data, **{"model.scales": "0.03,0.05",
                                       "train.init_from": str(tmp_path / "three")})
    with pytest.raises(ConfigError, match="only when it has 2 scales"):
        training._init_from_runs(two, two.train.init_from, fresh.variables)
    wider = tiny_config(builtin_data, **{"model.scales": "0.03,0.05", "model.head_widths": "8",
                                         "train.init_from": str(tmp_path / "multi")})
    with pytest.raises(ConfigError, match="equal this config's"):
        training._init_from_runs(wider, wider.train.init_from, fresh.variables)


def test_init_from_switches_the_normal_head(builtin_data, single_scale_runs, tmp_path):
    """A weighted-fit model starts from regression runs: every variable both trees hold is
    restored (the head's MLP too, under a residual), the residual starts at zero."""
    runs = [str(single_scale_runs[s]) for s in (0.03, 0.05)]
    singles = [load_model(run).variables["params"]["scales"] for run in runs]
    for residual in (False, True):
        fit = tiny_config(builtin_data, **{"model.scales": "0.03,0.05",
                                           "model.normal_head": "weighted_fit",
                                           "model.fit_residual": str(residual),
                                           "train.init_from": ",".join(runs)})
        fresh = training.create_train_state(fit, jax.random.key(0)).variables
        started = training._init_from_runs(fit, fit.train.init_from, fresh)
        chex.assert_trees_all_equal_shapes(started, fresh)
        subnet = started["params"]["scales"]
        assert "normal_out" not in subnet and ("head" in subnet) == residual
        for s, single in enumerate(singles):
            for part in ("stn", "point_mlp_1", "point_mlp_2", "classifier") + (
                    ("head",) if residual else ()):
                chex.assert_trees_all_equal(
                    jax.tree.map(lambda x, s=s: x[s:s + 1], subnet[part]), single[part])
        if residual:
            np.testing.assert_array_equal(subnet["residual_out"]["kernel"], 0.0)
        chex.assert_trees_all_equal(started["params"]["gate"], fresh["params"]["gate"])
    # One run at both scales (an export of the stacked regression runs): the gate too.
    multi = tiny_config(builtin_data, **{"model.scales": "0.03,0.05",
                                         "train.init_from": ",".join(runs)})
    stacked = training._init_from_runs(
        multi, multi.train.init_from,
        training.create_train_state(multi, jax.random.key(1)).variables)
    exported = export_model(Model(multi, stacked, "regress"), tmp_path / "regress")
    fit = tiny_config(builtin_data, **{"model.scales": "0.03,0.05",
                                       "model.normal_head": "weighted_fit",
                                       "train.init_from": str(exported)})
    fresh = training.create_train_state(fit, jax.random.key(0)).variables
    started = training._init_from_runs(fit, fit.train.init_from, fresh)
    chex.assert_trees_all_equal(started["params"]["gate"], stacked["params"]["gate"])
    chex.assert_trees_all_equal(started["batch_stats"]["scales"]["classifier"],
                                stacked["batch_stats"]["scales"]["classifier"])
    assert "head" not in started["params"]["scales"]
    # The head may differ, the widths may not.
    wider = tiny_config(builtin_data, **{"model.scales": "0.03,0.05",
                                         "model.normal_head": "weighted_fit",
                                         "model.classifier_widths": "8",
                                         "train.init_from": ",".join(runs)})
    fresh = training.create_train_state(wider, jax.random.key(0)).variables
    with pytest.raises(ConfigError, match="widths/options differ"):
        training._init_from_runs(wider, wider.train.init_from, fresh)


def test_init_from_with_wrong_scale_fails_before_training(builtin_data, single_scale_runs,
                                                          tmp_path):
    s05 = single_scale_runs[0.05]
    bad = tiny_config(builtin_data, **{"model.scales": "0.02,0.05",
                                       "train.init_from": f"{s05},{s05}"})
    with pytest.raises(ConfigError, match="scale 0.02"):
        training.train_and_evaluate(bad, tmp_path / "multi", progress=False)
    assert not (tmp_path / "multi" / "checkpoints").exists()


def test_resume_continues_exactly(builtin_data, short_run, tmp_path):
    """A run stopped mid-epoch (max_steps 5 of an epoch of 64) and resumed to SHORT's end
    has SHORT's parameters and, after the resumed step, its losses, bit for bit."""
    full = tiny_config(builtin_data, **SHORT)
    part = dataclasses.replace(full, train=dataclasses.replace(full.train, max_steps=5))
    training.train_and_evaluate(part, tmp_path / "part", progress=False)
    with pytest.raises(ConfigError, match="--resume"):
        training.train_and_evaluate(full, tmp_path / "part", progress=False)
    training.train_and_evaluate(full, tmp_path / "part", resume=True, progress=False)
    chex.assert_trees_all_equal(_last_variables(tmp_path / "part"), _last_variables(short_run))
    curve = _losses(tmp_path / "part")
    steps = [s for s, _ in curve]
    assert steps == sorted(steps) and steps[-1] == 12
    # A record is the mean over the steps since the one before: compare those whose steps
    # were all taken after the resume.
    every = full.train.log_every_steps
    reference = dict(_losses(short_run))
    resumed = [(s, loss) for s, loss in curve if s - every >= 5]
    assert resumed and all(reference[s] == loss for s, loss in resumed)


def test_same_seed_same_losses(builtin_data, short_run, tmp_path):
    training.train_and_evaluate(tiny_config(builtin_data, **SHORT), tmp_path / "b",
                                progress=False)
    assert _losses(tmp_path / "b") == _losses(short_run)


# --- the step ------------------------------------------------------------------------------


def _fixed_batch(cfg, batch=16, seed=0):
    rng = np.random.default_rng(seed)
    m = cfg.model
    return PatchBatch(
        patches=jnp.asarray(rng.uniform(-0.5, 0.5, (batch, m.num_scales, m.num_points, 3)),
                            jnp.float32),
        normals=jnp.asarray(np.tile([[0.0, 0.6, 0.8]], (batch, 1)), jnp.float32),
        plane_labels=jnp.asarray(rng.random((batch, m.num_scales, m.num_points)) < 0.5,
                                 jnp.float32))


def test_step_compiles_once(builtin_data):
    cfg = tiny_config(builtin_data)
    state = training.create_train_state(cfg, jax.random.key(0))
    step = training.make_train_step(cfg)
    traced = jax.jit(chex.assert_max_traces(training.train_step_fn(cfg), n=1), donate_argnums=0)
    for seed in range(4):
        state, _ = step(state, _fixed_batch(cfg, seed=seed))
    assert step._cache_size() == 1
    state2 = training.create_train_state(cfg, jax.random.key(0))
    for seed in range(4):
        state2, _ = traced(state2, _fixed_batch(cfg, seed=seed))


def test_nonfinite_batch_is_skipped(builtin_data):
    cfg = tiny_config(builtin_data)
    state = training.create_train_state(cfg, jax.random.key(0))
    before = jax.device_get(state)
    batch = _fixed_batch(cfg)
    batch = batch.replace(patches=batch.patches.at[3, 0, 5, 1].set(jnp.nan))
    state, metrics = training.make_train_step(cfg)(state, batch)
    assert float(metrics["nonfinite"]) == 1.0
    chex.assert_trees_all_equal(jax.device_get(state.params), before.params)
    assert int(state.step) == int(before.step) + 1


def test_two_devices_match_one():
    """The data-parallel step (each batch split over 2 fake CPU devices) trains as one
    device does: 3 steps, the same losses to float32 rounding.

    Split over devices, the sums over the batch -- the BatchNorm statistics over 16 x 64
    rows, the loss and gradient means over 16 patches -- are associated differently. A
    float32 sum of n terms reassociated moves by about sqrt(n) u of its magnitude (u = 2^-24,
    rounding errors of both signs; n <= 1024: 2e-6). Mean pooling and SGD keep that a
    rounding: the steps' losses move continuously with the parameters, and an update
    differs by the learning rate times a gradient rounding. (Max pooling may hand a patch's
    winner to another point on a rounding-level difference, and Adam turns a gradient that
    is zero up to rounding into a full +-lr step; both grow differences past any rounding
    bound.) rtol 1e-5 allows 5x the estimate; a step that dropped a device's rows or their
    gradients moves the second loss by far more."""
    script = """
import jax, numpy as np, json
from jaxnormals import config as config_lib, training
from tests.test_training import _fixed_batch
cfg = config_lib.override(config_lib.load_preset('configs/tiny.py'),
                          ['model.pooling=mean', 'train.optimizer=sgd',
                           'train.learning_rate=0.05'])
out = {}
for n in (1, 2):
    mesh = training.data_mesh(jax.devices()[:n])
    state = jax.device_put(training.create_train_state(cfg, jax.random.key(0)),
                           jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec()))
    step = training.make_train_step(cfg, mesh=mesh)
    losses = []
    for seed in range(3):
        batch = jax.device_put(_fixed_batch(cfg, seed=seed), training.batch_sharding(mesh))
        state, m = step(state, batch)
        losses.append(float(m['loss']))
    out[n] = losses
print(json.dumps({'devices': len(jax.devices()), 'losses': out}))
"""
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2",
               JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", script], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["devices"] == 2
    print(f"\n[training] 1 device {result['losses']['1']}, 2 devices {result['losses']['2']}")
    np.testing.assert_allclose(result["losses"]["1"], result["losses"]["2"], rtol=1e-5)


# --- configs and data refused before compiling ---------------------------------------------


@pytest.mark.parametrize("argv, message", [
    (["--set", "train.nonsense=1"], "unknown config field"),
    (["--scales", "0.05,-0.1"], "not in (0, 1)"),
    (["--data", "/nonexistent/folder"], "does not exist"),
    (["--set", "model.pooling=median"], "model.pooling"),
    (["--init-from", "a,b", "--scales", "0.05"], "init_from names 2 runs"),
])
def test_bad_arguments_fail_before_compiling(argv, message, capsys, tmp_path):
    code = train_cli.main(["--config", str(TINY), "--workdir", str(tmp_path / "run"),
                           "--no-progress", *argv])
    assert code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "run" / "checkpoints").exists()


def test_empty_list_file_is_a_clear_error(builtin_data, tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    for f in builtin_data.iterdir():
        os.symlink(f, data / f.name)
    os.unlink(data / "trainingset_whitenoise.txt")
    (data / "trainingset_whitenoise.txt").write_text("\n")
    with pytest.raises(InputError, match="trainingset_whitenoise.txt"):
        training.train_and_evaluate(tiny_config(data), tmp_path / "run", progress=False)


def test_checkpoint_interval_is_validated(builtin_data):
    with pytest.raises(ConfigError, match="checkpoint_every_minutes must be >= 0"):
        training.validate(tiny_config(builtin_data, **{"train.checkpoint_every_minutes": -1}))
    with pytest.raises(ConfigError, match="scale_loss_weight must be >= 0"):
        training.validate(tiny_config(builtin_data, **{"train.scale_loss_weight": -0.5}))


def test_projected_copies_lie_on_their_neighbours_pca_planes(small_data):
    cfg = tiny_config(small_data, **{"data.projected_match": "_noise_",
                                     "data.projected_neighbours": 16})
    clouds = pcpnet.load_split(small_data, "train.txt")
    copies = training.loop.projected_copies(cfg, clouds)
    noisy = [c for c in clouds if "_noise_" in c.name]
    assert 0 < len(noisy) < len(clouds)
    assert [c.name for c in copies] == [f"{c.name}@projected" for c in noisy]
    for source, copy in zip(noisy, copies, strict=True):
        np.testing.assert_array_equal(copy.normals, source.normals)
        assert copy.points.shape == source.points.shape and copy.points.dtype == np.float32
        points = source.points.astype(np.float64)
        for i in range(0, len(points), 97):  # brute force: the plane of the 16 nearest
            near = points[np.argsort(np.sum((points - points[i]) ** 2, axis=1))[:16]]
            centroid = near.mean(axis=0)
            normal = np.linalg.svd(near - centroid)[2][-1]
            expected = points[i] - np.dot(points[i] - centroid, normal) * normal
            np.testing.assert_allclose(copy.points[i], expected, atol=1e-5)
        assert np.median(np.linalg.norm(copy.points - points, axis=1)) > 1e-4  # noise removed
    off = tiny_config(small_data)
    assert training.loop.projected_copies(off, clouds) == []


def test_a_run_trains_on_the_projected_copies_too(small_data, tmp_path):
    cfg = tiny_config(small_data, **{"data.train_list": "train.txt", "data.val_list": "",
                                     "train.epochs": 1, "data.projected_match": "_noise_"})
    names = (small_data / "train.txt").read_text().split()
    noisy = sum("_noise_" in n for n in names)
    summary = training.train_and_evaluate(cfg, tmp_path / "run", progress=False)
    assert summary["steps"] == (len(names) + noisy) * 32 // 16  # one epoch, 32 patches each


def test_projected_copies_are_validated(builtin_data):
    with pytest.raises(ConfigError, match="projected_match"):
        training.validate(tiny_config(builtin_data, **{"data.projected_match": "(noise"}))
    with pytest.raises(ConfigError, match="projected_neighbours must be >= 3"):
        training.validate(tiny_config(builtin_data, **{"data.projected_match": "_noise_",
                                                       "data.projected_neighbours": 2}))


# --- runs stopped in this process: Ctrl-C, SIGTERM, a crash ---------------------------------


def test_ctrl_c_saves_a_checkpoint(builtin_data, short_run, tmp_path, monkeypatch):
    cfg = tiny_config(builtin_data, **SHORT)
    real = training.device_batch
    count = {"n": 0}

    def interrupt(batch):
        count["n"] += 1
        if count["n"] == 10:
            raise KeyboardInterrupt
        return real(batch)

    monkeypatch.setattr(training.loop, "device_batch", interrupt)
    with pytest.raises(KeyboardInterrupt):
        training.train_and_evaluate(cfg, tmp_path / "run", progress=False)
    monkeypatch.setattr(training.loop, "device_batch", real)
    saved = _saved_steps(tmp_path / "run")
    assert saved and 1 <= saved[-1] <= 10
    summary = training.train_and_evaluate(cfg, tmp_path / "run", resume=True, progress=False)
    assert summary["steps"] == 12
    chex.assert_trees_all_equal(_last_variables(tmp_path / "run"), _last_variables(short_run))


def _train_argv(data: Path, workdir: Path, sets: dict[str, object], *, resume: bool):
    """``train.py`` arguments for the tiny preset on `data` with `sets` (--set items)."""
    argv = ["--config", str(TINY), "--data", str(data), "--workdir", str(workdir),
            "--no-progress"]
    for key, value in sets.items():
        argv += ["--set", f"{key}={value}"]
    return argv + (["--resume"] if resume else [])


def test_sigterm_stops_at_a_step_boundary_with_a_checkpoint(builtin_data, short_run, tmp_path,
                                                             monkeypatch, capsys):
    """SIGTERM (sent here to this very process, from the data thread) takes Ctrl-C's path:
    the loop saves at the step reached and restores the handler; train.py exits 143 with a
    message naming the step, the checkpoint and --resume; --resume ends where the
    uninterrupted run does."""
    real, count = training.device_batch, {"n": 0}

    def terminate(batch):
        count["n"] += 1
        if count["n"] == 5:
            os.kill(os.getpid(), signal.SIGTERM)
        return real(batch)

    monkeypatch.setattr(training.loop, "device_batch", terminate)
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(training.Interrupted, match="stopped by SIGTERM at step") as info:
        training.train_and_evaluate(tiny_config(builtin_data, **SHORT), tmp_path / "run",
                                    progress=False)
    assert signal.getsignal(signal.SIGTERM) is before
    step = info.value.step
    assert info.value.signum == signal.SIGTERM and 1 <= step < 12  # mid-epoch (64 steps)
    assert _saved_steps(tmp_path / "run") == [step]
    # The same through train.py's main: exit 143 and the message.
    count["n"] = 0
    workdir = tmp_path / "cli"
    capsys.readouterr()
    assert train_cli.main(_train_argv(builtin_data, workdir, SHORT, resume=False)) == 143
    steps = _saved_steps(workdir)
    assert len(steps) == 1 and 1 <= steps[0] < 12
    assert (f"stopped by SIGTERM at step {steps[0]}: checkpoint saved in "
            f"{workdir / 'checkpoints' / 'last'}; continue with --resume"
            in capsys.readouterr().err)
    mgr = checkpoints.manager(workdir / "checkpoints" / "last", max_to_keep=2)
    assert checkpoints.restore(mgr, {})[1]["next_batch"] == steps[0]
    monkeypatch.setattr(training.loop, "device_batch", real)
    summary = training.train_and_evaluate(tiny_config(builtin_data, **SHORT), tmp_path / "run",
                                          resume=True, progress=False)
    assert summary["steps"] == 12
    assert train_cli.main(_train_argv(builtin_data, workdir, SHORT, resume=True)) == 0
    assert json.loads(capsys.readouterr().out.splitlines()[-1])["steps"] == 12
    for run in (tmp_path / "run", workdir):
        chex.assert_trees_all_equal(_last_variables(run), _last_variables(short_run))


def test_time_based_checkpoints_save_mid_epoch_and_resume_exactly(builtin_data, short_run,
                                                                   tmp_path, monkeypatch):
    """With train.checkpoint_every_minutes the "last" checkpoint follows the run mid-epoch:
    after a crash (no save on the way out) the run resumes from the step before it and
    ends with the uninterrupted run's parameters."""
    every = tiny_config(builtin_data, **SHORT, **{"train.checkpoint_every_minutes": 1e-9})
    real, count = training.device_batch, {"n": 0}

    def crash(batch):
        count["n"] += 1
        if count["n"] == 8:
            raise RuntimeError("the machine went away")
        return real(batch)

    monkeypatch.setattr(training.loop, "device_batch", crash)
    with pytest.raises(RuntimeError, match="went away"):
        training.train_and_evaluate(every, tmp_path / "run", progress=False)
    assert _saved_steps(tmp_path / "run") == [6, 7]  # one per step; the newest two kept
    mgr = checkpoints.manager(tmp_path / "run/checkpoints/last", max_to_keep=2)
    assert checkpoints.restore(mgr, {})[1] == {"epoch": 0, "next_batch": 7, "step": 7,
                                               "best_val_rmse": None, "val_history": []}
    monkeypatch.setattr(training.loop, "device_batch", real)
    training.train_and_evaluate(every, tmp_path / "run", resume=True, progress=False)
    chex.assert_trees_all_equal(_last_variables(tmp_path / "run"), _last_variables(short_run))


def test_checkpoint_interval_follows_the_clock():
    assert not training.checkpoint_due(100.0, 0.0, 0)  # 0 = off
    assert not training.checkpoint_due(100.0 + 299.9, 100.0, 5)
    assert training.checkpoint_due(100.0 + 300.0, 100.0, 5)
    assert training.checkpoint_due(1.0, 0.0, 1 / 60)


def test_a_run_folder_in_use_is_refused(builtin_data, tmp_path, capsys):
    sets = {"train.max_steps": 2, "data.val_list": ""}
    cfg = tiny_config(builtin_data, **sets)
    with checkpoints.run_lock(tmp_path / "run"):
        with pytest.raises(checkpoints.RunFolderBusy,
                           match=rf"run folder {tmp_path / 'run'} is in use by process "
                                 rf"{os.getpid()} on "):
            training.train_and_evaluate(cfg, tmp_path / "run", progress=False)
        capsys.readouterr()
        assert train_cli.main(_train_argv(builtin_data, tmp_path / "run", sets,
                                          resume=False)) == 2
        assert (f"error: run folder {tmp_path / 'run'} is in use by process {os.getpid()} on "
                in capsys.readouterr().err)
        # The processes of one multi-process run hold locks of their own.
        with checkpoints.run_lock(tmp_path / "run", process_index=1):
            pass
    assert training.train_and_evaluate(cfg, tmp_path / "run", progress=False)["steps"] == 2
    with checkpoints.run_lock(tmp_path / "run"):  # released when the run ended
        pass


# --- a run folder whose only checkpoint was cut short --------------------------------------

# The small dataset's runs: 4 shapes x 32 patches / batch 16 = 8 steps per epoch, 4 epochs,
# a loss record every 2 steps and a checkpoint per epoch.
TRAIN_SETS = {"data.train_list": "train.txt", "data.val_list": "val.txt", "train.epochs": 4,
              "train.log_every_steps": 2}
STEPS_PER_EPOCH, EPOCHS, LOG_EVERY = 8, 4, 2


def small_config(data: Path, **sets) -> config_lib.Config:
    return tiny_config(data, **{**TRAIN_SETS, **sets})


class _Reached(Exception):
    pass


def test_resume_after_a_kill_during_the_first_save_starts_afresh(small_data, tmp_path,
                                                                   monkeypatch):
    config = small_config(small_data)
    workdir = tmp_path / "run"
    checkpoints.write_run_header(workdir, config)
    (workdir / "checkpoints" / "last" / f"8.{TMP_MARK}").mkdir(parents=True)

    def reached(*args, **kwargs):
        raise _Reached  # the resume decision was taken: stop before compiling

    monkeypatch.setattr(training.loop, "make_train_step", reached)
    with pytest.raises(_Reached):
        training.train_and_evaluate(config, workdir, resume=True, progress=False)


# --- a corrupted batch end to end ----------------------------------------------------------


def metric_records(workdir: Path) -> tuple[list[dict], int]:
    """The parseable records of metrics.jsonl and the number of torn (unparseable) lines."""
    path = workdir / "metrics.jsonl"
    if not path.is_file():
        return [], 0
    records, torn = [], 0
    for line in path.read_text().splitlines():
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            torn += 1
    return records, torn


def test_a_nan_batch_stops_the_run_cleanly_with_the_checkpoint_intact(small_data, tmp_path,
                                                                    monkeypatch):
    poisoned = {"epoch": 1, "batch": 2}  # step 8 + 3 = 11, logged at step 12

    class PoisonedBatches(TrainBatches):
        def batch(self, b):
            out = super().batch(b)
            if self.epoch == poisoned["epoch"] and b == poisoned["batch"]:
                patches = out.patches.copy()
                patches[3, 0, 5, 1] = np.nan
                out = out.replace(patches=patches)
            return out

    monkeypatch.setattr(training.loop, "TrainBatches", PoisonedBatches)
    workdir = tmp_path / "run"
    with pytest.raises(training.TrainingDiverged, match="step 12") as info:
        training.train_and_evaluate(small_config(small_data), workdir, progress=False)
    assert "intact" in str(info.value)
    assert _saved_steps(workdir) == [STEPS_PER_EPOCH]
    model = load_model(workdir, which="last")
    assert all(np.isfinite(x).all() for x in jax.tree.leaves(model.variables))
    records = [r for r in metric_records(workdir)[0] if "loss" in r]
    assert records[-1]["step"] == 12 and records[-1]["nonfinite"] == 1.0
    assert all(r["nonfinite"] == 0.0 for r in records[:-1])


# --- real train.py processes (slow) --------------------------------------------------------


@pytest.fixture(scope="module")
def subprocess_env():
    """Environment of the child processes: CPU, this checkout, and the persistent
    compilation cache conftest set (compiling once makes every restart cheap)."""
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def train_command(data: Path, workdir: Path, *, resume: bool, **sets) -> list[str]:
    return [sys.executable, str(ROOT / "train.py"),
            *_train_argv(data, workdir, {**TRAIN_SETS, **sets}, resume=resume)]


@pytest.fixture(scope="module")
def reference_run(small_data, subprocess_env, tmp_path_factory):
    """An uninterrupted run: its final variables are the target of every resumed run."""
    workdir = tmp_path_factory.mktemp("reference") / "run"
    proc = subprocess.run(train_command(small_data, workdir, resume=False), env=subprocess_env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return workdir


def temp_folders(workdir: Path) -> list[Path]:
    root = workdir / "checkpoints"
    if not root.is_dir():
        return []
    return [p for kind in root.iterdir() if kind.is_dir() for p in kind.iterdir()
            if TMP_MARK in p.name]


def kill_cycle(proc: subprocess.Popen, workdir: Path, rng: random.Random, *, at_save: bool,
               deadline_s: float = 120.0) -> str:
    """Kills `proc` with SIGKILL: after a random number of its remaining log lines, or
    (`at_save`) a few milliseconds after an orbax temporary folder appears.
    Returns "killed" or "finished"."""
    start = time.monotonic()
    seen_before = {p.name for p in temp_folders(workdir)}
    lines_before = len(metric_records(workdir)[0])
    done = max([0, *_saved_steps(workdir)])
    left = (STEPS_PER_EPOCH * EPOCHS - done) // LOG_EVERY  # log lines still to come
    target = lines_before + rng.randint(1, max(1, left - 1))
    while proc.poll() is None and time.monotonic() - start < deadline_s:
        if at_save:
            fresh = [p for p in temp_folders(workdir) if p.name not in seen_before]
            if fresh:
                time.sleep(rng.uniform(0.0, 0.02))
                break
            time.sleep(0.001)
        else:
            if len(metric_records(workdir)[0]) >= target:  # a random point of the run
                time.sleep(rng.uniform(0.0, 0.05))
                break
            time.sleep(0.002)
    if proc.poll() is not None:
        return "finished"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    return "killed"


def run_campaign(data: Path, reference: Path, workdir: Path, env: dict, *, cycles: int,
                 seed: int) -> dict:
    """Kill-and-resume `cycles` times, then finish; checks every restart and the end."""
    rng = random.Random(seed)
    counts = {"cycles": 0, "kills": 0, "kills_during_save": 0, "finished_early": 0,
              "resumed_from_checkpoint": 0, "torn_metric_lines": 0}
    for cycle in range(cycles):
        proc = subprocess.Popen(train_command(data, workdir, resume=cycle > 0), env=env,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        # Before this start: the run must continue from the newest complete checkpoint.
        before = _saved_steps(workdir)
        stale = {p.name for p in temp_folders(workdir)}  # left by earlier kills
        lines_before = len(metric_records(workdir)[0])
        outcome = kill_cycle(proc, workdir, rng, at_save=cycle % 2 == 1)
        stderr = proc.stderr.read()
        proc.stderr.close()
        counts["cycles"] += 1
        if outcome == "finished":
            assert proc.returncode == 0, stderr[-3000:]
            counts["finished_early"] += 1
            break
        counts["kills"] += 1
        if {p.name for p in temp_folders(workdir)} - stale:
            counts["kills_during_save"] += 1
        new = [r for r in metric_records(workdir)[0][lines_before:] if "loss" in r]
        if new and before:
            assert new[0]["step"] == before[-1] + LOG_EVERY, (before, new[0])
            counts["resumed_from_checkpoint"] += 1
        elif new:
            assert new[0]["step"] == LOG_EVERY
        steps = _saved_steps(workdir)
        if steps:  # whatever is listed as complete restores
            assert steps[-1] % STEPS_PER_EPOCH == 0
            load_model(workdir, which="last")
    proc = subprocess.run(train_command(data, workdir, resume=True), env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    counts["torn_metric_lines"] = metric_records(workdir)[1]
    assert _saved_steps(workdir)[-1] == STEPS_PER_EPOCH * EPOCHS
    chex.assert_trees_all_equal(_last_variables(reference), _last_variables(workdir))
    counts["final_params_equal"] = True
    print(f"\n[training] kill-and-resume: {json.dumps(counts)}")
    return counts


@pytest.mark.slow
def test_sigkill_and_resume_gives_the_uninterrupted_parameters(small_data, reference_run,
                                                                subprocess_env, tmp_path):
    counts = run_campaign(small_data, reference_run, tmp_path / "run", subprocess_env,
                          cycles=3, seed=0)
    assert counts["final_params_equal"]


@pytest.mark.slow
def test_sigkill_and_resume_campaign_20_cycles(small_data, reference_run, subprocess_env,
                                               tmp_path):
    counts = {"cycles": 0, "kills": 0, "kills_during_save": 0}
    for attempt in range(4):  # a run may finish before its 20 kills: start another
        c = run_campaign(small_data, reference_run, tmp_path / f"run{attempt}", subprocess_env,
                         cycles=20 - counts["cycles"], seed=attempt + 1)
        for key in counts:
            counts[key] += c[key]
        if counts["cycles"] >= 20:
            break
    print(f"\n[training] 20-cycle campaign totals: {json.dumps(counts)}")
    assert counts["kills"] >= 15 and counts["kills_during_save"] >= 5


def wait_for_first_log_line(proc: subprocess.Popen, workdir: Path, timeout_s: float = 600):
    """Waits until `proc` has logged a step (it is inside the training loop)."""
    start = time.monotonic()
    while not metric_records(workdir)[0]:
        assert proc.poll() is None, proc.stderr.read()[-3000:]
        assert time.monotonic() - start < timeout_s, "no step logged in time"
        time.sleep(0.01)


@pytest.mark.slow
def test_sigterm_mid_epoch_saves_the_steps_done_and_resume_continues(small_data,
                                                                     subprocess_env, tmp_path):
    """SIGTERM from outside, as a cluster scheduler sends it, mid-epoch: exit 143 with a
    message naming the step and --resume, a checkpoint holding exactly the steps done, and
    a resumed run that ends with the parameters of an uninterrupted one."""
    sets = {"data.patches_per_shape": 256, "train.epochs": 1}  # 64 steps
    workdir = tmp_path / "run"
    proc = subprocess.Popen(train_command(small_data, workdir, resume=False, **sets),
                            env=subprocess_env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    try:
        wait_for_first_log_line(proc, workdir)
        proc.send_signal(signal.SIGTERM)
        rc, stderr = proc.wait(timeout=300), proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
    assert rc == 128 + signal.SIGTERM, stderr[-3000:]
    steps = _saved_steps(workdir)
    assert len(steps) == 1 and LOG_EVERY <= steps[0] < 64, steps
    assert (f"stopped by SIGTERM at step {steps[0]}: checkpoint saved in "
            f"{workdir / 'checkpoints' / 'last'}; continue with --resume") in stderr
    mgr = checkpoints.manager(workdir / "checkpoints" / "last", max_to_keep=2)
    assert checkpoints.restore(mgr, {})[1]["next_batch"] == steps[0]
    proc = subprocess.run(train_command(small_data, workdir, resume=True, **sets),
                          env=subprocess_env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert json.loads(proc.stdout.splitlines()[-1])["steps"] == 64
    training.train_and_evaluate(small_config(small_data, **sets), tmp_path / "reference",
                                progress=False)
    chex.assert_trees_all_equal(_last_variables(workdir),
                                _last_variables(tmp_path / "reference"))


@pytest.mark.slow
def test_a_second_train_py_on_a_run_folder_is_refused_and_a_killed_one_frees_it(
        small_data, subprocess_env, tmp_path):
    workdir, long = tmp_path / "run", {"train.epochs": 1000}
    first = subprocess.Popen(train_command(small_data, workdir, resume=False, **long),
                             env=subprocess_env, stdout=subprocess.DEVNULL,
                             stderr=subprocess.PIPE, text=True)
    try:
        wait_for_first_log_line(first, workdir)
        second = subprocess.run(train_command(small_data, workdir, resume=True, **long),
                                env=subprocess_env, capture_output=True, text=True,
                                timeout=300)
        assert first.poll() is None  # undisturbed
    finally:
        first.kill()  # SIGKILL: no chance to release anything itself
        first.wait()
        first.stderr.close()
    assert second.returncode == 2, second.stderr[-3000:]
    assert (f"error: run folder {workdir} is in use by process {first.pid} on "
            in second.stderr), second.stderr[-3000:]
    done = max([0, *_saved_steps(workdir)])
    third = subprocess.run(train_command(small_data, workdir, resume=True, **long,
                                         **{"train.max_steps": done + 2}),
                           env=subprocess_env, capture_output=True, text=True, timeout=900)
    assert third.returncode == 0, third.stderr[-3000:]
    assert _saved_steps(workdir)[-1] == done + 2
