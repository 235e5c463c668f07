"""The loop state: the epoch derived from the step, the checkpoint meta (this version's and
earlier ones'), the batches of a resumed run, and a run stopped between an epoch's last
step and its validation."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
from pathlib import Path

import chex
import numpy as np
import pytest

from jaxnormals import checkpoints, training
from jaxnormals import config as config_lib
from jaxnormals.errors import ConfigError
from jaxnormals.inference import load_model
from jaxnormals.sampling import PatchSampler, TrainBatches
from jaxnormals.training import LoopState, Schedule, Validation

ROOT = Path(__file__).resolve().parents[1]


def _config(**sets) -> config_lib.Config:
    config = config_lib.load_preset(ROOT / "configs" / "tiny.py")
    return config_lib.override(config, [f"{k}={v}" for k, v in sets.items()])


def test_schedule_of_a_config():
    config = _config(**{"data.patches_per_shape": 30, "train.batch_size": 16,
                        "train.epochs": 4, "train.checkpoint_every_epochs": 2})
    assert Schedule.of(config, num_shapes=5) == Schedule(9, 36, 2)  # 150 // 16 = 9
    capped = dataclasses.replace(config, train=dataclasses.replace(config.train, max_steps=20))
    assert Schedule.of(capped, num_shapes=5).total_steps == 20
    with pytest.raises(ConfigError, match="larger than an epoch"):
        Schedule.of(config, num_shapes=0)


def test_the_epoch_is_derived_from_the_step():
    s = Schedule(steps_per_epoch=9, total_steps=40, validate_every_epochs=2)
    assert [s.epochs_completed(k) for k in (0, 8, 9, 10, 18, 40)] == [0, 0, 1, 1, 2, 4]
    # the step that ends an epoch still belongs to it (as the metrics log records it)
    assert [s.epoch_of_step(k) for k in (1, 9, 10, 18, 19)] == [0, 0, 1, 1, 2]
    assert [k for k in range(1, 41) if s.validation_due(k)] == [18, 36, 40]
    assert not s.finished(39) and s.finished(40)


def test_validations_keep_the_best():
    s = Schedule(10, 100)
    loop = LoopState().after_step(10, s)
    assert loop.validation_pending and not LoopState().after_step(11, s).validation_pending
    loop = loop.validated(5.0, s)
    assert (loop.best_val_rmse, loop.val_rmse, loop.validation_pending) == (5.0, 5.0, False)
    loop = loop.after_step(20, s)
    assert not loop.improves(5.0) and loop.improves(4.9)
    loop = loop.validated(6.0, s).after_step(30, s).validated(4.0, s)
    assert loop.best_val_rmse == 4.0
    assert loop.validations == (Validation(1, 10, 5.0), Validation(2, 20, 6.0),
                                Validation(3, 30, 4.0))
    assert loop.after_step(31, s).validated(None, s).validations == loop.validations


def test_meta_keeps_the_format_of_earlier_versions_and_reads_back():
    s = Schedule(steps_per_epoch=8, total_steps=32)
    mid = LoopState(step=7)
    assert mid.to_meta(s) == {"epoch": 0, "next_batch": 7, "best_val_rmse": None,
                              "val_history": [], "step": 7}
    done = LoopState().after_step(16, s).validated(3.5, s)
    meta = done.to_meta(s)
    assert meta == {"epoch": 2, "next_batch": 0, "best_val_rmse": 3.5,
                    "val_history": [{"epochs_completed": 2, "step": 16, "val_rmse": 3.5}],
                    "step": 16}
    assert LoopState.from_meta(json.loads(json.dumps(meta)), s) == done
    assert LoopState.from_meta(mid.to_meta(s), s) == mid
    # Saved between the epoch's last step and its validation: the epoch not yet counted.
    pending = done.after_step(24, s)
    assert pending.to_meta(s)["epoch"] == 2 and pending.to_meta(s)["next_batch"] == 8
    assert LoopState.from_meta(pending.to_meta(s), s) == pending


def test_meta_of_earlier_versions_is_read():
    s = Schedule(steps_per_epoch=8, total_steps=32, validate_every_epochs=2)
    old = {"epoch": 1, "next_batch": 8, "best_val_rmse": None, "val_history": [], "step": 16}
    assert LoopState.from_meta(old, s).validation_pending  # epoch 2 ended, not validated
    old = dict(old, epoch=0, step=8)  # epoch 1 ended: no validation follows it
    assert LoopState.from_meta(old, s) == LoopState(step=8)
    validated = {"epoch": 2, "next_batch": 0, "best_val_rmse": 7.25, "step": 16,
                "val_history": [{"epochs_completed": 2, "step": 16, "val_rmse": 7.25}]}
    assert LoopState.from_meta(validated, s).validations == (Validation(2, 16, 7.25),)
    assert LoopState.from_meta({"epoch": 0, "next_batch": 3, "step": 3}, s) == LoopState(step=3)


def test_a_checkpoint_from_epochs_of_another_length_is_refused():
    meta = {"epoch": 1, "next_batch": 3, "best_val_rmse": None, "val_history": [], "step": 11}
    assert LoopState.from_meta(meta, Schedule(8, 32)).step == 11
    with pytest.raises(ConfigError, match="does not fit epochs of 10 steps"):
        LoopState.from_meta(meta, Schedule(10, 40), where="RUN/checkpoints/last")


def test_batches_resumed_mid_epoch_are_the_uninterrupted_runs():
    rng = np.random.default_rng(0)
    config = _config(**{"data.patches_per_shape": 12, "train.batch_size": 8,
                        "train.epochs": 3, "model.num_points": 16})
    samplers = [PatchSampler.for_model(config, rng.normal(size=(200, 3)),
                                       rng.normal(size=(200, 3))) for _ in range(2)]
    s = Schedule.of(config, num_shapes=2)
    assert (s.steps_per_epoch, s.total_steps) == (3, 9)
    whole = [TrainBatches(samplers, patches_per_shape=12, batch_size=8, seed=config.train.seed,
                          epoch=e).batch(b) for e in range(3) for b in range(3)]
    for start in (0, 2, 3, 4, 8, 9):
        resumed = list(training.train_batches(samplers, config, s, start_step=start))
        assert len(resumed) == 9 - start
        for got, want in zip(resumed, whole[start:], strict=True):
            np.testing.assert_array_equal(got.patches, want.patches)
            np.testing.assert_array_equal(got.normals, want.normals)


def test_a_stop_after_an_epochs_last_step_validates_on_resume(small_data, tmp_path,
                                                              monkeypatch):
    """SIGTERM during the step that ends epoch 1 saves before the validation (as earlier
    versions did); --resume validates first and ends like the uninterrupted run."""
    cfg = _config(**{"data.data_dir": small_data, "data.train_list": "train.txt",
                     "data.val_list": "val.txt", "train.epochs": 2, "train.max_steps": 10})
    schedule = Schedule(8, 10)  # 4 shapes x 32 patches / batch 16
    reference = training.train_and_evaluate(cfg, tmp_path / "ref", progress=False)
    real = training.loop.make_train_step

    def make(*args, **kwargs):
        step = real(*args, **kwargs)

        def signalling(state, batch):
            state, metrics = step(state, batch)
            if int(state.step) == schedule.steps_per_epoch:
                os.kill(os.getpid(), signal.SIGTERM)
            return state, metrics

        return signalling

    monkeypatch.setattr(training.loop, "make_train_step", make)
    with pytest.raises(training.Interrupted, match="at step 8"):
        training.train_and_evaluate(cfg, tmp_path / "run", progress=False)
    mgr = checkpoints.manager(tmp_path / "run/checkpoints/last", max_to_keep=2)
    assert checkpoints.restore(mgr, {})[1] == {"epoch": 0, "next_batch": 8, "step": 8,
                                               "best_val_rmse": None, "val_history": []}
    monkeypatch.setattr(training.loop, "make_train_step", real)
    summary = training.train_and_evaluate(cfg, tmp_path / "run", resume=True, progress=False)
    assert (summary["steps"], summary["epochs"]) == (10, 1)

    def validations(run):
        lines = (run / "metrics.jsonl").read_text().splitlines()
        return [(r["epochs_completed"], r["step"]) for r in map(json.loads, lines)
                if "val_rmse" in r]

    assert validations(tmp_path / "run") == validations(tmp_path / "ref") == [(1, 8), (1, 10)]
    # The same program on the same restored bits and batches: the same numbers.
    assert summary["best_val_rmse"] == reference["best_val_rmse"]
    chex.assert_trees_all_equal(load_model(tmp_path / "run", which="last").variables,
                                load_model(tmp_path / "ref", which="last").variables)
