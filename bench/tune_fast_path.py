"""Choose the fast path's threshold on validation clouds (never on a test split).

    python bench/tune_fast_path.py --ckpt runs/knn1 --data data/varied

For every cloud of the list, the network's normals (fast path off) and the PCA normals and
surface variations of the fast path's neighbourhoods are computed once at the first
`--points` `.pidx` points; each threshold's result is then the PCA normal where the
variation is below it and the network's elsewhere (exactly what `predict_normals` returns,
since knn patches do not depend on which points go to the network). Prints one JSON line
per threshold (mean over clouds of the per-cloud angle RMSE, its change against the network
alone, the share of points on the fast path) and the largest threshold whose mean stays
within `--tolerance` of the network's.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from jaxnormals import baselines, io, predict

THRESHOLDS = (0.0005, 0.001, 0.002, 0.004, 0.008, 0.012, 0.016, 0.024, 0.032, 0.04, 0.048,
              0.064)


def _angles(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    cos = np.abs(np.sum(a * b, 1)) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
    return np.degrees(np.arccos(np.clip(cos, 0, 1)))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--ckpt", required=True)
    p.add_argument("--data", required=True)
    p.add_argument("--list", default="validationset_whitenoise.txt")
    p.add_argument("--points", type=int, default=500, help=".pidx points per cloud")
    p.add_argument("--tolerance", type=float, default=0.005,
                   help="allowed relative increase of the mean RMSE (0.005 = 0.5%%)")
    args = p.parse_args()
    model = predict.resolve_model(None if args.ckpt == "default" else args.ckpt)
    k = model.config.inference.fast_neighbours
    network, fast, variations = [], [], []
    for name in io.read_shape_list(f"{args.data}/{args.list}"):
        cloud = io.read_pcpnet_cloud(args.data, name)
        query = cloud.pidx[:args.points]
        truth = cloud.normals[query]
        network.append(_angles(predict.predict_normals(model, cloud.points, query,
                                                       fast_variation=0.0), truth))
        normals, variation = baselines.pca_with_variation(cloud.points, query, k=k)
        fast.append(_angles(normals, truth))
        variations.append(variation)

    def mean_rmse(errors):
        return float(np.mean([np.sqrt(np.mean(e ** 2)) for e in errors]))

    full = mean_rmse(network)
    best = 0.0
    for t in THRESHOLDS:
        mixed = [np.where(v < t, f, n) for n, f, v in zip(network, fast, variations, strict=True)]
        value = mean_rmse(mixed)
        share = float(np.mean(np.concatenate(variations) < t))
        print(json.dumps({"threshold": t, "mean_rmse": round(value, 4),
                          "network_rmse": round(full, 4),
                          "change": round(value / full - 1, 4), "fast_share": round(share, 4)}))
        if value <= full * (1 + args.tolerance):
            best = t
    print(json.dumps({"chosen_threshold": best, "tolerance": args.tolerance,
                      "clouds": len(network), "points_per_cloud": args.points}))


if __name__ == "__main__":
    main()
