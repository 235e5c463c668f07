"""Interrupted and failing work: SIGKILL during training (also mid-checkpoint), a full or
read-only disk while saving, a NaN batch, and an interrupted ``jaxnormals predict``.

The kill-and-resume campaign runs ``python train.py ... --resume`` in subprocesses on a
4-shape tiny dataset (8 steps per epoch, 4 epochs, a checkpoint per epoch), kills it with
SIGKILL at random moments -- half of them the moment an orbax temporary checkpoint folder
appears, i.e. during a save -- and finally lets it finish: the final parameters must equal
those of an uninterrupted run with the same seed. The default run does 3 kill cycles;
``-m slow`` runs 20. Run with ``-s`` to see the counts.
"""

from __future__ import annotations

import errno
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import chex
import jax
import numpy as np
import pytest

from jaxnormals import checkpoints, io, predict, training
from jaxnormals import config as config_lib
from jaxnormals.datasets.builtin import generate_builtin
from jaxnormals.errors import CheckpointError, JaxNormalsError
from jaxnormals.inference import load_model, random_model
from jaxnormals.sampling import TrainBatches

ROOT = Path(__file__).resolve().parents[1]
TMP_MARK = "orbax-checkpoint-tmp"
TRAIN_SETS = ["data.train_list=train.txt", "data.val_list=val.txt", "train.epochs=4",
              "train.log_every_steps=2"]
STEPS_PER_EPOCH, EPOCHS, LOG_EVERY = 8, 4, 2  # 4 shapes x 32 patches / batch 16


@pytest.fixture(scope="module")
def small_data(tmp_path_factory):
    """A 4-training-shape, 1-validation-shape PCPNet folder cut from the built-in set."""
    full = generate_builtin(tmp_path_factory.mktemp("full"), num_points=2000, num_pidx=100,
                            progress=False)
    out = tmp_path_factory.mktemp("small")
    train = (full / "trainingset_whitenoise.txt").read_text().split()[:4]
    val = (full / "validationset_whitenoise.txt").read_text().split()[:1]
    for name in train + val:
        for ext in (".xyz", ".normals", ".pidx"):
            if (full / (name + ext)).exists():
                shutil.copy(full / (name + ext), out / (name + ext))
    (out / "train.txt").write_text("\n".join(train) + "\n")
    (out / "val.txt").write_text("\n".join(val) + "\n")
    return out


@pytest.fixture(scope="module")
def subprocess_env(tmp_path_factory):
    """Environment of the child processes: CPU, and a shared persistent compilation cache
    (compiling once makes every restart cheap; it does not change the numbers)."""
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               JAX_COMPILATION_CACHE_DIR=str(tmp_path_factory.mktemp("jaxcache")),
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
               JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def train_command(data: Path, workdir: Path, *, resume: bool) -> list[str]:
    cmd = [sys.executable, str(ROOT / "train.py"), "--config", str(ROOT / "configs" / "tiny.py"),
           "--data", str(data), "--workdir", str(workdir), "--no-progress"]
    for item in TRAIN_SETS:
        cmd += ["--set", item]
    return cmd + (["--resume"] if resume else [])


@pytest.fixture(scope="module")
def reference_run(small_data, subprocess_env, tmp_path_factory):
    """An uninterrupted run: its final variables are the target of every resumed run."""
    workdir = tmp_path_factory.mktemp("reference") / "run"
    proc = subprocess.run(train_command(small_data, workdir, resume=False), env=subprocess_env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return workdir


def complete_steps(workdir: Path) -> list[int]:
    last = workdir / "checkpoints" / "last"
    return sorted(int(p.name) for p in last.iterdir() if p.name.isdigit()) if last.is_dir() else []


def temp_folders(workdir: Path) -> list[Path]:
    root = workdir / "checkpoints"
    if not root.is_dir():
        return []
    return [p for kind in root.iterdir() if kind.is_dir() for p in kind.iterdir()
            if TMP_MARK in p.name]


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


def kill_cycle(proc: subprocess.Popen, workdir: Path, rng: random.Random, *, at_save: bool,
               deadline_s: float = 120.0) -> str:
    """Kills `proc` with SIGKILL: after a random number of its remaining log lines, or
    (`at_save`) a few milliseconds after an orbax temporary folder appears.
    Returns "killed" or "finished"."""
    start = time.monotonic()
    seen_before = {p.name for p in temp_folders(workdir)}
    lines_before = len(metric_records(workdir)[0])
    done = max([0, *complete_steps(workdir)])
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
        before = complete_steps(workdir)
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
        steps = complete_steps(workdir)
        if steps:  # whatever is listed as complete restores
            assert steps[-1] % STEPS_PER_EPOCH == 0
            load_model(workdir, which="last")
    proc = subprocess.run(train_command(data, workdir, resume=True), env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    counts["torn_metric_lines"] = metric_records(workdir)[1]
    assert complete_steps(workdir)[-1] == STEPS_PER_EPOCH * EPOCHS
    a, b = load_model(reference, which="last"), load_model(workdir, which="last")
    chex.assert_trees_all_close(a.variables, b.variables, atol=1e-6)
    counts["final_params_equal"] = True
    print(f"\n[reliability-training] kill-and-resume: {json.dumps(counts)}")
    return counts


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
    print(f"\n[reliability-training] 20-cycle campaign totals: {json.dumps(counts)}")
    assert counts["kills"] >= 15 and counts["kills_during_save"] >= 5


# --- SIGTERM and the run-folder lock, in real train.py processes ---------------------


def wait_for_first_log_line(proc: subprocess.Popen, workdir: Path, timeout_s: float = 600):
    """Waits until `proc` has logged a step (it is inside the training loop)."""
    start = time.monotonic()
    while not metric_records(workdir)[0]:
        assert proc.poll() is None, proc.stderr.read()[-3000:]
        assert time.monotonic() - start < timeout_s, "no step logged in time"
        time.sleep(0.01)


def test_sigterm_mid_epoch_saves_the_steps_done_and_resume_continues(small_data,
                                                                     subprocess_env, tmp_path):
    """SIGTERM, as a cluster scheduler sends it, mid-epoch: exit 143 with a message naming
    the step and --resume, a checkpoint holding exactly the steps done, and a resumed run
    that ends with the parameters of an uninterrupted one."""
    sets = ["--set", "data.patches_per_shape=256", "--set", "train.epochs=1"]  # 64 steps
    workdir = tmp_path / "run"
    proc = subprocess.Popen(train_command(small_data, workdir, resume=False) + sets,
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
    steps = complete_steps(workdir)
    assert len(steps) == 1 and LOG_EVERY <= steps[0] < 64, steps
    assert (f"stopped by SIGTERM at step {steps[0]}: checkpoint saved in "
            f"{workdir / 'checkpoints' / 'last'}; continue with --resume") in stderr
    mgr = checkpoints.manager(workdir / "checkpoints" / "last", max_to_keep=2)
    assert checkpoints.restore(mgr, {})[1]["next_batch"] == steps[0]
    proc = subprocess.run(train_command(small_data, workdir, resume=True) + sets,
                          env=subprocess_env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert json.loads(proc.stdout.splitlines()[-1])["steps"] == 64
    config = config_lib.override(config_lib.load_preset(ROOT / "configs" / "tiny.py"),
                                 [f"data.data_dir={small_data}", *TRAIN_SETS,
                                  *sets[1::2]])
    training.train_and_evaluate(config, tmp_path / "reference", progress=False)
    chex.assert_trees_all_close(load_model(workdir, which="last").variables,
                                load_model(tmp_path / "reference", which="last").variables,
                                atol=1e-6)


def test_a_second_train_py_on_a_run_folder_is_refused_and_a_killed_one_frees_it(
        small_data, subprocess_env, tmp_path):
    workdir, long = tmp_path / "run", ["--set", "train.epochs=1000"]
    first = subprocess.Popen(train_command(small_data, workdir, resume=False) + long,
                             env=subprocess_env, stdout=subprocess.DEVNULL,
                             stderr=subprocess.PIPE, text=True)
    try:
        wait_for_first_log_line(first, workdir)
        second = subprocess.run(train_command(small_data, workdir, resume=True) + long,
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
    done = max([0, *complete_steps(workdir)])
    third = subprocess.run(train_command(small_data, workdir, resume=True) + long
                           + ["--set", f"train.max_steps={done + 2}"],
                           env=subprocess_env, capture_output=True, text=True, timeout=900)
    assert third.returncode == 0, third.stderr[-3000:]
    assert complete_steps(workdir)[-1] == done + 2


# --- a run folder whose only checkpoint was cut short --------------------------------


class _Reached(Exception):
    pass


def test_resume_after_a_kill_during_the_first_save_starts_afresh(small_data, tmp_path,
                                                                   monkeypatch):
    config = config_lib.override(config_lib.load_preset(ROOT / "configs" / "tiny.py"),
                                 [f"data.data_dir={small_data}", *TRAIN_SETS])
    workdir = tmp_path / "run"
    checkpoints.write_run_header(workdir, config)
    (workdir / "checkpoints" / "last" / f"8.{TMP_MARK}").mkdir(parents=True)

    def reached(*args, **kwargs):
        raise _Reached  # the resume decision was taken: stop before compiling

    monkeypatch.setattr(training.loop, "make_train_step", reached)
    with pytest.raises(_Reached):
        training.train_and_evaluate(config, workdir, resume=True, progress=False)


# --- a full or read-only disk while saving -------------------------------------------


def _fail_json_write(self, x, directory):
    raise OSError(errno.ENOSPC, "No space left on device")


async def _async_fail_json_write(self, x, directory):
    _fail_json_write(self, x, directory)


async def _fail_rename(src, dst):
    raise OSError(errno.EROFS, "Read-only file system")


def _break_saving(monkeypatch, how: str) -> None:
    """Makes orbax's own file operations fail like a full disk / read-only folder."""
    if how == "disk_full":
        from orbax.checkpoint._src.handlers import json_checkpoint_handler as jh

        monkeypatch.setattr(jh.JsonCheckpointHandler, "_save_fn", _async_fail_json_write)
    else:
        from orbax.checkpoint._src.path import async_path

        monkeypatch.setattr(async_path, "rename", _fail_rename)


def _save_twice(tmp_path, monkeypatch, how):
    mgr = checkpoints.manager(tmp_path / "last", max_to_keep=2)
    first = {"w": np.arange(6, dtype=np.float32).reshape(2, 3)}
    checkpoints.save(mgr, 1, {"variables": first}, {"step": 1})
    with monkeypatch.context() as patch:
        _break_saving(patch, how)
        try:
            checkpoints.save(mgr, 2, {"variables": {"w": first["w"] + 1}}, {"step": 2})
        except Exception as exc:  # noqa: BLE001 - inspected by the callers
            error = exc
        else:
            error = None
    return mgr, first, error


@pytest.mark.parametrize("how", ["disk_full", "read_only"])
def test_failed_save_leaves_the_previous_checkpoint_intact(tmp_path, monkeypatch, how):
    mgr, first, error = _save_twice(tmp_path, monkeypatch, how)
    assert error is not None, "a failing save reported success"
    fresh = checkpoints.manager(tmp_path / "last", max_to_keep=2)
    assert fresh.latest_step() == 1
    items, meta = checkpoints.restore(fresh, {"variables": first})
    chex.assert_trees_all_equal(items["variables"], first)
    assert meta["step"] == 1
    # The failed save's writers have finished and its temporary folder is gone ...
    assert not list((tmp_path / "last").glob("2.orbax-checkpoint-tmp*"))
    # ... so once the disk has room again, saving the same step works and restores.
    second = {"w": first["w"] + 1}
    checkpoints.save(fresh, 2, {"variables": second}, {"step": 2})
    again = checkpoints.manager(tmp_path / "last", max_to_keep=2)
    assert again.latest_step() == 2
    chex.assert_trees_all_equal(checkpoints.restore(again, {"variables": first})[0]["variables"],
                                second)


@pytest.mark.parametrize("how", ["disk_full", "read_only"])
def test_failed_save_raises_a_clear_project_error(tmp_path, monkeypatch, how):
    _, _, error = _save_twice(tmp_path, monkeypatch, how)
    assert isinstance(error, JaxNormalsError), repr(error)
    assert isinstance(error, CheckpointError)
    assert str(tmp_path / "last") in str(error)
    assert ("No space left" if how == "disk_full" else "Read-only") in str(error)


# --- a corrupted batch end to end ------------------------------------------------------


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
    config = config_lib.override(config_lib.load_preset(ROOT / "configs" / "tiny.py"),
                                 [f"data.data_dir={small_data}", *TRAIN_SETS])
    workdir = tmp_path / "run"
    with pytest.raises(training.TrainingDiverged, match="step 12") as info:
        training.train_and_evaluate(config, workdir, progress=False)
    assert "intact" in str(info.value)
    assert complete_steps(workdir) == [STEPS_PER_EPOCH]
    model = load_model(workdir, which="last")
    assert all(np.isfinite(x).all() for x in jax.tree.leaves(model.variables))
    records = [r for r in metric_records(workdir)[0] if "loss" in r]
    assert records[-1]["step"] == 12 and records[-1]["nonfinite"] == 1.0
    assert all(r["nonfinite"] == 0.0 for r in records[:-1])


# --- jaxnormals predict interrupted ---------------------------------------------------


@pytest.fixture(scope="module")
def exported_model(tmp_path_factory):
    config = config_lib.load_preset(ROOT / "configs" / "tiny.py")
    return predict.export_model(random_model(config), tmp_path_factory.mktemp("model") / "m")


# `python -m jaxnormals ...`, with Ctrl-C handling restored first: a shell starts background
# jobs with SIGINT ignored, which Python would inherit (and then never raise KeyboardInterrupt).
MAIN_WITH_SIGINT = ("import runpy, signal, sys; signal.signal(signal.SIGINT, "
                    "signal.default_int_handler); sys.argv[0] = 'jaxnormals'; "
                    "runpy.run_module('jaxnormals', run_name='__main__', alter_sys=True)")


def _interrupt_predict(exported: Path, folder: Path, env: dict, sig: int, *,
                       delay: float = 0.3) -> tuple[int, Path]:
    rng = np.random.default_rng(0)
    points = rng.normal(size=(150_000, 3))
    points /= np.linalg.norm(points, axis=1, keepdims=True)
    src, out = folder / "in.npy", folder / "out.ply"
    np.save(src, points.astype(np.float32))
    proc = subprocess.Popen([sys.executable, "-c", MAIN_WITH_SIGINT, "predict", str(src), "-o",
                             str(out), "--ckpt", str(exported), "--batch-size", "256"],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    seen = bytearray()

    def reader():
        while chunk := proc.stderr.read1(4096):
            seen.extend(chunk)

    thread = threading.Thread(target=reader, daemon=True)
    thread.start()
    start = time.monotonic()
    while b"pt/s" not in seen and proc.poll() is None and time.monotonic() - start < 120:
        time.sleep(0.01)  # the progress bar shows: prediction is under way
    time.sleep(delay)
    if proc.poll() is None:
        proc.send_signal(sig)
    rc = proc.wait(timeout=60)
    thread.join(timeout=10)
    print(f"\n[reliability-training] predict {signal.Signals(sig).name}: exit {rc}, "
          f"output {'complete' if out.exists() else 'absent'}")
    return rc, out


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL], ids=["SIGINT", "SIGKILL"])
def test_interrupted_predict_leaves_no_partial_output(exported_model, subprocess_env,
                                                      tmp_path, sig):
    rc, out = _interrupt_predict(exported_model, tmp_path, subprocess_env, sig)
    if out.exists():  # only a complete file may be there
        cloud = io.read_cloud(out)
        assert cloud.points.shape == (150_000, 3) and cloud.normals is not None
        assert rc == 0
    if sig == signal.SIGINT:
        # Exit 130 (or 0 when it finished first); never a crash at exit.
        assert rc in (0, 130)
        assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
            ["in.npy"] + (["out.ply"] if rc == 0 else []))  # no temporary file left
    else:
        assert rc in (0, -signal.SIGKILL)


@pytest.mark.slow
def test_sigint_never_crashes_predict(exported_model, subprocess_env, tmp_path):
    codes = []
    for i in range(10):
        folder = tmp_path / str(i)
        folder.mkdir()
        codes.append(_interrupt_predict(exported_model, folder, subprocess_env,
                                        signal.SIGINT, delay=0.1 * i)[0])
    print(f"\n[reliability-training] 10 x SIGINT exit codes: {codes}")
    assert set(codes) <= {0, 130}, codes
