"""Whole-cloud predictions of a split through `inference.cloud_normals`, under named options.

    python bench/whole_cloud.py --data data/m100k --testset testset_all.txt \\
        --variant network=exact --variant default=balanced \\
        --variant "network+filter=exact,inference.filter_neighbours=12" \\
        --variant "default+filter=balanced,inference.filter_neighbours=12" --out run.jsonl

Each ``--variant NAME=PRESET[,inference.FIELD=VALUE...]`` is a `PredictOptions` (a preset
and ``--set`` settings, as `jaxnormals predict` takes them), run on every point of each cloud
of the list: the pipeline exactly as shipped, every stage included (the fast path and the
shared tier act only where the query is dense, so a `.pidx` subset would not show them).
Prints, per cloud, each variant's angle RMSE (degrees) and seconds; then one JSON line per
variant: the mean over clouds of the per-cloud RMSE at all points and at the `.pidx` points of
the same prediction, per point count and per noise level (read from the names), the seconds,
the network's share of the points, and the change against the first variant and against
`--against` (a variant's name; the first by default).

``--strays N`` also runs each variant on the cloud with N far stray points appended
(`datasets.meshes.far_points`: 2-5 bounding-box diagonals away) and reports, at the cloud's
own points, that prediction's RMSE, the share of points whose normal moved by more than
0.01 degrees and the largest move: what strays change on a whole cloud, where the shared
tier's anchors follow the cloud tree's leaf order.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from inference_variants import groups_of  # noqa: E402  (bench/inference_variants.py)
from sampler import machine  # noqa: E402  (bench/sampler.py)

from jaxnormals import inference, io, metrics  # noqa: E402
from jaxnormals.datasets.meshes import far_points  # noqa: E402
from jaxnormals.options import PredictOptions  # noqa: E402


def parse_variant(text: str) -> tuple[str, PredictOptions]:
    """("name", options) from "name=preset[,inference.FIELD=VALUE...]"."""
    name, sep, spec = text.partition("=")
    if not sep or not name:
        raise SystemExit(f"--variant {text!r}: expected NAME=PRESET[,inference.FIELD=VALUE...]")
    preset, *settings = spec.split(",")
    return name, PredictOptions(preset=preset, settings=tuple(settings))


def summarise(rows: list[dict], names: list[str], key: str) -> dict[str, float]:
    """The mean of ``row[key]`` over clouds: all, per point count, per category (noise
    level, or PCPNet's gradient and stripes densities)."""
    groups = {"all": list(range(len(names)))}
    for i, name in enumerate(names):
        for tag in groups_of(name):
            groups.setdefault(tag, []).append(i)
    return {tag: round(float(np.mean([rows[i][key] for i in picked])), 4)
            for tag, picked in groups.items()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--ckpt", default="default")
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--testset", default="validationset_whitenoise.txt")
    p.add_argument("--match", default="", help="only clouds whose name matches this regex")
    p.add_argument("--variant", action="append", required=True, metavar="NAME=PRESET[,...]")
    p.add_argument("--against", default=None, help="the variant the changes are against")
    p.add_argument("--out", type=Path, default=None, help="also write the JSON lines here")
    p.add_argument("--strays", type=int, default=0,
                   help="also predict each cloud with this many far stray points appended")
    args = p.parse_args()
    variants = dict(parse_variant(v) for v in args.variant)
    against = args.against or next(iter(variants))
    if against not in variants:
        raise SystemExit(f"--against {against!r}: not one of {sorted(variants)}")
    model = inference.resolve_model(None if args.ckpt == "default" else args.ckpt)
    names = [n for n in io.read_shape_list(args.data / args.testset) if re.search(args.match, n)]
    if not names:
        raise SystemExit(f"{args.data / args.testset}: no cloud matches {args.match!r}")
    rows: dict[str, list[dict]] = {v: [] for v in variants}
    for i, name in enumerate(names):
        cloud = io.read_pcpnet_cloud(args.data, name, require_normals=True)
        if args.strays:
            far = far_points(cloud.points.astype(np.float64), args.strays,
                             np.random.default_rng([0, i]))
            strayed_cloud = np.concatenate([cloud.points, far.astype(np.float32)])
        line = []
        for variant, options in variants.items():
            start = time.perf_counter()
            result = inference.cloud_normals(model, cloud.points, options, name=name)
            seconds = time.perf_counter() - start
            rows[variant].append({
                "rmse": metrics.rmse_deg(result.normals, cloud.normals),
                "rmse_pidx": metrics.rmse_deg(result.normals[cloud.pidx],
                                              cloud.normals[cloud.pidx]),
                "seconds": seconds,
                "network_share": result.summary["shares"].get("network", 0.0)})
            line.append(f"{variant} {rows[variant][-1]['rmse']:.3f} ({seconds:.0f} s)")
            if args.strays:
                strayed = inference.cloud_normals(model, strayed_cloud, options,
                                                  name=name).normals[:len(cloud.points)]
                moved = metrics.angle_errors_deg(strayed, result.normals)
                rows[variant][-1].update({
                    "rmse_strays": metrics.rmse_deg(strayed, cloud.normals),
                    "moved_share": float(np.mean(moved > 0.01)),
                    "max_move_deg": float(moved.max())})
                line.append(f"with strays {rows[variant][-1]['rmse_strays']:.3f}, "
                            f"{rows[variant][-1]['moved_share']:.2%} moved")
        print(f"[{i + 1}/{len(names)}] {name}, {len(cloud.points)} points: " + ", ".join(line),
              file=sys.stderr, flush=True)
    lines = [{"note": f"python bench/whole_cloud.py {' '.join(sys.argv[1:])}",
              "machine": machine(), "clouds": names}]
    base = summarise(rows[against], names, "rmse")
    for variant, options in variants.items():
        rmse = summarise(rows[variant], names, "rmse")
        lines.append({
            "variant": variant, "preset": options.preset.value, "settings": list(options.settings),
            "rmse": rmse, "rmse_pidx": summarise(rows[variant], names, "rmse_pidx"),
            f"vs_{against}": {tag: round(rmse[tag] / base[tag] - 1, 4) for tag in rmse},
            "seconds": round(float(np.sum([r["seconds"] for r in rows[variant]])), 1),
            "network_share": round(float(np.mean([r["network_share"]
                                                  for r in rows[variant]])), 4)})
        if args.strays:
            lines[-1].update({
                "strays": args.strays, "rmse_strays": summarise(rows[variant], names,
                                                                "rmse_strays"),
                "moved_share": summarise(rows[variant], names, "moved_share"),
                "max_move_deg": round(max(r["max_move_deg"] for r in rows[variant]), 4)})
    text = "\n".join(json.dumps(line) for line in lines)
    print(text)
    if args.out is not None:
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
