"""The shipped network alone in float32 and bfloat16: patches/s of the compiled forward.

    python bench/network_dtype.py [--ckpt default] [--batches 16,64] [--rounds 2]

Cuts patches around random points of a 200k-point unit sphere with the model's own sampler,
then times the jitted forward that `inference.run_network` uses (`prediction._forward`, with
the sampler's distinct points) on the same patches: the median of `--repeats` calls after
one warm-up, for each dtype and batch size, the dtypes interleaved in `--rounds` rounds (the
machine is shared). Prints one JSON line per measurement and whether this machine counts as
having fast bf16 (`inference.fast_bf16`, what ``inference.dtype = "auto"`` follows).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import jax
import numpy as np

from jaxnormals import inference
from jaxnormals.inference.prediction import _forward


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--ckpt", default="default")
    p.add_argument("--batches", default="16,64")
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--repeats", type=int, default=8)
    args = p.parse_args()
    model = inference.resolve_model(None if args.ckpt == "default" else args.ckpt)
    rng = np.random.default_rng(0)
    points = rng.standard_normal((200_000, 3)).astype(np.float32)
    points /= np.linalg.norm(points, axis=1, keepdims=True)
    sampler = model.sampler(points)
    batches = [int(b) for b in args.batches.split(",")]
    patches = sampler.patches(rng.choice(len(points), max(batches), replace=False),
                              np.random.default_rng(0))
    print(json.dumps({"fast_bf16": inference.fast_bf16(), "backend": jax.default_backend(),
                      "distinct_points": sampler.distinct_points}))
    for round_ in range(args.rounds):
        for dtype in ("float32", "bfloat16"):
            config = dataclasses.replace(model.config.model, dtype=dtype)
            forward = _forward(config, False, sampler.distinct_points)
            for batch in batches:
                x = patches[:batch]
                jax.block_until_ready(forward(model.variables, x))
                times = []
                for _ in range(args.repeats):
                    start = time.perf_counter()
                    jax.block_until_ready(forward(model.variables, x))
                    times.append(time.perf_counter() - start)
                print(json.dumps({"round": round_, "dtype": dtype, "batch": batch,
                                  "patches_per_s": round(batch / float(np.median(times)))}))


if __name__ == "__main__":
    main()
