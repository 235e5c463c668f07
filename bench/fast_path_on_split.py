"""The fast path's accuracy on an evaluated split, against the network alone.

    python evaluate.py --ckpt default --data data/m100k --out results/test/100k
    python bench/fast_path_on_split.py --results results/test/100k --data data/m100k

`evaluate.py` scores the network at every evaluated point; this script takes those per-point
errors (``per_cloud/<method>/<cloud>.npz``) and replaces them by the PCA error wherever the
fast path would have answered (the flat-PCA stages of `inference.cloud_normals`,
`stages.run_tiers`, at the model's thresholds: the 16-point and the wide neighbourhood's
surface variation below them), which is exactly `inference.cloud_normals` at those points
with the shared tier off (``--set inference.share_angle=0``; on a sparse query it has no
anchors anyway), since knn patches do not depend on which points go to the network.
``--wide-variation T`` scores the wide tier at T (``--set inference.wide_variation=T``; 0:
the small tier alone). Prints, per category, the
mean over clouds of the per-cloud angle RMSE of the network and of the default (fast path
on), the share of points on the fast path, and the Average's relative change as one JSON
line.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from jaxnormals import inference, io
from jaxnormals.evaluation import read_categories
from jaxnormals.inference import stages
from jaxnormals.options import PredictOptions


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--results", type=Path, required=True, help="an evaluate.py --out folder")
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--testset", default="testset_all.txt")
    p.add_argument("--method", default="jaxnormals_shipped",
                   help="the per_cloud folder of the model (default: the shipped model's)")
    p.add_argument("--ckpt", default="default", help="the model whose thresholds are used")
    p.add_argument("--wide-variation", type=float, default=None,
                   help="the wide tier's threshold instead of the model's (0 = off)")
    args = p.parse_args()
    config = inference.resolve_model(None if args.ckpt == "default" else args.ckpt).config
    changes = () if args.wide_variation is None else (
        f"inference.wide_variation={args.wide_variation!r}",)
    settings = PredictOptions(settings=changes).inference(config.inference)
    names = io.read_shape_list(args.data / args.testset)
    rows = {}
    for name in names:
        record = np.load(args.results / "per_cloud" / args.method / f"{name}.npz")
        query, network = record["query_indices"], record["errors_deg"].astype(np.float64)
        cloud = io.read_pcpnet_cloud(args.data, name)
        tiers = [(k, t) for k, t in ((settings.fast_neighbours, settings.fast_variation),
                                     (settings.wide_neighbours, settings.wide_variation))
                 if t > 0 and len(cloud.points) >= k]
        normals = np.zeros((query.size, 3), np.float32)
        flat, _ = stages.run_tiers(cloud.points, query, tiers, normals)
        truth = cloud.normals[query].astype(np.float64)
        cos = np.abs(np.sum(normals * truth, 1)) / np.linalg.norm(truth, axis=1)
        pca = np.degrees(np.arccos(np.clip(cos, 0, 1)))
        fast = np.where(flat, pca, network)
        rows[name] = (np.sqrt(np.mean(network ** 2)), np.sqrt(np.mean(fast ** 2)), flat.mean())
    table = {}
    for category, clouds in read_categories(args.data, names).items():
        values = np.array([rows[c] for c in clouds])
        table[category] = [round(float(v), 3) for v in values.mean(axis=0)]
        print(f"{category:10s} network {table[category][0]:6.2f}  default {table[category][1]:6.2f}"
              f"  fast share {table[category][2]:6.1%}")
    average = np.mean([v for v in table.values()], axis=0)
    print(json.dumps({"results": str(args.results),
                      "threshold": settings.fast_variation,
                      "wide_variation": settings.wide_variation,
                      "network_average": round(float(average[0]), 3),
                      "default_average": round(float(average[1]), 3),
                      "change": round(float(average[1] / average[0] - 1), 4),
                      "fast_share": round(float(average[2]), 4), "categories": table}))


if __name__ == "__main__":
    main()
