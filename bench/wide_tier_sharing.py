"""The wide flat-PCA tier's test shared from anchors against the test at every point.

    python bench/wide_tier_sharing.py                    # 1M points of bunny.ply, noise 0.001

On a noisy cloud sampled from a mesh, at every point: the shared verdict
(`sharing.share_flat` with the shipped share_* settings, the PCA of `--neighbours` points
at the anchors) and, at `--check` random points, the test at every point
(`baselines.pca_with_variation`). Prints one JSON line: the share of points each calls
flat, how often they agree, the angle RMSE (degrees, against the mesh's face normals) at the
points each takes, the angle between their normals where both take a point, and the seconds
of each (the test at every point extrapolated from the checked points).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parent))
from predict_end_to_end import noisy_cloud  # noqa: E402  (bench/predict_end_to_end.py)
from sampler import machine  # noqa: E402  (bench/sampler.py)

from jaxnormals import baselines  # noqa: E402
from jaxnormals.config import InferenceConfig  # noqa: E402
from jaxnormals.inference import sharing  # noqa: E402
from jaxnormals.metrics import angle_errors_deg, rmse_deg  # noqa: E402
from jaxnormals.sampling import leaf_rank  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--mesh", type=Path, default=ROOT.parent / "shared/meshes/train/bunny.ply")
    p.add_argument("--points", type=int, default=1_000_000)
    p.add_argument("--noise", type=float, default=0.001,
                   help="Gaussian noise sigma, a fraction of the bounding-box diagonal")
    p.add_argument("--neighbours", type=int, default=512)
    p.add_argument("--variation", type=float, default=0.016, help="the fast preset's")
    p.add_argument("--check", type=int, default=100_000)
    args = p.parse_args()

    rng = np.random.default_rng(0)
    pts, truth = noisy_cloud(args.mesh, args.points, args.noise, rng)
    pts = pts.astype(np.float32)
    tree = cKDTree(pts)
    rank = leaf_rank(tree)
    every = np.arange(args.points)
    s = InferenceConfig(share_angle=16.0)  # the shipped share_* settings

    def test(centres: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        normals, variation = baselines.pca_with_variation(
            pts, centres, k=args.neighbours, tree=tree, workers=-1, rank=rank, checked=True)
        return normals, variation < args.variation

    start = time.perf_counter()
    normals, flat, shared = sharing.share_flat(
        pts, tree, every, lambda rows: test(every[rows]), stride=s.share_stride,
        neighbours=s.share_neighbours, min_anchors=s.share_min_anchors,
        max_angle=s.share_angle)
    shared_s = time.perf_counter() - start
    check = np.sort(rng.choice(args.points, size=min(args.check, args.points), replace=False))
    start = time.perf_counter()
    own_normals, own_flat = test(check)
    own_s = (time.perf_counter() - start) * args.points / check.size
    both = flat[check] & own_flat
    print(json.dumps({
        "bench": "wide_tier_sharing", "mesh": args.mesh.stem, "points": args.points,
        "noise": args.noise, "neighbours": args.neighbours, "variation": args.variation,
        "flat_shared": round(float(flat.mean()), 4),
        "flat_from_anchors": round(float(shared.mean()), 4),
        "flat_every_point": round(float(own_flat.mean()), 4),
        "same_verdict": round(float(np.mean(flat[check] == own_flat)), 4),
        "rmse_shared_deg": round(rmse_deg(normals[flat], truth[flat]), 3),
        "rmse_every_point_deg": round(rmse_deg(own_normals[own_flat], truth[check][own_flat]),
                                      3),
        "angle_between_p50_p99_deg": [round(float(q), 3) for q in np.quantile(
            angle_errors_deg(normals[check][both], own_normals[both]), [0.5, 0.99])],
        "shared_s": round(shared_s, 1), "every_point_s": round(own_s, 1),
        "machine": machine()}))


if __name__ == "__main__":
    main()
