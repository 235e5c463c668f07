"""Time and memory of `jaxnormals.plots.cloud_picture` (what ``jaxnormals predict --picture``
draws) on large random clouds: one JSON line per cloud size.

    python bench/picture.py --points 1000000,10000000 --out bench/results/DATE-picture.jsonl

Each cloud is N points of a unit sphere with a little noise, their normals and random
sources among three names; the picture is drawn twice: the first call is timed (it imports
matplotlib, as ``jaxnormals predict --picture`` does), the second traced: ``peak_traced_mb``
is the peak of the memory allocated while drawing (`tracemalloc`: NumPy's arrays and Python
objects; the cloud itself excluded, Agg's own small canvas not counted).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np


def measure(n: int, *, seed: int = 0) -> dict:
    """Draws the picture of an n-point cloud; returns the JSON line's fields."""
    from jaxnormals import plots

    rng = np.random.default_rng(seed)
    normals = rng.normal(size=(n, 3)).astype(np.float32)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    points = normals + rng.normal(scale=0.002, size=(n, 3)).astype(np.float32)
    sources = rng.integers(0, 3, n, dtype=np.int8)
    times = []
    with tempfile.TemporaryDirectory() as tmp:
        for traced in (False, True):   # time the first (untraced), trace the second
            if traced:
                tracemalloc.start()
            start = time.perf_counter()
            out = plots.cloud_picture(Path(tmp) / "p.png", points, normals, sources=sources,
                                      source_names=("network", "shared", "flat PCA"))
            times.append(time.perf_counter() - start)
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        size = os.path.getsize(out)
    return {"bench": "picture", "points": n, "drawn": min(n, plots.CLOUD_MAX_POINTS),
            "seconds": round(times[0], 2), "peak_traced_mb": round(peak / 2**20),
            "png_kb": round(size / 1000), "machine": _cpu_name(), "cpus": os.cpu_count()}


def _cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            return next(line.split(":", 1)[1].strip() for line in f
                        if line.startswith("model name"))
    except (OSError, StopIteration):
        return platform.machine()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", default="1000000,10000000",
                        help="comma-separated cloud sizes")
    parser.add_argument("--out", type=Path, help="append the JSON lines to this file")
    args = parser.parse_args(argv)
    for n in (int(v) for v in args.points.split(",")):
        line = json.dumps(measure(n))
        print(line, flush=True)
        if args.out is not None:
            with open(args.out, "a") as f:
                f.write(line + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
