"""Throughput benchmark: the network, the sampler and end-to-end prediction, against the floor.

Every figure is a median over repeated runs after a warm-up, measured in ONE process so
that ratios (to the matmul floor, to PCPNet's figures) are not skewed by other load.
Prints one JSON line per figure:

    {"figure": NAME, "config": CONFIG, "value": NUMBER, "unit": UNIT,
     "fraction_of_floor": NUMBER or null, ...}

Figures: ``peak_gflops`` (a float32 n^3 matmul, n = 4096 by default: the floor),
``flops_per_patch`` (XLA cost analysis of the forward pass, inference mode),
``train_patches_per_s`` (the full jitted, donated train step: forward, loss, backward,
optimiser), ``infer_patches_per_s`` (forward only, the best "batch/chunk" layout),
``sampler_patches_per_s`` (PatchSampler.sample on a 100k-point cloud, 1 and 3 scales),
``step_ms`` (the CPU preset's train step with a fixed device batch vs. fed by
TrainBatches + prefetch) and ``predict_points_per_s`` (a 100k-point cloud to normals,
sampling + network, with the peak resident memory). ``fraction_of_floor`` is
flops x patches/s / peak, where flops is XLA's count for the textbook computation (the
one-pass forward; the train step without fused pooling), i.e. the work this network stands
for, and the peak is re-measured just before each config's figures (other load drifts).
The fused train step executes fewer flops (``executed_flops_per_patch``): its fraction is
the speed of an implementation that did the textbook work at that rate.

Configs: ``paper-single`` (paper widths, 1 scale, batch 64), ``paper-multi`` (3 scales,
batch 16), ``pcpnet-equivalent`` (PCPNet's single-scale net: point + feature transformer,
max pooling, no classifier, normal loss only), ``cpu`` (configs/cpu.py, the shipped model).

The ``x_pcpnet`` ratios divide by `PCPNET`, PCPNet's PyTorch original as measured once on
an earlier 2-core machine; ``--pcpnet FILE`` takes the single-scale figures from
`bench/pcpnet_reference.py`'s output instead, measured on the same machine (bench/README.md,
"Against PCPNet's own code").

Usage: ``python bench/throughput.py [--quick] [--configs cpu,paper-single] [--dtype bfloat16]
[--repeats 3] [--infer-batches 32,64,128] [--predict-points 100000] [--pcpnet FILE]``.
XLA flags go through the ``XLA_FLAGS`` environment variable as usual.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sampler import machine, noisy_sphere  # noqa: E402  (bench/sampler.py)
from sampler import patches_per_s as sampler_rate  # noqa: E402

from jaxnormals import nets, netsize  # noqa: E402
from jaxnormals.config import Config, ModelConfig, TrainConfig, load_preset  # noqa: E402
from jaxnormals.inference import random_model, run_network  # noqa: E402
from jaxnormals.sampling import PatchBatch, PatchSampler, TrainBatches, prefetch  # noqa: E402
from jaxnormals.training import create_train_state, device_batch, make_train_step  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ("paper-single", "paper-multi", "pcpnet-equivalent", "cpu")
# PCPNet's patches/s on an earlier 2-core machine (batch 64; 3-scale inference for multi).
PCPNET = {"infer_single": 94.0, "train_single": 32.5, "infer_multi": 6.8}


def pcpnet_reference(path: Path | None) -> dict[str, float]:
    """PCPNET, or the single-scale figures that `bench/pcpnet_reference.py` wrote to `path`
    (measured on this machine: the multi-scale ratio is then left out)."""
    if path is None:
        return PCPNET
    figures = {"pcpnet_train_patches_per_s": "train_single",
               "pcpnet_infer_patches_per_s": "infer_single"}
    reference = {}
    for line in path.read_text().splitlines():
        record = json.loads(line) if line.strip() else {}
        if record.get("figure") in figures and "round" not in record:  # the summaries
            reference[figures[record["figure"]]] = float(record["value"])
    if not reference:
        raise SystemExit(f"error: {path}: no pcpnet_*_patches_per_s line")
    return reference


def make_config(name: str, *, dtype: str = "float32") -> Config:
    """The benchmark's Config for one of CONFIGS, with the model's compute dtype set."""
    if name == "cpu":
        config = load_preset(ROOT / "configs" / "cpu.py")
    elif name == "pcpnet-equivalent":
        config = Config(name=name,
                        model=ModelConfig(scales=(0.05,), feature_transform=True,
                                          plane_classifier=False, pooling="max"),
                        train=TrainConfig(batch_size=64, optimizer="sgd", learning_rate=1e-4,
                                          momentum=0.9, plane_loss_weight=0.0))
    else:
        scales = (0.01, 0.03, 0.05) if name == "paper-multi" else (0.05,)
        config = load_preset(ROOT / "configs" / "paper.py")
        config = dataclasses.replace(
            config, model=dataclasses.replace(config.model, scales=scales),
            train=dataclasses.replace(config.train, batch_size=16 if len(scales) > 1 else 64))
    return dataclasses.replace(config, model=dataclasses.replace(config.model, dtype=dtype))


def median_time(fn: Callable[[], Any], *, repeats: int, warmup: int = 1) -> float:
    """Median wall seconds of ``fn()`` (which must block until done) after warm-up calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def flops_of(compiled: Any) -> float:
    """Total flops of a compiled XLA executable, from its cost analysis."""
    cost = compiled.cost_analysis()
    if isinstance(cost, list):
        cost = cost[0]
    return float(cost["flops"])


def peak_gflops(*, n: int, repeats: int, dtype: Any = jnp.float32) -> float:
    """GFLOP/s of an (n, n) @ (n, n) matmul in `dtype` (2 n^3 flops), median of repeats."""
    a = jax.random.normal(jax.random.key(0), (n, n), jnp.float32).astype(dtype)
    f = jax.jit(lambda x, y: x @ y).lower(a, a).compile()
    s = median_time(lambda: f(a, a).block_until_ready(), repeats=repeats)
    return 2 * n ** 3 / s / 1e9


def random_batch(config: Config, batch: int, seed: int = 0) -> PatchBatch:
    """A device PatchBatch of random patches in the unit ball, unit normals, 0/1 labels."""
    mc = config.model
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(batch, mc.num_scales, mc.num_points, 3)).astype(np.float32)
    p /= np.maximum(np.linalg.norm(p, axis=-1, keepdims=True).max(axis=-2, keepdims=True), 1e-6)
    n = rng.normal(size=(batch, 3)).astype(np.float32)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    y = (rng.random((batch, mc.num_scales, mc.num_points)) < 0.5).astype(np.float32)
    return jax.device_put(PatchBatch(patches=p, normals=n, plane_labels=y))


def textbook(config: Config) -> Config:
    """`config` with the textbook train step (no fused pooling): the work the step stands for."""
    return dataclasses.replace(config, model=dataclasses.replace(config.model,
                                                                 fused_pooling=False))


def train_rate(config: Config, *, batch: int, repeats: int) -> tuple[float, float, float]:
    """(patches/s, nominal flops per patch, executed flops per patch) of the jitted train step
    on a fixed device batch. Nominal: XLA's count for the textbook step (no fused pooling),
    the work every implementation of this network does; executed: XLA's count for the step
    that runs (its lax.map loop bodies counted once, so a lower bound)."""
    config = dataclasses.replace(config, train=dataclasses.replace(config.train,
                                                                    batch_size=batch))
    state = create_train_state(config, jax.random.key(0))
    data = random_batch(config, batch)
    compiled = make_train_step(config).lower(state, data).compile()
    nominal = flops_of(make_train_step(textbook(config)).lower(state, data).compile())
    holder = [state]

    def run():
        holder[0], metrics = compiled(holder[0], data)
        jax.block_until_ready(metrics)

    s = median_time(run, repeats=repeats)
    return batch / s, nominal / batch, flops_of(compiled) / batch


def infer_rates(config: Config, *, layouts: list[tuple[int, int | None]], repeats: int,
                variables: Any) -> dict[str, tuple[float, float]]:
    """{"B/chunk": (patches/s, forward flops per patch)} of the jitted inference forward,
    for each (batch, chunk_size) layout (chunk None: the whole batch in one pass)."""
    mc = config.model
    # Flops per patch of the one-pass normals forward, for every layout (cost analysis counts
    # a lax.map body once, so a chunked executable's own count would be too low).
    one_pass = jax.jit(lambda v, x: nets.apply(v, x, config=mc)[0])
    probe = random_batch(config, layouts[0][0]).patches
    flops = flops_of(one_pass.lower(variables, probe).compile()) / layouts[0][0]
    out = {}
    for b, chunk in layouts:
        p = random_batch(config, b).patches
        fn = jax.jit(lambda v, x, c=chunk: nets.apply(v, x, config=mc, chunk_size=c)[0])
        compiled = fn.lower(variables, p).compile()
        s = median_time(lambda c=compiled, x=p: c(variables, x).block_until_ready(),
                        repeats=repeats)
        out[f"{b}/{chunk or b}"] = (b / s, flops)
    return out


def parse_layouts(text: str) -> list[tuple[int, int | None]]:
    """"64,8,64/8" -> [(64, None), (8, None), (64, 8)]: batch, or batch/chunk_size."""
    layouts = []
    for item in text.split(","):
        batch, _, chunk = item.partition("/")
        layouts.append((int(batch), int(chunk) if chunk else None))
    return layouts


def step_with_loader(config: Config, *, steps: int, points: np.ndarray,
                     normals: np.ndarray) -> tuple[float, float]:
    """(ms per step with a fixed device batch, ms per step fed by TrainBatches + prefetch)."""
    t = config.train
    samplers = [PatchSampler.for_model(config, points, normals, name="sphere")]
    state = create_train_state(config, jax.random.key(0))
    step = make_train_step(config)
    fixed = random_batch(config, t.batch_size)
    state, m = step(state, fixed)  # compile
    jax.block_until_ready(m)
    t0 = time.perf_counter()
    for _ in range(steps):
        state, m = step(state, fixed)
    jax.block_until_ready(m)
    fixed_ms = (time.perf_counter() - t0) / steps * 1e3
    batches = TrainBatches(samplers, patches_per_shape=(steps + 1) * t.batch_size,
                           batch_size=t.batch_size, seed=0, epoch=0)
    with prefetch((device_batch(b) for b in batches), size=config.data.prefetch) as stream:
        it = iter(stream)
        state, m = step(state, jax.device_put(next(it)))  # fills the queue
        jax.block_until_ready(m)
        t0 = time.perf_counter()
        for _ in range(steps):
            state, m = step(state, jax.device_put(next(it)))
        jax.block_until_ready(m)
    loaded_ms = (time.perf_counter() - t0) / steps * 1e3
    return fixed_ms, loaded_ms


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far, MiB (Linux ru_maxrss is in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main(argv: list[str] | None = None) -> None:
    """Runs the selected figures and prints their JSON lines."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true",
                    help="cpu + paper-single only, fewer repeats, 2k predicted points (< 1.5 min)")
    ap.add_argument("--configs", default=",".join(CONFIGS), help=f"subset of {CONFIGS}")
    ap.add_argument("--dtype", default="float32", choices=("float32", "bfloat16"))
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--infer-batches", default="8,16,64,64/8,256/8",
                    help="inference layouts: B (one pass) or B/C (nets.apply chunk_size=C); "
                         "predict uses 64/8 for networks 512 wide or more, else 64")
    ap.add_argument("--matmul-n", type=int, default=4096)
    ap.add_argument("--cloud-points", type=int, default=100_000)
    ap.add_argument("--predict-points", type=int, default=20_000,
                    help="query points predicted on the cloud (the rate extrapolates)")
    ap.add_argument("--predict-batch", type=int, default=64)
    ap.add_argument("--loader-steps", type=int, default=10)
    ap.add_argument("--skip", default="", help="comma list of: predict,sampler,loader,train,infer")
    ap.add_argument("--pcpnet", type=Path,
                    help="JSON lines of bench/pcpnet_reference.py: the x_pcpnet reference "
                         "(default: the figures recorded in PCPNET)")
    args = ap.parse_args(argv)
    configs = [c for c in args.configs.split(",") if c]
    if args.quick:
        configs = [c for c in configs if c in ("cpu", "paper-single")]
        args.repeats, args.infer_batches = 2, "64,64/8"
        args.predict_points, args.loader_steps = 2_000, 5
    skip = set(args.skip.split(","))
    bad = set(configs) - set(CONFIGS)
    if bad:
        ap.error(f"unknown configs {sorted(bad)}; choose from {CONFIGS}")
    reference = pcpnet_reference(args.pcpnet)
    info = {"machine": machine(), "jax": jax.__version__,
            "xla_flags": os.environ.get("XLA_FLAGS", ""), "dtype": args.dtype,
            "pcpnet_reference": str(args.pcpnet) if args.pcpnet else "recorded"}

    def emit(figure, config, value, unit, fraction=None, **extra):
        record = {"figure": figure, "config": config, "value": round(float(value), 4),
                  "unit": unit,
                  "fraction_of_floor": None if fraction is None else round(float(fraction), 4)}
        record.update(extra)
        record.update(info)
        print(json.dumps(record), flush=True)

    points, normals = noisy_sphere(args.cloud_points, sigma=0.00125, seed=0)
    cpu = make_config("cpu", dtype=args.dtype)

    # First, so that the peak resident memory is the prediction's own.
    if "predict" not in skip:
        model = random_model(cpu)
        query = np.random.default_rng(0).permutation(len(points))[:args.predict_points]
        run_network(model, points, query[:args.predict_batch], batch_size=args.predict_batch)
        t0 = time.perf_counter()
        run_network(model, points, query, batch_size=args.predict_batch)
        rate = query.size / (time.perf_counter() - t0)
        emit("predict_points_per_s", "cpu", rate, "points/s", None,
             seconds_for_100k=round(1e5 / rate, 1), peak_rss_mb=round(peak_rss_mb(), 1),
             query_points=int(query.size), cloud_points=len(points),
             batch_size=args.predict_batch)

    peak = peak_gflops(n=args.matmul_n, repeats=args.repeats)
    emit("peak_gflops", "matmul", peak, "GFLOP/s", 1.0, n=args.matmul_n, matmul_dtype="float32")
    peak_bf16 = peak_gflops(n=args.matmul_n, repeats=args.repeats, dtype=jnp.bfloat16)
    emit("peak_gflops", "matmul-bf16", peak_bf16, "GFLOP/s", peak_bf16 / peak, n=args.matmul_n,
         matmul_dtype="bfloat16")

    if "sampler" not in skip:
        for label, scales in [("1-scale", (0.05,)), ("3-scale", (0.01, 0.03, 0.05))]:
            sampler = PatchSampler(points, normals, scales=scales, num_points=500)
            rate = sampler_rate(sampler, batch=64, batches=4 if args.quick else 10,
                                repeats=args.repeats, seed=2)
            emit("sampler_patches_per_s", label, rate, "patches/s", None,
                 cloud_points=len(points), pcpnet_loader=7700.0 if len(scales) == 1 else 3100.0)

    if "loader" not in skip:
        fixed_ms, loaded_ms = step_with_loader(cpu, steps=args.loader_steps, points=points,
                                               normals=normals)
        emit("step_ms", "cpu", fixed_ms, "ms", None, data="fixed device batch",
             batch_size=cpu.train.batch_size)
        emit("step_ms", "cpu", loaded_ms, "ms", None, data="TrainBatches + prefetch",
             batch_size=cpu.train.batch_size, slowdown=round(loaded_ms / fixed_ms, 3))

    for name in configs:
        # The floor again next to each config: other load on the machine drifts.
        peak = peak_gflops(n=args.matmul_n, repeats=args.repeats)
        emit("peak_gflops", name, peak, "GFLOP/s", 1.0, n=args.matmul_n, matmul_dtype="float32")
        config = make_config(name, dtype=args.dtype)
        variables = nets.init(jax.random.key(0), config.model)
        fwd_flops = None
        if "infer" not in skip:
            rates = infer_rates(config, layouts=parse_layouts(args.infer_batches),
                                repeats=args.repeats, variables=variables)
            best = max(rates, key=lambda b: rates[b][0])
            rate, fwd_flops = rates[best]
            emit("flops_per_patch", name, fwd_flops, "FLOP", None, mode="inference forward",
                 params=netsize.count_params(variables["params"]))
            ref = {"paper-multi": reference.get("infer_multi"),
                   "pcpnet-equivalent": reference.get("infer_single")}.get(name)
            emit("infer_patches_per_s", name, rate, "patches/s", fwd_flops * rate / 1e9 / peak,
                 layout=best, all_layouts={b: round(r, 1) for b, (r, _) in rates.items()},
                 **({"x_pcpnet": round(rate / ref, 2)} if ref else {}))
        if "train" not in skip:
            batch = config.train.batch_size
            rate, step_flops, executed = train_rate(config, batch=batch, repeats=args.repeats)
            ref = reference.get("train_single") if name == "pcpnet-equivalent" else None
            emit("train_patches_per_s", name, rate, "patches/s", step_flops * rate / 1e9 / peak,
                 batch_size=batch, step_flops_per_patch=round(step_flops),
                 executed_flops_per_patch=round(executed),
                 **({"x_pcpnet": round(rate / ref, 2)} if ref else {}))


if __name__ == "__main__":
    from jaxnormals import runtime

    # As train.py and `jaxnormals` run (JAXNORMALS_HUGE_PAGES=0: glibc's default pages).
    runtime.restart_with_huge_pages()
    main()
