"""Where a `jaxnormals predict` run's system time goes: the command under process settings.

Runs ``python -m jaxnormals predict CLOUD -o OUT.npy`` once per variant and
round (variants interleaved, the order rotated each round: the machine is shared) and
reads the child's resource usage from ``os.wait4`` (the figures ``/usr/bin/time -v``
prints): wall, user and system seconds, minor page faults, voluntary and involuntary
context switches, peak resident memory; plus the command's own prediction seconds and
points/s (its summary line: from the model loaded to the normals written, no start-up).

Variants (each one hypothesis about the kernel time):

- ``glibc_default``: ``JAXNORMALS_MALLOC=default`` (glibc's malloc thresholds: activation
  buffers are unmapped after every call and faulted in again);
- ``package``: the command as shipped (`jaxnormals.runtime.tune_malloc` at start);
- ``tcmalloc`` / ``jemalloc``: glibc's defaults, another allocator by ``LD_PRELOAD`` (when
  the library is installed: apt ``libtcmalloc-minimal4`` / ``libjemalloc2``);
- ``arena_max_1``: glibc's defaults with ``MALLOC_ARENA_MAX=1`` (one malloc arena);
- ``blas_1_thread``: glibc's defaults, ``OMP/OPENBLAS/MKL_NUM_THREADS=1`` (thread
  oversubscription by NumPy/SciPy's BLAS pools);
- ``xla_1_thread``: glibc's defaults, ``--xla_cpu_multi_thread_eigen=false`` (XLA's
  intra-op pool against the sampler thread).

On a machine shared with heavier jobs the per-run figures that do not depend on the other
load are the CPU seconds, page faults and peak memory; ``--parallel`` starts a round's runs
together (each then competes with the others too: compare its wall times only within it).

A run stopped from outside (e.g. ``kill``) still gives its rusage up to then, with its
negative return code.

Prints one JSON line per run and, after the last round, one ``summary`` line per variant
(medians over the rounds); ``--out`` appends them to a file.

Usage: ``python bench/predict_profile.py [--cloud X.npy | --mesh M.ply] [--points 50000]
[--rounds 2] [--variants package,glibc_default] [--out FILE]``.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from xla_cpu_flags import test_cloud  # noqa: E402  (bench/xla_cpu_flags.py)

ROOT = Path(__file__).resolve().parents[1]
LIBS = {"tcmalloc": "/lib/x86_64-linux-gnu/libtcmalloc_minimal.so.4",
        "jemalloc": "/lib/x86_64-linux-gnu/libjemalloc.so.2"}
GLIBC = {"JAXNORMALS_MALLOC": "default"}
VARIANTS: dict[str, dict[str, str]] = {
    "glibc_default": GLIBC,
    "package": {},
    "tcmalloc": dict(GLIBC, LD_PRELOAD=LIBS["tcmalloc"]),
    "jemalloc": dict(GLIBC, LD_PRELOAD=LIBS["jemalloc"]),
    "arena_max_1": dict(GLIBC, MALLOC_ARENA_MAX="1"),
    "blas_1_thread": dict(GLIBC, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1",
                          MKL_NUM_THREADS="1"),
    "xla_1_thread": dict(GLIBC, XLA_FLAGS="--xla_cpu_multi_thread_eigen=false"),
}
SUMMARY = re.compile(r"([\d.]+) s, (\d+) points/s")


def start(cloud: Path, out: Path, env_extra: dict[str, str]) -> dict[str, Any]:
    """Starts one predict run; returns its handle (the process and its output files)."""
    env = dict(os.environ, **env_extra)
    env.setdefault("PYTHONPATH", str(ROOT))
    # Not --quiet: its summary line (stdout) gives the prediction's own seconds.
    cmd = [sys.executable, "-m", "jaxnormals", "predict", str(cloud), "-o", str(out)]
    stdout, stderr = tempfile.TemporaryFile("w+"), tempfile.TemporaryFile("w+")
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, env=env, stdout=stdout, stderr=stderr)
    return {"proc": proc, "stdout": stdout, "stderr": stderr, "t0": t0}


def wait_any(handles: dict[str, dict[str, Any]]) -> tuple[str, dict[str, Any]]:
    """Waits for whichever run of `handles` ends first; (its name, its figures)."""
    pid, status, usage = os.wait4(-1, 0)  # the child's own resource usage
    name = next(n for n, h in handles.items() if h["proc"].pid == pid)
    return name, finish(handles.pop(name), status, usage)


def finish(handle: dict[str, Any], status: int, usage: Any) -> dict[str, Any]:
    """A finished run's rusage figures (seconds, counts, MiB) and its own summary."""
    proc = handle["proc"]
    wall = time.perf_counter() - handle["t0"]
    proc.returncode = os.waitstatus_to_exitcode(status)
    texts = []
    for f in (handle["stdout"], handle["stderr"]):
        f.seek(0)
        texts.append(f.read())
        f.close()
    figures: dict[str, Any] = {
        "returncode": proc.returncode, "wall_s": wall, "user_s": usage.ru_utime,
        "sys_s": usage.ru_stime, "minor_faults": usage.ru_minflt,
        "voluntary_cs": usage.ru_nvcsw, "involuntary_cs": usage.ru_nivcsw,
        "max_rss_mib": usage.ru_maxrss / 1024}
    match = SUMMARY.search(texts[0])
    if match:
        figures.update(predict_s=float(match.group(1)), points_per_s=int(match.group(2)))
    if proc.returncode:
        figures["stderr"] = texts[1][-400:]
    return figures


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cloud", default=None, help="an (N, 3) .npy cloud to predict")
    p.add_argument("--mesh", default=None, help="else: a mesh to sample --points from")
    p.add_argument("--points", type=int, default=50_000)
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--variants", default=",".join(VARIANTS))
    p.add_argument("--parallel", action="store_true",
                   help="start a round's runs at once (CPU seconds, faults and memory stay "
                        "per run; wall times then share the cores)")
    p.add_argument("--out", default=None, help="JSON lines file (appended)")
    args = p.parse_args()
    names = args.variants.split(",")
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        raise SystemExit(f"unknown --variants {unknown}; known: {', '.join(VARIANTS)}")
    names = [n for n in names if Path(VARIANTS[n].get("LD_PRELOAD", "/")).exists()]
    lines = []
    with tempfile.TemporaryDirectory() as tmp:
        cloud = Path(args.cloud) if args.cloud else Path(tmp) / "cloud.npy"
        if not args.cloud:
            np.save(cloud, test_cloud(args.mesh, args.points))
        points = int(np.load(cloud, mmap_mode="r").shape[0])
        for rnd in range(args.rounds):
            shift = rnd % len(names)
            order = names[shift:] + names[:shift]
            groups = [order] if args.parallel else [[n] for n in order]
            for group in groups:  # a group's runs go at once
                handles = {n: start(cloud, Path(tmp) / f"out-{n}.npy", VARIANTS[n])
                           for n in group}
                while handles:
                    name, figures = wait_any(handles)
                    line = {"variant": name, "round": rnd, "points": points,
                            "parallel": len(group), "env": VARIANTS[name], **figures}
                    print(json.dumps(line), flush=True)
                    lines.append(line)
    summaries = []
    for name in names:
        runs = [ln for ln in lines if ln["variant"] == name]  # a stopped run has rusage too
        keys = [k for k, v in runs[0].items() if isinstance(v, int | float)
                and k not in ("round", "points", "returncode", "parallel")] if runs else []
        summaries.append({"summary": name, "runs": len(runs), "points": points,
                          "completed": sum(r["returncode"] == 0 for r in runs),
                          "median": {k: statistics.median(r[k] for r in runs if k in r)
                                     for k in keys}})
    for s in summaries:
        print(json.dumps(s), flush=True)
    if args.out:
        with open(args.out, "a") as f:
            for line in lines + summaries:
                f.write(json.dumps(line) + "\n")


if __name__ == "__main__":
    main()
