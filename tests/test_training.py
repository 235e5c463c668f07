"""Training end to end on a tiny generated dataset: runs, checkpoints, resume, devices."""

import dataclasses
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import train as train_cli
from jaxnormals import checkpoints, training
from jaxnormals import config as config_lib
from jaxnormals.datasets.builtin import generate_builtin
from jaxnormals.errors import ConfigError, InputError
from jaxnormals.inference import load_model
from jaxnormals.sampling import PatchBatch

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def tiny_data(tmp_path_factory):
    return generate_builtin(tmp_path_factory.mktemp("data"), num_points=2000, num_pidx=100,
                            progress=False)


def tiny_config(data_dir, **overrides) -> config_lib.Config:
    config = config_lib.load_preset(ROOT / "configs" / "tiny.py")
    items = [f"data.data_dir={data_dir}"] + [f"{k}={v}" for k, v in overrides.items()]
    return config_lib.override(config, items)


def _losses(run_dir):
    lines = [json.loads(x) for x in (Path(run_dir) / "metrics.jsonl").read_text().splitlines()]
    return [(r["step"], r["loss"]) for r in lines if "loss" in r]


def test_single_scale_run_end_to_end(tiny_data, tmp_path):
    summary = training.train_and_evaluate(tiny_config(tiny_data), tmp_path / "run",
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
    assert saved == training.validate(tiny_config(tiny_data, **{"data.batch_shards": 1}))


def test_multiscale_from_single_scale_runs(tiny_data, tmp_path):
    runs = []
    for scale in (0.03, 0.05):
        cfg = tiny_config(tiny_data, **{"model.scales": scale, "train.max_steps": 8})
        training.train_and_evaluate(cfg, tmp_path / f"s{scale}", progress=False)
        runs.append(str(tmp_path / f"s{scale}"))
    multi = tiny_config(tiny_data, **{"model.scales": "0.03,0.05", "train.max_steps": 8,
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
    tune = tiny_config(tiny_data, **{"model.scales": "0.03,0.05",
                                     "train.init_from": str(tmp_path / "multi")})
    tuned = training._init_from_runs(tune, tune.train.init_from, fresh.variables)
    chex.assert_trees_all_equal(tuned, model.variables)
    # How the function is computed (fused pooling, bfloat16 matmuls) does not block it ...
    textbook = tiny_config(tiny_data, **{"model.scales": "0.03,0.05", "model.dtype": "bfloat16",
                                         "model.fused_pooling": "false",
                                         "train.init_from": str(tmp_path / "multi")})
    chex.assert_trees_all_equal(
        training._init_from_runs(textbook, textbook.train.init_from, fresh.variables),
        model.variables)
    # ... nor do other radii with as many scales (subnetwork s starts at the new r_s) ...
    radii = tiny_config(tiny_data, **{"model.scales": "0.025,0.04",
                                      "train.init_from": str(tmp_path / "multi")})
    chex.assert_trees_all_equal(
        training._init_from_runs(radii, radii.train.init_from, fresh.variables),
        model.variables)
    # ... but another number of scales, or a different parameter tree, does.
    three = tiny_config(tiny_data, **{"model.scales": "0.02,0.03,0.05",
                                      "train.init_from": str(tmp_path / "multi")})
    fresh3 = training.create_train_state(three, jax.random.key(0))
    with pytest.raises(ConfigError, match="only when it has 3 scales"):
        training._init_from_runs(three, three.train.init_from, fresh3.variables)
    wider = tiny_config(tiny_data, **{"model.scales": "0.03,0.05", "model.head_widths": "8",
                                      "train.init_from": str(tmp_path / "multi")})
    with pytest.raises(ConfigError, match="equal this config's"):
        training._init_from_runs(wider, wider.train.init_from, fresh.variables)


def test_init_from_with_wrong_scale_fails_before_training(tiny_data, tmp_path):
    cfg = tiny_config(tiny_data, **{"train.max_steps": 2})
    training.train_and_evaluate(cfg, tmp_path / "s05", progress=False)
    bad = tiny_config(tiny_data, **{"model.scales": "0.02,0.05",
                                    "train.init_from": f"{tmp_path / 's05'},{tmp_path / 's05'}"})
    with pytest.raises(ConfigError, match="scale 0.02"):
        training.train_and_evaluate(bad, tmp_path / "multi", progress=False)


def test_resume_continues_exactly(tiny_data, tmp_path):
    full = tiny_config(tiny_data, **{"train.max_steps": 40, "train.epochs": 3})
    training.train_and_evaluate(full, tmp_path / "full", progress=False)
    # Stop mid-epoch (epoch has 64 steps), then resume to the same end.
    part = dataclasses.replace(full, train=dataclasses.replace(full.train, max_steps=23))
    training.train_and_evaluate(part, tmp_path / "part", progress=False)
    with pytest.raises(ConfigError, match="--resume"):
        training.train_and_evaluate(full, tmp_path / "part", progress=False)
    training.train_and_evaluate(full, tmp_path / "part", resume=True, progress=False)
    a, b = load_model(tmp_path / "full", which="last"), load_model(tmp_path / "part", which="last")
    chex.assert_trees_all_close(a.variables, b.variables, atol=1e-6)
    full_curve, part_curve = _losses(tmp_path / "full"), _losses(tmp_path / "part")
    steps = [s for s, _ in part_curve]
    assert steps == sorted(steps) and steps[-1] == 40
    common = dict(full_curve)
    for step, loss in part_curve:
        if step in common and step % 4 == 0 and step > 24:
            np.testing.assert_allclose(loss, common[step], rtol=1e-5)


def test_same_seed_same_losses(tiny_data, tmp_path):
    cfg = tiny_config(tiny_data, **{"train.max_steps": 12})
    training.train_and_evaluate(cfg, tmp_path / "a", progress=False)
    training.train_and_evaluate(cfg, tmp_path / "b", progress=False)
    assert _losses(tmp_path / "a") == _losses(tmp_path / "b")


def _fixed_batch(cfg, batch=16, seed=0):
    rng = np.random.default_rng(seed)
    m = cfg.model
    return PatchBatch(
        patches=jnp.asarray(rng.uniform(-0.5, 0.5, (batch, m.num_scales, m.num_points, 3)),
                            jnp.float32),
        normals=jnp.asarray(np.tile([[0.0, 0.6, 0.8]], (batch, 1)), jnp.float32),
        plane_labels=jnp.asarray(rng.random((batch, m.num_scales, m.num_points)) < 0.5,
                                 jnp.float32))


def test_step_compiles_once(tiny_data):
    cfg = tiny_config(tiny_data)
    state = training.create_train_state(cfg, jax.random.key(0))
    step = training.make_train_step(cfg)
    traced = jax.jit(chex.assert_max_traces(training.train_step_fn(cfg), n=1), donate_argnums=0)
    for seed in range(4):
        state, _ = step(state, _fixed_batch(cfg, seed=seed))
    assert step._cache_size() == 1
    state2 = training.create_train_state(cfg, jax.random.key(0))
    for seed in range(4):
        state2, _ = traced(state2, _fixed_batch(cfg, seed=seed))


def test_nonfinite_batch_is_skipped(tiny_data):
    cfg = tiny_config(tiny_data)
    state = training.create_train_state(cfg, jax.random.key(0))
    before = jax.device_get(state)
    batch = _fixed_batch(cfg)
    batch = batch.replace(patches=batch.patches.at[3, 0, 5, 1].set(jnp.nan))
    state, metrics = training.make_train_step(cfg)(state, batch)
    assert float(metrics["nonfinite"]) == 1.0
    chex.assert_trees_all_equal(jax.device_get(state.params), before.params)
    assert int(state.step) == int(before.step) + 1


def test_divergence_stops_with_checkpoint_intact(tiny_data, tmp_path, monkeypatch):
    cfg = tiny_config(tiny_data, **{"train.epochs": 3})
    real = training.device_batch
    count = {"n": 0}

    def poisoned(batch):
        count["n"] += 1
        out = real(batch)
        if count["n"] > 70:  # in the second epoch, after the first checkpoint
            out = out.replace(patches=np.full_like(out.patches, np.nan))
        return out

    monkeypatch.setattr(training.loop, "device_batch", poisoned)
    with pytest.raises(training.TrainingDiverged, match="NaN"):
        training.train_and_evaluate(cfg, tmp_path / "run", progress=False)
    model = load_model(tmp_path / "run", which="last")
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(model.variables))


def test_ctrl_c_saves_a_checkpoint(tiny_data, tmp_path, monkeypatch):
    cfg = tiny_config(tiny_data)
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
    saved = sorted(int(p.name) for p in (tmp_path / "run/checkpoints/last").iterdir()
                   if p.name.isdigit())
    assert saved and 1 <= saved[-1] <= 10
    summary = training.train_and_evaluate(cfg, tmp_path / "run", resume=True, progress=False)
    assert summary["steps"] == 128


@pytest.mark.parametrize("argv, message", [
    (["--set", "train.nonsense=1"], "unknown config field"),
    (["--scales", "0.05,-0.1"], "not in (0, 1)"),
    (["--data", "/nonexistent/folder"], "does not exist"),
    (["--set", "model.pooling=median"], "model.pooling"),
    (["--init-from", "a,b", "--scales", "0.05"], "init_from names 2 runs"),
])
def test_bad_arguments_fail_before_compiling(argv, message, capsys, tmp_path):
    code = train_cli.main(["--config", str(ROOT / "configs/tiny.py"), "--workdir",
                           str(tmp_path / "run"), "--no-progress", *argv])
    assert code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "run" / "checkpoints").exists()


def test_empty_list_file_is_a_clear_error(tiny_data, tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    for f in tiny_data.iterdir():
        os.symlink(f, data / f.name)
    os.unlink(data / "trainingset_whitenoise.txt")
    (data / "trainingset_whitenoise.txt").write_text("\n")
    with pytest.raises(InputError, match="trainingset_whitenoise.txt"):
        training.train_and_evaluate(tiny_config(data), tmp_path / "run", progress=False)


def test_two_devices_match_one():
    """The data-parallel step (batch split over 2 fake CPU devices) gives the same loss."""
    script = """
import jax, numpy as np, json
from jaxnormals import config as config_lib, training
from tests.test_training import _fixed_batch
cfg = config_lib.load_preset('configs/tiny.py')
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
    np.testing.assert_allclose(result["losses"]["1"], result["losses"]["2"], rtol=1e-5)


def _saved_steps(run_dir) -> list[int]:
    return checkpoints.complete_steps(Path(run_dir) / "checkpoints" / "last")


# 12 steps of the tiny preset without validation, which the tests below stop and resume.
SHORT = {"train.max_steps": 12, "data.val_list": ""}


@pytest.fixture(scope="module")
def short_run(tiny_data, tmp_path_factory):
    """An uninterrupted SHORT run: the target of the interrupted-and-resumed ones."""
    run = tmp_path_factory.mktemp("short") / "run"
    training.train_and_evaluate(tiny_config(tiny_data, **SHORT), run, progress=False)
    assert _saved_steps(run) == [12]  # no time-based checkpoints by default: the final one
    return run


def test_sigterm_stops_at_a_step_boundary_with_a_checkpoint(tiny_data, short_run, tmp_path,
                                                             monkeypatch):
    """SIGTERM (sent here to this very process, from the data thread) takes Ctrl-C's path:
    the loop saves at the step reached, raises Interrupted, restores the handler, and
    --resume ends where the uninterrupted run does."""
    cfg = tiny_config(tiny_data, **SHORT)
    real, count = training.device_batch, {"n": 0}

    def terminate(batch):
        count["n"] += 1
        if count["n"] == 5:
            os.kill(os.getpid(), signal.SIGTERM)
        return real(batch)

    monkeypatch.setattr(training.loop, "device_batch", terminate)
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(training.Interrupted, match="stopped by SIGTERM at step") as info:
        training.train_and_evaluate(cfg, tmp_path / "run", progress=False)
    assert signal.getsignal(signal.SIGTERM) is before
    step = info.value.step
    assert info.value.signum == signal.SIGTERM and 1 <= step < 12  # mid-epoch (64 steps)
    assert _saved_steps(tmp_path / "run") == [step]
    monkeypatch.setattr(training.loop, "device_batch", real)
    summary = training.train_and_evaluate(cfg, tmp_path / "run", resume=True, progress=False)
    assert summary["steps"] == 12
    chex.assert_trees_all_close(load_model(tmp_path / "run", which="last").variables,
                                load_model(short_run, which="last").variables, atol=1e-6)


def test_time_based_checkpoints_save_mid_epoch_and_resume_exactly(tiny_data, short_run,
                                                                   tmp_path, monkeypatch):
    """With train.checkpoint_every_minutes the "last" checkpoint follows the run mid-epoch:
    after a crash (no save on the way out) the run resumes from the step before it and
    ends with the uninterrupted run's parameters."""
    every = tiny_config(tiny_data, **SHORT, **{"train.checkpoint_every_minutes": 1e-9})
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
    chex.assert_trees_all_close(load_model(tmp_path / "run", which="last").variables,
                                load_model(short_run, which="last").variables, atol=1e-6)


def test_checkpoint_interval_follows_the_clock():
    assert not training.checkpoint_due(100.0, 0.0, 0)  # 0 = off
    assert not training.checkpoint_due(100.0 + 299.9, 100.0, 5)
    assert training.checkpoint_due(100.0 + 300.0, 100.0, 5)
    assert training.checkpoint_due(1.0, 0.0, 1 / 60)


def test_a_run_folder_in_use_is_refused(tiny_data, tmp_path):
    cfg = tiny_config(tiny_data, **{"train.max_steps": 2, "data.val_list": ""})
    with checkpoints.run_lock(tmp_path / "run"):
        with pytest.raises(checkpoints.RunFolderBusy,
                           match=rf"run folder {tmp_path / 'run'} is in use by process "
                                 rf"{os.getpid()} on "):
            training.train_and_evaluate(cfg, tmp_path / "run", progress=False)
        # The processes of one multi-process run hold locks of their own.
        with checkpoints.run_lock(tmp_path / "run", process_index=1):
            pass
    assert training.train_and_evaluate(cfg, tmp_path / "run", progress=False)["steps"] == 2
    with checkpoints.run_lock(tmp_path / "run"):  # released when the run ended
        pass


def test_checkpoint_interval_is_validated(tiny_data):
    with pytest.raises(ConfigError, match="checkpoint_every_minutes must be >= 0"):
        training.validate(tiny_config(tiny_data, **{"train.checkpoint_every_minutes": -1}))
