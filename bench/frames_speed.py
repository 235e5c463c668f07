"""The network alone with and without the small scale's PCA frames, in patches/s.

Patches of a mesh's cloud (the bunny by default) at several noise levels, cut by the shipped
model's sampler in the tree's order (as `run_network` cuts them), in batches of the
prediction's size; for each noise level: the one-frame network, the small scale in four
frames on every patch (``inference.frame_min_weight = 0``), and the same only where the
solver frame's gate gives the small scale more than a weight (the shipped 0.1), and that at
several neighbour counts (``inference.frame_neighbours``, the shipped 56, 64, 72), through
the jitted function `run_network` calls (`inference.prediction._forward`). Prints one JSON
line per (noise, variant): patches/s (median of alternating rounds), the time against one
frame, and the share of patches that pass the weight.

Usage: ``python bench/frames_speed.py [--noise 0,0.001,0.006] [--points 100000]
[--batches 40] [--rounds 5] [--min-weight 0.1] [--neighbours 56,64,72]``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import numpy as np

from jaxnormals.inference import resolve_model
from jaxnormals.inference.prediction import FrameKey, _forward
from jaxnormals.options import DEFAULT_BATCH_SIZE
from jaxnormals.sampling import tree_order

ROOT = Path(__file__).resolve().parent.parent
BUNNY = ROOT.parent / "shared" / "meshes" / "train" / "bunny.ply"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--mesh", type=Path, default=BUNNY)
    p.add_argument("--ckpt", default="default")
    p.add_argument("--noise", default="0,0.001,0.006",
                   help="Gaussian noise sigmas, fractions of the bounding-box diagonal")
    p.add_argument("--points", type=int, default=100_000)
    p.add_argument("--batches", type=int, default=40)
    p.add_argument("--batch-size", type=int, default=DEFAULT_BATCH_SIZE)
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--min-weight", type=float, default=0.1)
    p.add_argument("--neighbours", default="56,64,72",
                   help="the small scale's neighbour counts of the last variant ('': none)")
    args = p.parse_args()

    from predict_end_to_end import noisy_cloud  # bench/ is on sys.path when run as a script

    model = resolve_model(args.ckpt)
    mc = model.config.model
    counts = tuple(int(c) for c in args.neighbours.split(",") if c)
    variants = {"one frame": FrameKey(), "small scale x4": FrameKey(4, (0,)),
                f"small scale x4 where > {args.min_weight:g}": FrameKey(4, (0,), args.min_weight)}
    if counts:
        variants[f"small scale x4 at {args.neighbours} where > {args.min_weight:g}"] = FrameKey(
            4, (0,), args.min_weight, counts)
    rng = np.random.default_rng(0)
    for noise in (float(x) for x in args.noise.split(",")):
        points, _ = noisy_cloud(args.mesh, args.points, noise, rng)
        sampler = model.sampler(points)
        query = rng.choice(len(points), args.batches * args.batch_size, replace=False)
        query = query[tree_order(sampler.tree, query, rank=sampler.leaf_rank)]
        batches = [jax.device_put(sampler.patches(query[i:i + args.batch_size],
                                                  np.random.default_rng(0)))
                   for i in range(0, query.size, args.batch_size)]
        forwards = {name: _forward(mc, False, sampler.distinct_points, v)
                    for name, v in variants.items()}
        for forward in forwards.values():  # compile outside the timed rounds
            jax.block_until_ready(forward(model.variables, batches[0]))
        seconds: dict[str, list[float]] = {name: [] for name in forwards}
        weights = []
        for r in range(args.rounds):
            for name, forward in forwards.items():
                start = time.perf_counter()
                outs = [forward(model.variables, b) for b in batches]
                jax.block_until_ready(outs)
                seconds[name].append(time.perf_counter() - start)
                if r == 0 and name == "one frame":
                    weights = np.concatenate([np.asarray(o.scale_weights)[:, 0] for o in outs])
        base = float(np.median(seconds["one frame"]))
        for name, times in seconds.items():
            median = float(np.median(times))
            print(json.dumps({"bench": "frames_speed", "mesh": args.mesh.stem,
                              "points": args.points, "noise": noise, "variant": name,
                              "patches_per_s": round(query.size / median),
                              "x_one_frame": round(median / base, 3),
                              "passing_share": round(float(np.mean(weights > args.min_weight)),
                                                     4),
                              "batch_size": args.batch_size, "rounds": args.rounds}),
                  flush=True)


if __name__ == "__main__":
    main()
