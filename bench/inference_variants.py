"""Inference-time variants of a trained model, scored at the `.pidx` points of validation
clouds: what averaging or filtering the network's normals buys without training.

Variants (every normal sign-aligned before a mean):
- ``network``: the model as shipped (the gate's scale, no tiers);
- ``ensemble:NAME``: the mean of the model's normal and another model's (``--other``);
- ``tta``: the mean over the model's own neighbour counts and two others (``--tta-neighbours``,
  each the first scale's count, the second kept at its ratio);
- ``frames`` (``--frames``): the network averaged over each patch's four right-handed PCA
  frames (``inference.frame_flips = 4``, `nets.apply_over_frames`; 4x the network), alone
  and with each gated filter below applied to its normals; ``frames, first scale``
  (``--first-scale-frames``): the first scale alone in the four frames
  (``inference.frame_scales = 0``; about 1.5x the network), alone and filtered likewise;
- ``NAME`` (``--normals NAME=DIR``): normals computed elsewhere, ``DIR/<cloud>.normals`` with
  one row per cloud point (as ``evaluate.py --normals`` reads them), scored at the same points;
- ``filter kK aA``: the mean of the network's normals at a point and its K nearest cloud
  points, counting only those within A degrees of the point's own (an angle-thresholded
  neighbour filter of the normal field); ``gated`` also blends it with the point's own normal
  by the gate's weight of the large scale (``p * filtered + (1 - p) * own``): both
  `inference.filtering.filter_normals`, the rule of the pipeline's filter stage (the gated
  form; weight 1 for the plain one).

The filter needs the network at every point's neighbours too (so ``--points`` centres cost
``--points * (1 + K)`` patches). Prints one table: the mean of per-cloud RMSE (degrees) over
all clouds, per point count, and per noise level; ``--out`` also writes it as JSON.

Usage: ``python bench/inference_variants.py --data data/varied --testset
validationset_whitenoise.txt [--ckpt default] [--other NAME=RUN ...] [--points 150]``
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from sampler import machine  # noqa: E402  (bench/sampler.py)

from jaxnormals import metrics  # noqa: E402
from jaxnormals.inference import filtering, resolve_model, run_network  # noqa: E402
from jaxnormals.io import read_pcpnet_cloud, read_shape_list  # noqa: E402

NOISE_TAGS = {"1.00e-02": "low", "5.00e-02": "med", "1.00e-01": "high"}
CATEGORIES = ("clean", "low", "med", "high", "gradient", "stripes")
# The point-count tags of the project's datasets, longest first: a stem such as
# "abc8_0000000725k" ends in "25k", not "5k".
SIZE_TAGS = ("300k", "100k", "50k", "25k", "10k", "5k", "3k")


def aligned(reference: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """`normals` (..., 3) with each sign flipped to face its `reference` (..., 3) row."""
    dot = np.sum(reference * normals, axis=-1, keepdims=True)
    return np.where(dot < 0, -normals, normals)


def groups_of(name: str) -> tuple[str, str]:
    """(point-count tag such as "100k" or "300k", PCPNet category) of a PCPNet-style name:
    the category is the noise level ("clean", "low", "med", "high") or the variable density
    of PCPNet's lists ("gradient" for ``_ddist_minmax``, "stripes" for
    ``_ddist_minmax_layers``)."""
    stem = re.split(r"_noise|_ddist", name)[0]
    size = next((tag for tag in SIZE_TAGS if stem.endswith(tag)), "?")
    if "_ddist_minmax_layers" in name:
        return size, "stripes"
    if "_ddist_minmax" in name:
        return size, "gradient"
    noise = next((level for tag, level in NOISE_TAGS.items() if tag in name), "clean")
    return size, noise


def stored_normals(folder: Path, cloud, query: np.ndarray) -> np.ndarray:
    """(Q, 3) rows `query` of ``folder/<cloud>.normals`` (one row per cloud point)."""
    path = folder / f"{cloud.name}.normals"
    rows = np.loadtxt(path, dtype=np.float64, ndmin=2)
    if rows.shape != cloud.points.shape:
        raise SystemExit(f"{path}: {rows.shape[0]} rows of {rows.shape[1]}, expected one "
                         f"'nx ny nz' row per point of the cloud ({cloud.points.shape[0]})")
    return rows[query]


def cloud_variants(model, others, cloud, args) -> dict[str, np.ndarray]:
    """Every variant's (Q, 3) normals at the cloud's first `args.points` `.pidx` points."""
    query = cloud.pidx[:args.points]
    k_max = max(args.filter_neighbours)
    _, around = cKDTree(cloud.points).query(cloud.points[query], k_max + 1)
    needed, inverse = np.unique(around, return_inverse=True)
    inverse = inverse.reshape(around.shape)
    pred = run_network(model, cloud.points, needed, name=cloud.name)
    field = pred.normals[inverse]  # (Q, 1 + k_max, 3); column 0 is the point itself
    own = field[:, 0]
    out = {"network": own}
    for name, folder in args.normals:
        out[name] = stored_normals(folder, cloud, query)
    for name, other in others.items():
        theirs = run_network(other, cloud.points, query, name=cloud.name).normals
        out[f"ensemble:{name}"] = own + aligned(own, theirs)
    if args.tta_neighbours:
        total = own.copy()
        for k in args.tta_neighbours:
            sampler = model.sampler(cloud.points, neighbours=k)
            total += aligned(own, run_network(model, cloud.points, query, sampler=sampler).normals)
        out["tta"] = total
    large = filtering.filter_weight(pred.scale_weights)[inverse[:, 0]]
    for k in args.filter_neighbours:
        for angle in args.filter_angles:
            around = field[:, 1:k + 1]
            out[f"filter k{k} a{angle:g}"] = filtering.filter_normals(
                own, around, np.ones(len(own)), angle)
            out[f"filter k{k} a{angle:g} gated"] = filtering.filter_normals(
                own, around, large, angle)
    frame_variants = {"frames": ()} if args.frames else {}
    if args.first_scale_frames:
        frame_variants["frames, first scale"] = (0,)
    for label, scales in frame_variants.items():
        settings = dataclasses.replace(model.config.inference, frame_flips=4,
                                       frame_scales=scales)
        pred4 = run_network(model, cloud.points, needed, name=cloud.name, settings=settings)
        field4 = pred4.normals[inverse]
        out[label] = field4[:, 0]
        large4 = filtering.filter_weight(pred4.scale_weights)[inverse[:, 0]]
        for k in args.filter_neighbours:
            for angle in args.filter_angles:
                out[f"{label} + filter k{k} a{angle:g} gated"] = filtering.filter_normals(
                    field4[:, 0], field4[:, 1:k + 1], large4, angle)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--testset", default="validationset_whitenoise.txt")
    p.add_argument("--ckpt", default="default")
    p.add_argument("--other", action="append", default=[], metavar="NAME=RUN",
                   help="another model for a two-model ensemble (repeatable)")
    p.add_argument("--normals", action="append", default=[], metavar="NAME=DIR",
                   help="also score DIR/<cloud>.normals, one row per point (repeatable)")
    p.add_argument("--points", type=int, default=150, help=".pidx points per cloud")
    p.add_argument("--tta-neighbours", type=int, nargs="*", default=[48, 80])
    p.add_argument("--filter-neighbours", type=int, nargs="+", default=[8, 12])
    p.add_argument("--filter-angles", type=float, nargs="+", default=[15, 25, 40])
    p.add_argument("--frames", action="store_true",
                   help="also the network averaged over the four PCA frames (4x its work)")
    p.add_argument("--first-scale-frames", action="store_true",
                   help="also the first scale alone averaged over the four PCA frames")
    p.add_argument("--out", type=Path, default=None, help="write the table as JSON here")
    args = p.parse_args()
    args.normals = [(name, Path(folder)) for name, folder in
                    (item.split("=", 1) for item in args.normals)]
    model = resolve_model(args.ckpt)
    others = {name: resolve_model(path) for name, path in
              (item.split("=", 1) for item in args.other)}
    names = read_shape_list(args.data / args.testset)
    per_cloud: dict[str, dict[str, float]] = {}
    start = time.time()
    for i, name in enumerate(names):
        cloud = read_pcpnet_cloud(args.data, name, require_normals=True)
        true = cloud.normals[cloud.pidx[:args.points]]
        for variant, normals in cloud_variants(model, others, cloud, args).items():
            per_cloud.setdefault(variant, {})[name] = metrics.rmse_deg(normals, true)
        print(f"{i + 1}/{len(names)} {name} {time.time() - start:.0f} s", file=sys.stderr)
    sizes = [tag for tag in SIZE_TAGS if any(groups_of(n)[0] == tag for n in names)]
    noises = [level for level in CATEGORIES
              if any(groups_of(n)[1] == level for n in names)]
    columns = ["all"] + sizes + noises
    table = {}
    for variant, errors in per_cloud.items():
        table[variant] = {c: float(np.mean([e for n, e in errors.items()
                                            if c == "all" or c in groups_of(n)]))
                          for c in columns}
    print(f"{len(names)} clouds of {args.data / args.testset}, {args.points} .pidx points each; "
          f"{machine()}; {time.time() - start:.0f} s")
    print("| variant | " + " | ".join(columns) + " |")
    print("|---|" + "---:|" * len(columns))
    for variant, row in table.items():
        print(f"| {variant} | " + " | ".join(f"{row[c]:.2f}" for c in columns) + " |")
    if args.out is not None:
        args.out.write_text(json.dumps({"machine": machine(), "testset": str(args.testset),
                                        "points": args.points, "table": table,
                                        "per_cloud": per_cloud}, indent=1))


if __name__ == "__main__":
    main()
