"""Process settings of the command lines: glibc malloc thresholds (`jaxnormals.runtime`)."""

import platform
import subprocess
import sys
import textwrap

import pytest

from jaxnormals import cli, runtime

GLIBC = platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"

# Three 25 MiB blocks allocated and freed, ten times: with glibc's defaults the freed heap
# top is handed back to the kernel and faulted in again; with tune_malloc it is reused.
FAULTS = textwrap.dedent("""
    import resource, sys
    import numpy as np
    from jaxnormals import runtime
    tuned = runtime.tune_malloc() if sys.argv[1] == "tuned" else False
    def once():
        blocks = [np.ones(25 << 20, np.uint8) for _ in range(3)]
        del blocks
    once()
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(10):
        once()
    print(tuned, (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / 10)
""")


def _faults_per_round(mode: str) -> tuple[str, float]:
    out = subprocess.run([sys.executable, "-c", FAULTS, mode], capture_output=True, text=True,
                         check=True).stdout.split()
    return out[0], float(out[1])


@pytest.mark.skipif(not GLIBC, reason="mallopt is glibc's")
def test_tuned_malloc_stops_refaulting_freed_memory():
    tuned, tuned_faults = _faults_per_round("tuned")
    _, default_faults = _faults_per_round("default")
    assert tuned == "True"
    # 75 MiB touched per round is 19,200 pages; measured: ~1,100 faults vs 0.
    assert tuned_faults < 50 < default_faults


@pytest.mark.parametrize("environ", [{"JAXNORMALS_MALLOC": "default"},
                                     {"MALLOC_TOP_PAD_": "0"},
                                     {"MALLOC_MMAP_THRESHOLD_": "131072"}])
def test_user_settings_win(environ):
    assert runtime.tune_malloc(environ) is False


def test_cli_tunes_malloc_first(monkeypatch, capsys):
    calls = []
    monkeypatch.setattr(runtime, "tune_malloc", lambda: calls.append(True))
    assert cli.main(["predict", "missing.xyz", "-o", "out.xyz"]) == 2
    assert calls == [True]
    assert "missing.xyz" in capsys.readouterr().err
