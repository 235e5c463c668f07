"""Run folders' checkpoints: a full or read-only disk while saving leaves the previous
checkpoint intact and raises a clear project error (orbax's own file operations made to
fail as the operating system would)."""

from __future__ import annotations

import errno

import chex
import numpy as np
import pytest

from jaxnormals import checkpoints
from jaxnormals.errors import CheckpointError, JaxNormalsError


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
