"""Choose the fast path's thresholds on validation clouds (never on a test split).

    python bench/tune_fast_path.py --ckpt runs/knn1 --data data/varied
    python bench/tune_fast_path.py --ckpt default --data data/varied --tier wide

For every cloud of the list, the network's normals (fast path off) and the PCA normals and
surface variations of both fast-path neighbourhoods (`inference.fast_neighbours` and
`inference.wide_neighbours` points) are computed once at the first `--points` `.pidx`
points. A threshold's result is then exactly what `inference.cloud_normals` returns with
that threshold and the shared tier off (``--set inference.share_angle=0``), since knn
patches do not depend on which points go to the network:

- ``--tier fast``: the PCA normal of the small neighbourhood where its variation is below
  the threshold, the network's elsewhere (the wide tier off);
- ``--tier wide``: the small tier at the model's ``fast_variation`` (or `--fast-variation`),
  then the PCA normal of the wide neighbourhood where its variation is below the threshold,
  the network's elsewhere.

Prints one JSON line per threshold (mean over clouds of the per-cloud angle RMSE, its
change against the network alone, the share of points on the fast path, and the change per
group of clouds: density and noise read from the names) and the largest threshold whose mean
stays within `--tolerance` of the network's.
"""

from __future__ import annotations

import argparse
import json
import re

import numpy as np

from jaxnormals import baselines, inference, io
from jaxnormals.options import PredictOptions

THRESHOLDS = (0.0005, 0.001, 0.002, 0.004, 0.008, 0.012, 0.016, 0.024, 0.032, 0.04, 0.048,
              0.064)


def _angles(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    cos = np.abs(np.sum(a * b, 1)) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
    return np.degrees(np.arccos(np.clip(cos, 0, 1)))


def _group(name: str) -> str:
    """'25k noise 1.00e-02' from 'skull25k_noise_white_1.00e-02' (density, noise)."""
    density = re.search(r"(300k|100k|25k|10k|5k)(?=_|$)", name)
    noise = re.search(r"noise_white_([0-9.e+-]+)", name)
    return f"{density.group(1) if density else '?'} noise {noise.group(1) if noise else '0'}"


def _rmse(errors: np.ndarray) -> float:
    return float(np.sqrt(np.mean(errors ** 2)))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--ckpt", required=True)
    p.add_argument("--data", required=True)
    p.add_argument("--list", default="validationset_whitenoise.txt")
    p.add_argument("--points", type=int, default=500, help=".pidx points per cloud")
    p.add_argument("--tier", choices=("fast", "wide"), default="fast")
    p.add_argument("--fast-variation", type=float, default=None,
                   help="--tier wide: the small tier's threshold (default: the model's)")
    p.add_argument("--wide-neighbours", type=int, default=None,
                   help="the wide tier's neighbourhood (default: the model's)")
    p.add_argument("--tolerance", type=float, default=0.005,
                   help="allowed relative increase of the mean RMSE (0.005 = 0.5%%)")
    args = p.parse_args()
    model = inference.resolve_model(None if args.ckpt == "default" else args.ckpt)
    exact = PredictOptions(preset="exact")  # the network at every point
    settings = model.config.inference
    small = settings.fast_variation if args.fast_variation is None else args.fast_variation
    wide_k = args.wide_neighbours or settings.wide_neighbours
    names = io.read_shape_list(f"{args.data}/{args.list}")
    network, fast, fast_var, wide, wide_var = [], [], [], [], []
    for name in names:
        cloud = io.read_pcpnet_cloud(args.data, name)
        query = cloud.pidx[:args.points]
        truth = cloud.normals[query]
        network.append(_angles(inference.cloud_normals(model, cloud.points, exact,
                                                       query_indices=query).normals, truth))
        for k, normals_out, variation_out in ((settings.fast_neighbours, fast, fast_var),
                                              (wide_k, wide, wide_var)):
            normals, variation = baselines.pca_with_variation(
                cloud.points, query, k=min(k, len(cloud.points)), workers=-1)
            normals_out.append(_angles(normals, truth))
            variation_out.append(variation)

    groups = sorted(set(map(_group, names)))
    full = [_rmse(e) for e in network]
    full_mean = float(np.mean(full))
    best = 0.0
    for t in THRESHOLDS:
        if args.tier == "fast":
            taken = [v < t for v in fast_var]
            mixed = [np.where(f, a, n) for f, a, n in zip(taken, fast, network, strict=True)]
        else:
            first = [v < small for v in fast_var]
            second = [~f & (v < t) for f, v in zip(first, wide_var, strict=True)]
            taken = [f | s for f, s in zip(first, second, strict=True)]
            mixed = [np.where(f, a, np.where(s, w, n)) for f, s, a, w, n in
                     zip(first, second, fast, wide, network, strict=True)]
        values = [_rmse(e) for e in mixed]
        value = float(np.mean(values))
        per_group = {}
        for g in groups:
            idx = [i for i, n in enumerate(names) if _group(n) == g]
            per_group[g] = round(float(np.mean([values[i] for i in idx]))
                                 / float(np.mean([full[i] for i in idx])) - 1, 4)
        print(json.dumps({"tier": args.tier, "threshold": t, "mean_rmse": round(value, 4),
                          "network_rmse": round(full_mean, 4),
                          "change": round(value / full_mean - 1, 4),
                          "fast_share": round(float(np.mean(np.concatenate(taken))), 4),
                          "change_per_group": per_group}))
        if value <= full_mean * (1 + args.tolerance):
            best = t
    print(json.dumps({"tier": args.tier, "chosen_threshold": best,
                      "fast_variation": small if args.tier == "wide" else None,
                      "wide_neighbours": wide_k if args.tier == "wide" else None,
                      "tolerance": args.tolerance, "clouds": len(network),
                      "points_per_cloud": args.points}))


if __name__ == "__main__":
    main()
