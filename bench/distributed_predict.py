"""One cloud predicted by one process and by P processes on localhost: wall time, equality.

    python bench/distributed_predict.py --points 20000 --processes 2

Writes a cloud of N points (a plane beside a sphere: the fast path's and the network's),
runs ``jaxnormals predict`` on it once in one process and once in P processes started with
``--distributed 127.0.0.1:PORT,P,I`` (process 0 the coordinator), and prints one JSON
line: the wall time of each (process start, model load and compilation included, as a user
sees it), points/s, and whether the two output files are byte-identical. On a machine with
C cores the P processes share them (XLA's thread pools are not split): a speed-up needs
hosts or devices beyond one process's, this measures the overhead and checks the result.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def cloud(n: int, seed: int = 0) -> np.ndarray:
    """(n, 3) float32: half a plane square, half a unit sphere beside it."""
    rng = np.random.default_rng(seed)
    plane = np.c_[rng.uniform(-1, 1, size=(n // 2, 2)), np.zeros(n // 2)]
    sphere = rng.normal(size=(n - n // 2, 3))
    sphere = sphere / np.linalg.norm(sphere, axis=1, keepdims=True) + [3.0, 0, 0]
    return np.concatenate([plane, sphere]).astype(np.float32)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def timed(commands: list[list[str]], env: dict[str, str]) -> float:
    """Wall seconds until every command (started together) has finished successfully."""
    start = time.perf_counter()
    procs = [subprocess.Popen(c, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                              text=True) for c in commands]
    errors = [p.communicate()[1] for p in procs]
    seconds = time.perf_counter() - start
    for p, err in zip(procs, errors, strict=True):
        if p.returncode != 0:
            raise SystemExit(f"{' '.join(p.args)} failed:\n{err[-3000:]}")
    return seconds


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--points", type=int, default=20000)
    p.add_argument("--processes", type=int, default=2)
    p.add_argument("--ckpt", default="default", help="the model (default: shipped weights)")
    p.add_argument("--extra", default="", help="more predict options, e.g. '--seed 1'")
    args = p.parse_args(argv)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "cloud.xyz"
        np.savetxt(src, cloud(args.points), fmt="%.6f")
        base = [sys.executable, "-m", "jaxnormals", "predict", str(src), "--model", args.ckpt,
                "-q", *args.extra.split()]
        one = timed([[*base, "-o", str(Path(tmp) / "one.xyz")]], env)
        port = free_port()
        many = timed([[*base, "-o", str(Path(tmp) / "many.xyz"), "--distributed",
                       f"127.0.0.1:{port},{args.processes},{i}"]
                      for i in range(args.processes)], env)
        same = (Path(tmp) / "one.xyz").read_bytes() == (Path(tmp) / "many.xyz").read_bytes()
    print(json.dumps({"points": args.points, "processes": args.processes, "ckpt": args.ckpt,
                      "cores": os.cpu_count(), "one_process_s": round(one, 2),
                      "processes_s": round(many, 2),
                      "one_process_points_per_s": round(args.points / one, 1),
                      "processes_points_per_s": round(args.points / many, 1),
                      "identical_output": same}))


if __name__ == "__main__":
    main()
