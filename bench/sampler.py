"""Benchmark of the patch sampler: patches per second on a 100k-point (or larger) cloud.

Builds a noisy unit sphere of 100k points (``--points``) with its analytic normals (NumPy only),
then times ``PatchSampler.sample`` (patches, point normals, centre normals and LPFC
labels) for batches of 64 random centres, at one scale (0.05) and at three scales
(0.01, 0.03, 0.05), K = 500. The figure is the median over repeated runs after a
warm-up. Prints one JSON line per configuration:

    {"figure": "sampler_patches_per_s", "config": "single-0.05", "value": ...,
     "unit": "patches/s", "fraction_of_floor": null, "machine": "..."}

Mean ball sizes go to stderr, for comparing the load with other clouds.
Reference (PCPNet's loader on the same 2-core machine): ~7,700 patches/s at r = 0.05,
~3,100 patches/s for three radii.

Usage: ``python bench/sampler.py [--points 1000000] [--repeats 9] [--batches 20]
[--workers 1] [--reference]``; ``--reference`` times the exact enumeration of every ball
(the rule used for balls the cell-grid rejection sampler does not take).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import numpy as np

from jaxnormals.sampling import PatchSampler


def machine() -> str:
    """CPU model, its widest matrix/vector feature and core count, e.g. ``AMD EPYC (AVX2
    only), 2 cores, numpy 2.4.6``: the kinds these machines come in differ in speed and in
    the last bits of float32 results, so every figure names its kind."""
    model, flags = platform.processor() or platform.machine(), set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name") and not flags:
                    model = line.split(":", 1)[1].strip()
                elif line.startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
                    break
    except OSError:
        pass
    return f"{model}{cpu_kind(flags)}, {os.cpu_count()} cores, numpy {np.__version__}"


def cpu_kind(flags: set[str]) -> str:
    """" (AMX)", " (AVX512-BF16)", " (AVX-512)", " (AVX2 only)" or "" from /proc/cpuinfo's
    flags."""
    for flag, kind in (("amx_tile", "AMX"), ("avx512_bf16", "AVX512-BF16"),
                       ("avx512f", "AVX-512"), ("avx2", "AVX2 only")):
        if flag in flags:
            return f" ({kind})"
    return ""


def noisy_sphere(n: int, *, sigma: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """n points on the unit sphere plus Gaussian noise; the clean radial normals.

    Args:
      n: number of points.
      sigma: noise standard deviation, as a fraction of the bounding-box diagonal.
      seed: NumPy seed.
    Returns:
      points (n, 3) float32 and unit normals (n, 3) float32.
    """
    rng = np.random.default_rng(seed)
    nrm = rng.normal(size=(n, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    pts = nrm + rng.normal(scale=sigma * 2 * np.sqrt(3), size=nrm.shape)
    return pts.astype(np.float32), nrm.astype(np.float32)


def patches_per_s(sampler: PatchSampler, *, batch: int, batches: int, repeats: int,
                  seed: int) -> float:
    """Median over ``repeats`` runs of ``batches`` batches, after a warm-up run."""
    rng = np.random.default_rng(seed)
    n = sampler.num_cloud_points
    centres = [rng.integers(0, n, batch) for _ in range(batches)]
    rates = []
    for run in range(repeats + 1):
        t0 = time.perf_counter()
        for c in centres:
            sampler.sample(c, rng)
        dt = time.perf_counter() - t0
        if run:  # run 0 is the warm-up
            rates.append(batch * batches / dt)
    return float(np.median(rates))


def main(argv: list[str] | None = None) -> None:
    """Runs both configurations and prints their JSON lines."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--points", type=int, default=100_000)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--batches", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--reference", action="store_true",
                    help="enumerate every ball with cKDTree (no rejection sampling on the "
                         "cell grids): the sampler before the dense-cloud speed-up")
    args = ap.parse_args(argv)
    pts, nrm = noisy_sphere(args.points, sigma=0.00125, seed=0)
    info = machine()
    for config, scales in [("single-0.05", [0.05]), ("multi-0.01,0.03,0.05", [0.01, 0.03, 0.05])]:
        sampler = PatchSampler(pts, nrm, scales=scales, num_points=500, workers=args.workers)
        if args.reference:
            sampler._grids = ()  # every ball takes the exact (enumerating) path
        probe = np.random.default_rng(1).integers(0, args.points, 256)
        sizes = [len(x) for x in sampler._tree.query_ball_point(
            np.repeat(pts[probe], len(scales), 0), np.tile(sampler.radii, probe.size))]
        sizes = np.asarray(sizes).reshape(probe.size, len(scales)).mean(axis=0)
        print(f"{config}: mean points per ball {np.round(sizes).astype(int).tolist()}",
              file=sys.stderr)
        value = patches_per_s(sampler, batch=args.batch, batches=args.batches,
                              repeats=args.repeats, seed=2)
        print(json.dumps({"figure": "sampler_patches_per_s", "config": config,
                          "value": round(value, 1), "unit": "patches/s",
                          "fraction_of_floor": None, "machine": info}), flush=True)


if __name__ == "__main__":
    main()
