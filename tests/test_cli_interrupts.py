"""``jaxnormals predict`` interrupted from outside, in a real process: SIGINT exits 130 (or
0 when it finished first) with no partial or temporary output, SIGKILL leaves either no
output or a complete one. Child processes with a 150,000-point cloud each: ``-m slow``
(test_cli holds the Ctrl-C cases in this process). Run with ``-s`` to see the exit codes.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from jaxnormals import io

from .conftest import unit_sphere

ROOT = Path(__file__).resolve().parents[1]
POINTS = 150_000

# `python -m jaxnormals ...`, with Ctrl-C handling restored first: a shell starts background
# jobs with SIGINT ignored, which Python would inherit (and then never raise KeyboardInterrupt).
MAIN_WITH_SIGINT = ("import runpy, signal, sys; signal.signal(signal.SIGINT, "
                    "signal.default_int_handler); sys.argv[0] = 'jaxnormals'; "
                    "runpy.run_module('jaxnormals', run_name='__main__', alter_sys=True)")


@pytest.fixture(scope="module")
def child_env():
    """The child's environment: CPU, this checkout, the session's compilation cache."""
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _interrupt_predict(exported: Path, folder: Path, env: dict, sig: int, *,
                       delay: float = 0.3) -> tuple[int, Path]:
    src, out = folder / "in.npy", folder / "out.ply"
    np.save(src, unit_sphere(POINTS))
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
    print(f"\n[cli] predict {signal.Signals(sig).name}: exit {rc}, "
          f"output {'complete' if out.exists() else 'absent'}")
    return rc, out


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL], ids=["SIGINT", "SIGKILL"])
def test_interrupted_predict_leaves_no_partial_output(exported, child_env, tmp_path, sig):
    rc, out = _interrupt_predict(exported, tmp_path, child_env, sig)
    if out.exists():  # only a complete file may be there
        cloud = io.read_cloud(out)
        assert cloud.points.shape == (POINTS, 3) and cloud.normals is not None
        assert rc == 0
    if sig == signal.SIGINT:
        # Exit 130 (or 0 when it finished first); never a crash at exit.
        assert rc in (0, 130)
        assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
            ["in.npy"] + (["out.ply"] if rc == 0 else []))  # no temporary file left
    else:
        assert rc in (0, -signal.SIGKILL)


@pytest.mark.slow
def test_sigint_never_crashes_predict(exported, child_env, tmp_path):
    codes = []
    for i in range(10):
        folder = tmp_path / str(i)
        folder.mkdir()
        codes.append(_interrupt_predict(exported, folder, child_env, signal.SIGINT,
                                        delay=0.1 * i)[0])
    print(f"\n[cli] 10 x SIGINT exit codes: {codes}")
    assert set(codes) <= {0, 130}, codes
