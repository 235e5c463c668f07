"""Scores the shared tier's settings on whole-cloud predictions of a split.

    python bench/tune_shared_tier.py --data data/varied --testset validationset_whitenoise.txt \\
        --cache runs/share-cache --out bench/results/shared-tier-validation.jsonl

The shared tier acts only where the query is dense (a point's near cloud points are queried
too), so it is scored on predictions of every point of each cloud, not of its ``.pidx``
subset. Per cloud: the network's normal at every point (the shipped model, the ``exact``
preset; cached in ``--cache`` as it costs minutes), the fast path's tiers as
`inference.cloud_normals` runs them (`stages.run_tiers`), and then, for every (stride,
neighbours, min anchors, max angle) of the grid, exactly what `inference.cloud_normals`
returns with those settings (``--set inference.share_stride=S`` and the like; knn patches
depend on (seed, centre) alone, so the network's normals at the anchors and at the points
left to it are the ones cached). `--fast-variations` replays the fast path's threshold too
(0: the fast path off), each with and without the tier. Prints one JSON line per setting:
the mean over clouds of the per-cloud angle RMSE (all points, and the ``.pidx`` points of
the same whole-cloud prediction), its change against the default without the tier and
against the network everywhere, the change against the network per density (read from the
names), and the share of points the network still runs on.
"""

from __future__ import annotations

import argparse
import itertools
import json
import re
import time
from pathlib import Path

import numpy as np

from jaxnormals import inference, io, metrics
from jaxnormals.inference import sharing, stages
from jaxnormals.options import PredictOptions


def network_normals(model, cloud, cache: Path | None) -> np.ndarray:
    """The network's normals at every point (the exact preset: the fast path and the shared
    tier off), cached as ``<name>.npy``."""
    path = None if cache is None else cache / f"{cloud.name}.npy"
    if path is not None and path.exists():
        return np.load(path)
    normals = inference.cloud_normals(model, cloud.points,
                                      PredictOptions(preset="exact")).normals
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.save(path, normals)
    return normals


def flat_tiers(model_settings, fast_variation: float, num_points: int) -> list[tuple[int, float]]:
    """The flat-PCA stages `inference.cloud_normals` runs with ``--set
    inference.fast_variation=F`` (the wide tier at the model's threshold): [(neighbour count,
    variation threshold), ...], those whose threshold is 0 or whose neighbourhood the cloud
    of `num_points` points cannot fill left out."""
    s = PredictOptions(settings=(f"inference.fast_variation={fast_variation!r}",)).inference(
        model_settings)
    tiers = [(s.fast_neighbours, s.fast_variation), (s.wide_neighbours, s.wide_variation)]
    return [(k, t) for k, t in tiers if t > 0 and num_points >= k]


def density(name: str) -> str:
    """'25k' from 'skull25k_noise_white_1.00e-02'."""
    found = re.search(r"(300k|100k|25k|10k|5k)(?=_|$)", name)
    return found.group(1) if found else "?"


def rmse(pred, truth, rows=None) -> float:
    return metrics.rmse_deg(pred if rows is None else pred[rows],
                            truth if rows is None else truth[rows])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--ckpt", default="default")
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--testset", default="validationset_whitenoise.txt")
    p.add_argument("--match", default="", help="only clouds whose name matches this regex")
    p.add_argument("--cache", type=Path, default=None)
    p.add_argument("--strides", default="2,3,4")
    p.add_argument("--neighbours", default="8,16")
    p.add_argument("--min-anchors", default="1,2")
    p.add_argument("--max-angles", default="2,3,5,8,12")
    p.add_argument("--fast-variations", default=None,
                   help="fast-path thresholds to replay (0: off); default the model's")
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args()
    model = inference.resolve_model(None if args.ckpt == "default" else args.ckpt)
    names = [n for n in io.read_shape_list(args.data / args.testset)
             if re.search(args.match, n)]
    grid = list(itertools.product(*[[float(v) if "." in v else int(v) for v in a.split(",")]
                                   for a in (args.strides, args.neighbours, args.min_anchors,
                                             args.max_angles)]))
    inference_config = model.config.inference
    fast_variations = [inference_config.fast_variation] if args.fast_variations is None else [
        float(v) for v in args.fast_variations.split(",")]
    # Per setting ((fast_variation, None) = the fast path alone), per cloud:
    # (rmse, rmse at .pidx, network share).
    scores: dict[tuple, list] = {(f, g): [] for f in fast_variations for g in [None] + grid}
    network_rows = []
    for i, name in enumerate(names):
        start = time.perf_counter()
        cloud = io.read_pcpnet_cloud(args.data, name, require_normals=True)
        truth = cloud.normals
        network = network_normals(model, cloud, args.cache)
        sampler = model.sampler(cloud.points)
        tree, query = sampler.tree, np.arange(len(cloud.points))
        pidx = cloud.pidx
        network_rows.append((rmse(network, truth), rmse(network, truth, pidx)))
        for fast in fast_variations:
            tiers = flat_tiers(inference_config, fast, len(query))
            default = network.copy()
            taken, _ = stages.run_tiers(sampler.points, query, tiers, default, tree=tree)
            scores[(fast, None)].append((rmse(default, truth), rmse(default, truth, pidx),
                                         1.0 - taken.mean()))
            positions = np.flatnonzero(~taken)
            for stride in sorted({g[0] for g in grid}):
                anchors = sharing.anchor_positions(tree, query[positions], stride)
                is_anchor = np.zeros(positions.size, dtype=bool)
                is_anchor[anchors] = True
                rest = positions[~is_anchor]
                for k in sorted({g[1] for g in grid}):
                    means, counts, min_cos = sharing.anchor_agreement(
                        sampler.points, tree, query[rest], query[positions[anchors]],
                        network[positions[anchors]], neighbours=k)
                    for (s, kk, a, angle) in grid:
                        if (s, kk) != (stride, k):
                            continue
                        shared = sharing.agrees(counts, min_cos, min_anchors=a,
                                                max_angle=angle)
                        out = default.copy()
                        out[rest[shared]] = means[shared]
                        network_share = (positions.size - shared.sum()) / query.size
                        scores[(fast, (s, kk, a, angle))].append(
                            (rmse(out, truth), rmse(out, truth, pidx), network_share))
        print(f"[{i + 1}/{len(names)}] {name}: {len(query)} points, "
              f"{time.perf_counter() - start:.1f} s", flush=True)
    network_rows = np.asarray(network_rows)
    base = network_rows.mean(axis=0)
    densities = [density(n) for n in names]
    lines = [{"setting": "network", "rmse": base[0], "rmse_pidx": base[1]}]
    for (fast, g), rows in scores.items():
        rows = np.asarray(rows)
        r = rows.mean(axis=0)
        alone = np.asarray(scores[(fast, None)]).mean(axis=0)
        setting = {"fast_variation": fast}
        if g is not None:
            setting.update(zip(("stride", "neighbours", "min_anchors", "max_angle"), g,
                               strict=True))
        per_density = {}
        for d in sorted(set(densities)):
            picked = [j for j, dd in enumerate(densities) if dd == d]
            per_density[d] = round(float(rows[picked, 0].mean()
                                         / network_rows[picked, 0].mean() - 1), 4)
        lines.append({"setting": setting, "rmse": r[0], "rmse_pidx": r[1],
                      "network_share": r[2], "vs_fast_path_alone": r[0] / alone[0] - 1,
                      "vs_network": r[0] / base[0] - 1,
                      "pidx_vs_network": r[1] / base[1] - 1,
                      "vs_network_per_density": per_density})
    text = "\n".join(json.dumps({k: round(v, 4) if isinstance(v, float) else v
                                 for k, v in line.items()}) for line in lines)
    print(text)
    if args.out is not None:
        args.out.write_text(json.dumps({"data": str(args.data), "testset": args.testset,
                                        "match": args.match, "clouds": names}) + "\n" + text + "\n")


if __name__ == "__main__":
    main()
