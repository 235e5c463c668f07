"""Process settings of the command lines: glibc malloc thresholds (`jaxnormals.runtime`)."""

import platform
import subprocess
import sys
import textwrap
from pathlib import Path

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


# 80 MiB blocks (above glibc's 32 MiB mmap ceiling) from malloc, written and freed, ten
# times: mapped afresh each time, in 4 KiB pages unless the process runs with
# glibc.malloc.hugetlb=1 (NumPy's own arrays would not show it: NumPy madvises them itself).
BIG_FAULTS = textwrap.dedent("""
    import ctypes, os, resource
    from jaxnormals import runtime
    runtime.restart_with_huge_pages()
    libc = ctypes.CDLL("libc.so.6")
    libc.malloc.restype = ctypes.c_void_p
    libc.free.argtypes = [ctypes.c_void_p]
    def once():
        block = libc.malloc(80 << 20)
        ctypes.memset(block, 1, 80 << 20)
        libc.free(block)
    once()
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(10):
        once()
    faults = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / 10
    print(os.environ.get("GLIBC_TUNABLES", "") + "|" + str(faults))
""")


def _thp(tmp_path, text):
    path = tmp_path / "enabled"
    path.write_text(text)
    return str(path)


@pytest.mark.skipif(not GLIBC or (runtime._glibc_version() or (0, 0)) < (2, 35),
                    reason="glibc >= 2.35")
def test_huge_pages_are_wanted_only_in_madvise_mode_and_once(tmp_path):
    madvise = _thp(tmp_path, "always [madvise] never\n")
    assert runtime.huge_pages_wanted({}, thp_file=madvise)
    assert not runtime.huge_pages_wanted({}, thp_file=_thp(tmp_path, "[always] madvise never"))
    assert not runtime.huge_pages_wanted({}, thp_file=_thp(tmp_path, "always madvise [never]"))
    assert not runtime.huge_pages_wanted({}, thp_file=str(tmp_path / "missing"))
    for env in ({"GLIBC_TUNABLES": "glibc.malloc.hugetlb=1"}, {"JAXNORMALS_MALLOC": "default"},
                {"JAXNORMALS_HUGE_PAGES": "0"}):
        assert not runtime.huge_pages_wanted(env, thp_file=madvise)


def test_restart_adds_the_tunable_and_re_executes_the_same_command(monkeypatch):
    calls = []
    monkeypatch.setattr(runtime, "huge_pages_wanted", lambda: True)
    monkeypatch.setenv("GLIBC_TUNABLES", "glibc.malloc.arena_max=2")
    runtime.restart_with_huge_pages(execv=lambda exe, argv: calls.append((exe, argv)))
    assert calls == [(sys.executable, list(sys.orig_argv))]
    assert runtime.os.environ["GLIBC_TUNABLES"] == \
        "glibc.malloc.arena_max=2:" + runtime.HUGE_PAGES_TUNABLE
    monkeypatch.setattr(runtime, "huge_pages_wanted", lambda: False)
    runtime.restart_with_huge_pages(execv=lambda exe, argv: calls.append("again"))
    assert len(calls) == 1


@pytest.mark.skipif(not runtime.huge_pages_wanted(), reason="no glibc >= 2.35 with THP madvise")
def test_a_restarted_process_maps_large_blocks_on_huge_pages():
    run = lambda env: subprocess.run(  # noqa: E731
        [sys.executable, "-c", BIG_FAULTS], capture_output=True, text=True, check=True,
        env={**runtime.os.environ, **env}).stdout.strip().split("|")
    tunables, faults = run({})
    assert runtime.HUGE_PAGES_TUNABLE in tunables   # it re-executed itself with the tunable
    _, plain = run({"JAXNORMALS_HUGE_PAGES": "0"})
    assert float(plain) > 15_000   # 80 MiB in 4 KiB pages
    assert float(faults) < 0.1 * float(plain)


@pytest.mark.skipif(not runtime.huge_pages_wanted(), reason="no glibc >= 2.35 with THP madvise")
@pytest.mark.parametrize("entry", ["train.py", "evaluate.py", "jaxnormals"])
def test_every_entry_point_restarts_itself_once_with_huge_pages(entry):
    # Each start prints its GLIBC_TUNABLES; the entry point's first act re-executes the
    # command, so two starts are printed, the second with the tunable, then the version.
    run = ("runpy.run_module('jaxnormals', run_name='__main__')" if entry == "jaxnormals"
           else f"runpy.run_path({entry!r}, run_name='__main__')")
    code = ("import os, runpy, sys; print('start', os.environ.get('GLIBC_TUNABLES', ''), "
            f"flush=True); sys.argv = [{entry!r}, '--version']; {run}")
    root = Path(__file__).resolve().parents[1]
    env = {k: v for k, v in runtime.os.environ.items() if k != "GLIBC_TUNABLES"}
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          cwd=root, env=env, timeout=120)
    starts = [line.strip() for line in done.stdout.splitlines() if line.startswith("start")]
    assert starts == ["start", "start " + runtime.HUGE_PAGES_TUNABLE], done.stdout + done.stderr
    assert done.returncode == 0 and done.stdout.strip().splitlines()[-1][:1].isalnum()


@pytest.mark.parametrize("error", [PermissionError(13, "Permission denied"),
                                   OSError(8, "Exec format error")])
def test_a_restart_that_cannot_exec_goes_on_without_it(monkeypatch, capsys, error):
    # os.execv itself is replaced (not the execv argument): the path a command takes.
    def refuse(exe, argv):
        raise error
    monkeypatch.setattr(runtime, "huge_pages_wanted", lambda: True)
    monkeypatch.setattr(runtime.os, "execv", refuse)
    # Should a real exec happen anyway, it fails (no such interpreter) instead of restarting
    # the test session.
    monkeypatch.setattr(sys, "executable", "/nonexistent/python")
    monkeypatch.setenv("GLIBC_TUNABLES", "glibc.malloc.arena_max=2")
    runtime.restart_with_huge_pages()   # returns: the command goes on in this process
    assert runtime.os.environ["GLIBC_TUNABLES"] == "glibc.malloc.arena_max=2"
    err = capsys.readouterr().err
    assert "without huge pages" in err and error.strerror in err and len(err.splitlines()) == 1
    monkeypatch.delenv("GLIBC_TUNABLES")
    runtime.restart_with_huge_pages()
    assert "GLIBC_TUNABLES" not in runtime.os.environ


def test_the_command_still_runs_when_its_restart_fails(monkeypatch, capsys):
    def refuse(exe, argv):
        raise PermissionError(13, "Permission denied", exe)
    monkeypatch.setattr(runtime, "huge_pages_wanted", lambda: True)
    monkeypatch.setattr(runtime.os, "execv", refuse)
    monkeypatch.setattr(sys, "executable", "/nonexistent/python")
    monkeypatch.setattr(sys, "argv", ["jaxnormals", "predict", "missing.xyz", "-o", "o.xyz"])
    with pytest.raises(SystemExit) as done:
        cli.entry_point()
    assert done.value.code == 2   # the command ran: its own error about the missing input
    err = capsys.readouterr().err
    assert "without huge pages" in err and "missing.xyz" in err


@pytest.mark.skipif(not runtime.huge_pages_wanted(), reason="no glibc >= 2.35 with THP madvise")
def test_an_interpreter_this_user_cannot_execute_does_not_stop_the_command(tmp_path):
    # A real exec refused by the kernel: sys.executable names a file without execute
    # permission (as a venv under /root is to `nobody`).
    blocked = tmp_path / "python"
    blocked.write_text("")
    blocked.chmod(0o644)
    code = (f"import runpy, sys; sys.executable = {str(blocked)!r}; "
            "sys.argv = ['jaxnormals', '--version']; "
            "runpy.run_module('jaxnormals', run_name='__main__')")
    env = {k: v for k, v in runtime.os.environ.items() if k != "GLIBC_TUNABLES"}
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env=env, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("jaxnormals ")
    assert "without huge pages" in done.stderr and "Traceback" not in done.stderr
