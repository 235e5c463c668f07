"""End to end: a cloud sampled from a mesh through `jaxnormals predict`, timed.

    python bench/predict_end_to_end.py                        # 1M points from bunny.ply
    python bench/predict_end_to_end.py --points 10000000 --no-full

Prints one JSON line: the command's wall time, points/s and peak resident memory (the
predict process alone, from its rusage), the share of points the fast path took, and the
accuracy (angle RMSE in degrees against the mesh's face normals, at `--check` random points)
of the command's output against the network everywhere (the ``exact`` preset) on the same
points of the same cloud.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import trimesh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the package, as the predict command runs it

from jaxnormals.metrics import rmse_deg  # noqa: E402


def noisy_cloud(mesh_path: Path, points: int, noise: float, rng: np.random.Generator
                ) -> tuple[np.ndarray, np.ndarray]:
    """`points` samples of a mesh's surface with Gaussian noise of sigma `noise` times its
    bounding-box diagonal: (points, 3) float64 positions and their faces' (points, 3) unit
    normals."""
    mesh = trimesh.load(mesh_path, force="mesh", process=False)
    pts, face = trimesh.sample.sample_surface(mesh, points, seed=rng)
    diag = float(np.linalg.norm(pts.max(0) - pts.min(0)))
    return pts + rng.standard_normal(pts.shape) * noise * diag, np.asarray(mesh.face_normals)[face]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--mesh", type=Path, default=ROOT.parent / "shared/meshes/train/bunny.ply")
    p.add_argument("--points", type=int, default=1_000_000)
    p.add_argument("--noise", type=float, default=0.0,
                   help="Gaussian noise sigma, a fraction of the bounding-box diagonal")
    p.add_argument("--ckpt", default="default")
    p.add_argument("--check", type=int, default=5000, help="points checked for accuracy")
    p.add_argument("--no-full", action="store_true", help="skip the full-network comparison")
    p.add_argument("--workdir", type=Path, default=None, help="keep the clouds here")
    p.add_argument("--predict-args", default="",
                   help="more arguments of the predict command, e.g. '--preset fast'")
    args = p.parse_args()

    work = Path(args.workdir or tempfile.mkdtemp(prefix="jaxnormals-e2e-"))
    work.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    pts, truth = noisy_cloud(args.mesh, args.points, args.noise, rng)
    cloud = work / f"cloud{args.points}.npy"
    np.save(cloud, pts.astype(np.float32))
    out = work / f"out{args.points}.npy"
    # Not --quiet: the summary lines are read from stdout (the progress bar goes to stderr).
    command = [sys.executable, "-m", "jaxnormals", "predict", str(cloud), "-o", str(out)]
    if args.ckpt != "default":
        command += ["--model", args.ckpt]
    command += args.predict_args.split()
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True, cwd=ROOT)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if done.returncode != 0:
        sys.exit(f"predict failed ({done.returncode}): {done.stderr[-2000:]}")
    normals = np.load(out)[:, 3:6]
    check = rng.choice(args.points, size=min(args.check, args.points), replace=False)
    record = {
        "bench": "predict_end_to_end", "mesh": args.mesh.stem, "points": args.points,
        "noise": args.noise, "ckpt": args.ckpt, "predict_args": args.predict_args,
        "wall_s": round(wall, 1),
        "points_per_s": round(args.points / wall),
        "peak_rss_mb": round(after.ru_maxrss / 1024),  # the largest child so far
        "user_s": round(after.ru_utime - before.ru_utime, 1),
        "system_s": round(after.ru_stime - before.ru_stime, 1),
        "summary": done.stdout.strip().splitlines()[-2:],
        "fast_rmse_deg": round(rmse_deg(normals[check], truth[check]), 3),
    }
    if not args.no_full:
        from jaxnormals import inference
        from jaxnormals.options import PredictOptions

        model = inference.resolve_model(None if args.ckpt == "default" else args.ckpt)
        full = inference.cloud_normals(model, pts, PredictOptions(preset="exact"),
                                       query_indices=check).normals
        record["full_rmse_deg"] = round(rmse_deg(full, truth[check]), 3)
        record["fast_vs_full_rmse_deg"] = round(rmse_deg(normals[check], full), 3)
    record["cpus"] = os.cpu_count()
    print(json.dumps(record))


if __name__ == "__main__":
    main()
