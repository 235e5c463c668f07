"""The train step in float32 and in mixed precision (bfloat16 products), interleaved.

    python bench/train_dtype.py [--configs paper-single,pcpnet-equivalent,cpu] [--rounds 3]

For each of `throughput.py`'s configs, the jitted train step on a fixed device batch with
``model.dtype`` float32 and bfloat16 (in training: bf16 x bf16 -> float32 products forward
and backward, float32 activations; `jaxnormals/precision.py`). Each round re-measures the
float32 4096^3 matmul floor, then times every (config, dtype) step: the median of
``--repeats`` steps after a warm-up, wall and process CPU time. The rounds interleave the
dtypes because the machine's speed drifts by tens of percent within minutes.

One JSON line per measurement: patches/s, patches per CPU-second, and `fraction_of_floor`
= the textbook float32 step's flops (XLA's count, as `throughput.py`) x patches/s / the
round's float32 floor. A ``summary`` line per (config, dtype) gives the medians over the
rounds and bf16's ratio to float32.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import throughput  # noqa: E402

from jaxnormals.training import create_train_state, make_train_step  # noqa: E402

DTYPES = ("float32", "bfloat16")


def compiled_step(name: str, dtype: str):
    """(compiled step, state, batch, batch size) of one config in one dtype."""
    config = throughput.make_config(name, dtype=dtype)
    batch_size = config.train.batch_size
    state = create_train_state(config, jax.random.key(0))
    batch = throughput.random_batch(config, batch_size)
    return make_train_step(config).lower(state, batch).compile(), state, batch, batch_size


def textbook_flops_per_patch(name: str) -> float:
    """XLA's flop count of the textbook float32 step, per patch (what the floor compares)."""
    config = throughput.textbook(throughput.make_config(name, dtype="float32"))
    state = create_train_state(config, jax.random.key(0))
    batch = throughput.random_batch(config, config.train.batch_size)
    compiled = make_train_step(config).lower(state, batch).compile()
    return throughput.flops_of(compiled) / config.train.batch_size


def time_steps(compiled, state, batch, repeats: int):
    """(median wall s, median CPU s, last state) of `repeats` steps after one warm-up."""
    state, metrics = compiled(state, batch)
    jax.block_until_ready(metrics)
    walls, cpus = [], []
    for _ in range(repeats):
        cpu0, wall0 = time.process_time(), time.perf_counter()
        state, metrics = compiled(state, batch)
        jax.block_until_ready(metrics)
        walls.append(time.perf_counter() - wall0)
        cpus.append(time.process_time() - cpu0)
    return float(np.median(walls)), float(np.median(cpus)), state


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--configs", default="paper-single,pcpnet-equivalent,cpu")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--matmul-n", type=int, default=4096)
    args = p.parse_args()
    names = args.configs.split(",")
    unknown = sorted(set(names) - set(throughput.CONFIGS))
    if unknown:
        p.error(f"unknown configs {unknown}; choose from {throughput.CONFIGS}")
    flops = {n: textbook_flops_per_patch(n) for n in names}
    steps = {(n, d): list(compiled_step(n, d)) for n in names for d in DTYPES}
    results: dict[tuple[str, str], list[dict]] = {key: [] for key in steps}
    for round_ in range(args.rounds):
        floor = throughput.peak_gflops(n=args.matmul_n, repeats=3)
        print(json.dumps({"round": round_, "figure": "float32_floor_gflops",
                          "value": round(floor, 1)}), flush=True)
        for key, entry in steps.items():
            compiled, state, batch, batch_size = entry
            wall, cpu, entry[1] = time_steps(compiled, state, batch, args.repeats)
            line = {"round": round_, "config": key[0], "dtype": key[1],
                    "patches_per_s": round(batch_size / wall, 1),
                    "patches_per_cpu_s": round(batch_size / cpu, 1),
                    "fraction_of_floor": round(
                        flops[key[0]] * batch_size / wall / 1e9 / floor, 3),
                    "textbook_flops_per_patch": int(flops[key[0]])}
            results[key].append(line)
            print(json.dumps(line), flush=True)
    for (name, dtype), lines in results.items():
        summary = {"summary": True, "config": name, "dtype": dtype, "rounds": len(lines)}
        for field in ("patches_per_s", "patches_per_cpu_s", "fraction_of_floor"):
            summary[field] = statistics.median(line[field] for line in lines)
            if dtype != "float32":
                base = statistics.median(line[field] for line in results[name, "float32"])
                summary[f"{field}_vs_float32"] = round(summary[field] / base, 3)
        print(json.dumps(summary))


if __name__ == "__main__":
    from jaxnormals import runtime

    # As train.py and `jaxnormals` run (JAXNORMALS_HUGE_PAGES=0: glibc's default pages).
    runtime.restart_with_huge_pages()
    main()
