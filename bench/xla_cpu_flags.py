"""What XLA's CPU options do on this CPU, measured: matmuls and the shipped network.

XLA reads ``XLA_FLAGS`` once, when jax is imported, so every configuration runs in its own
subprocess (this script with ``--worker``), and the configurations are interleaved over
``--rounds`` rounds (the machine is shared: each round runs them all, in a rotated order).
An unknown flag makes XLA abort at import ("Unknown flag in XLA_FLAGS"): that configuration
is reported as ``"status": "not available"``.

Each worker prints one JSON line:

    {"config": NAME, "xla_flags": "...", "round": R, "status": "ok",
     "matmul_gflops": {"4096x4096x4096/float32": ..., "32000x128x256/bfloat16": ...},
     "matmul_gflops_per_cpu_s": {...},                # the same work per CPU-second
     "net_patches_per_s": {"float32": ..., "bfloat16": ...}, "net_patches_per_cpu_s": {...},
     "net_angle_deg": {"bfloat16/max": ..., "bfloat16/p99": ..., "bfloat16/mean": ...},
                                                     # vs the same worker's float32
     "fusions": {"net/float32": {"__ynn_fusion": 40}, ...}}   # library fusions XLA made

Matmuls (GFLOP/s = 2 M K N / s, median of ``--repeats`` after a warm-up): a square
n^3 (n = ``--square``, 4096) and the network's real shapes, (B*K, Cin) x (Cin, Cout) with
B*K = 64 x 500: 128 -> 256 (the widest per-point layer) and 64 -> 64 (the narrowest).
Dtypes: ``float32``; ``bfloat16`` (bf16 inputs and output, as ``x @ w`` on bf16 arrays);
``bfloat16_f32acc`` (bf16 inputs, ``preferred_element_type=float32``); ``int8`` (int8
inputs, int32 output). The network: the shipped model (``predict.default_model_path()``)
on (64, 2, 500, 3) patches cut from a real cloud (``--mesh``, or a box beside a torus),
``jax.jit(nets.apply)``, in float32 and with ``ModelConfig(dtype="bfloat16")``; patches/s
is the median of ``--net-repeats`` calls. Each worker also saves its normals, and the parent
adds ``net_angle_deg_vs_default``: the angles (unoriented; max, 99th percentile, mean)
between each variant and the first configuration's float32 normals of the same round
(float32 against float32 is the float-noise yardstick: other summation orders).

``--torch`` adds one PyTorch (oneDNN) worker with the same matmuls, for the reference.
``--src LABEL=PATH`` (repeatable) runs every configuration once per source tree (its
PYTHONPATH), e.g. to compare code versions in one run; names become ``CONFIG@LABEL``.

After all rounds the parent prints (and appends to ``--out``) one ``"summary"`` line per
configuration: the median of each figure over the rounds and its ratio to ``default``'s.

Usage: ``python bench/xla_cpu_flags.py [--rounds 3] [--configs default,onednn_dot]
[--parts matmul,net] [--torch] [--out bench/results/DATE-xla-cpu-flags.jsonl]``.
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
NO_YNN = "--xla_cpu_experimental_ynn_fusion_type="  # an empty list: YNNPACK off
ONEDNN = "--xla_cpu_use_onednn=true --xla_cpu_experimental_onednn_fusion_type="
# name -> XLA_FLAGS. In jaxlib 0.10.2 the default already sends dots to YNNPACK
# (the "individual_dot" fusion type); the empty list gives the older Eigen dot.
CONFIGS = {
    "default": "",
    "eigen_dot": NO_YNN,
    "ynn_all": "--xla_cpu_experimental_ynn_fusion_type=individual_dot,dot,eltwise,reduce",
    "use_onednn": "--xla_cpu_use_onednn=true",
    "onednn_dot": ONEDNN + "dot",
    "onednn_all": ONEDNN + "dot,eltwise,reduce",
    "onednn_all_no_ynn": f"{NO_YNN} {ONEDNN}dot,eltwise,reduce",
    "onednn_custom_call": ("--xla_cpu_use_onednn=true "
                           "--xla_cpu_experimental_onednn_custom_call=true"),
    "xnn_all_no_ynn": (f"{NO_YNN} --xla_cpu_use_xnnpack=true "
                       "--xla_cpu_experimental_xnn_fusion_type=dot,eltwise,reduce"),
    "xnn_graph_greedy": ("--xla_cpu_use_xnnpack=true "
                         "--xla_cpu_experimental_xnn_graph_fusion_mode=XNN_GRAPH_FUSION_MODE_GREEDY"),
    "fast_math": "--xla_cpu_enable_fast_math=true",
    "one_thread": "--xla_cpu_multi_thread_eigen=false",
}
# (M, K, N) of each matmul; the square one is set by --square.
NET_SHAPES = ((64 * 500, 128, 256), (64 * 500, 64, 64))
MATMUL_DTYPES = ("float32", "bfloat16", "bfloat16_f32acc", "int8")
NET_DTYPES = ("float32", "bfloat16")
FUSION_KINDS = re.compile(r'"kind":"(__\w+)"')
METADATA = re.compile(r", metadata=\{[^}]*\}")


def median_seconds(fn: Callable[[], Any], *, repeats: int,
                   budget_s: float = 3.0) -> tuple[float, float]:
    """(median wall seconds, median CPU seconds of this process, all threads) of ``fn()``
    (blocking) after one warm-up call; fewer repeats (at least 3) when one call is slow
    enough that `repeats` would exceed `budget_s`. On a shared machine the CPU seconds
    are the steadier figure: they do not count the time other processes held the cores."""
    t0 = time.perf_counter()
    fn()
    first = time.perf_counter() - t0
    n = max(3, min(repeats, int(budget_s / max(first, 1e-9))))
    walls, cpus = [], []
    for _ in range(n):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return statistics.median(walls), statistics.median(cpus)


def fusion_counts(compiled: Any) -> dict[str, Any]:
    """{fusion kind: count} of the library fusions (YNN, oneDNN, XNN) in an executable, and
    ``hlo``: a hash of its optimised HLO without metadata (equal hashes: the same program,
    so a flag that leaves every hash as ``default``'s has no effect here)."""
    text = compiled.as_text()
    found = FUSION_KINDS.findall(text)
    out: dict[str, Any] = {k: found.count(k) for k in sorted(set(found))}
    out["hlo"] = hashlib.sha1(METADATA.sub("", text).encode()).hexdigest()[:12]
    return out


def shapes(square: int) -> list[tuple[int, int, int]]:
    return [(square, square, square), *NET_SHAPES]


def xla_matmuls(square: int, repeats: int,
                timed: bool = True) -> tuple[dict[str, float], dict[str, float], dict]:
    """GFLOP/s and GFLOP per CPU-second of every (shape, dtype) matmul through jax.jit
    (none unless `timed`), and their fusion counts."""
    import jax
    import jax.numpy as jnp

    kinds = {"float32": (jnp.float32, None), "bfloat16": (jnp.bfloat16, None),
             "bfloat16_f32acc": (jnp.bfloat16, jnp.float32), "int8": (jnp.int8, jnp.int32)}
    rates, per_cpu, fusions = {}, {}, {}
    for m, k, n in shapes(square):
        for name in MATMUL_DTYPES:
            dtype, acc = kinds[name]
            rng = np.random.default_rng(0)
            a = jnp.asarray(rng.integers(-8, 8, (m, k)), dtype)
            b = jnp.asarray(rng.integers(-8, 8, (k, n)), dtype)
            f = jax.jit(lambda x, y, t=acc: jnp.matmul(x, y, preferred_element_type=t))
            compiled = f.lower(a, b).compile()
            key = f"{m}x{k}x{n}/{name}"
            fusions[f"matmul {key}"] = fusion_counts(compiled)
            if timed:
                s, cpu = median_seconds(lambda c=compiled, x=a, y=b: c(x, y).block_until_ready(),
                                        repeats=repeats)
                rates[key] = 2 * m * k * n / s / 1e9
                per_cpu[key] = 2 * m * k * n / cpu / 1e9
    return rates, per_cpu, fusions


def torch_matmuls(square: int, repeats: int) -> tuple[dict[str, float], dict[str, float]]:
    """GFLOP/s and GFLOP per CPU-second of the same matmuls through PyTorch (oneDNN/MKL),
    all cores; int8 via torch._int_mm."""
    import torch

    torch.set_num_threads(os.cpu_count() or 1)
    rates, per_cpu = {}, {}
    for m, k, n in shapes(square):
        for name in MATMUL_DTYPES:
            g = torch.Generator().manual_seed(0)
            a = torch.randint(-8, 8, (m, k), generator=g)
            b = torch.randint(-8, 8, (k, n), generator=g)
            if name == "int8":
                a, b = a.to(torch.int8), b.to(torch.int8)
                fn = torch._int_mm  # int8 x int8 -> int32
            elif name == "float32":
                a, b, fn = a.float(), b.float(), torch.mm
            elif name == "bfloat16":
                a, b, fn = a.bfloat16(), b.bfloat16(), torch.mm
            else:  # bf16 inputs, float32 output: torch has no such mm; skipped
                continue
            with torch.inference_mode():
                s, cpu = median_seconds(lambda f=fn, x=a, y=b: f(x, y), repeats=repeats)
            rates[f"{m}x{k}x{n}/{name}"] = 2 * m * k * n / s / 1e9
            per_cpu[f"{m}x{k}x{n}/{name}"] = 2 * m * k * n / cpu / 1e9
    return rates, per_cpu


def test_cloud(mesh: str | None, n: int = 20_000) -> np.ndarray:
    """(n, 3) float32 points sampled from `mesh` (a file), or from a box beside a torus
    (flat faces, sharp edges and corners, curved parts: where low precision could flip a
    normal)."""
    import trimesh

    if mesh:
        surface = trimesh.load(mesh, force="mesh")
    else:
        torus = trimesh.creation.torus(0.6, 0.25)
        torus.apply_translation([1.8, 0.0, 0.0])
        surface = trimesh.util.concatenate([trimesh.creation.box((1.5, 1.0, 0.7)), torus])
    points, _ = trimesh.sample.sample_surface(surface, n, seed=0)
    return np.asarray(points, np.float32)


def network(mesh: str | None, batches: int, repeats: int, normals_dir: str | None,
            tag: str, timed: bool = True) -> tuple[dict, dict, dict, dict]:
    """Patches/s and patches per CPU-second of the shipped network per NET_DTYPES, bf16's
    angles to float32 (deg), and fusion counts; saves each variant's normals to
    `normals_dir`/`tag`-DTYPE.npy. Unless `timed`, only compiles (the fusion counts)."""
    import dataclasses

    import jax

    from jaxnormals import nets
    from jaxnormals.config import thetas_of
    from jaxnormals.inference import load_model
    from jaxnormals.predict import default_model_path
    from jaxnormals.sampling import PatchSampler

    model = load_model(default_model_path())
    mc = model.config.model
    points = test_cloud(mesh)
    sampler = PatchSampler(points, None, scales=mc.scales, num_points=mc.num_points,
                           thetas=thetas_of(model.config))
    rng = np.random.default_rng(0)
    centres = rng.choice(points.shape[0], 64 * batches, replace=False)
    patches = [sampler.patches(c, rng) for c in np.split(centres, batches)]
    variables = jax.device_put(model.variables)
    rates, per_cpu, normals, fusions = {}, {}, {}, {}
    for name in NET_DTYPES:
        config = dataclasses.replace(mc, dtype=name)
        f = jax.jit(lambda v, p, c=config: nets.apply(v, p, config=c)[0])
        compiled = f.lower(variables, patches[0]).compile()
        fusions[f"net/{name}"] = fusion_counts(compiled)
        if not timed:
            continue
        normals[name] = np.concatenate([np.asarray(compiled(variables, p)) for p in patches])
        s, cpu = median_seconds(
            lambda c=compiled, p=patches[0]: c(variables, p).block_until_ready(), repeats=repeats)
        rates[name], per_cpu[name] = 64 / s, 64 / cpu
        if normals_dir:
            np.save(Path(normals_dir) / f"{tag}-{name}.npy", normals[name])
    angles: dict[str, float] = {}
    for name in NET_DTYPES[1:] if timed else ():
        angles.update(angle_stats(normals[name], normals["float32"], name))
    return rates, per_cpu, angles, fusions


def angle_stats(a: np.ndarray, b: np.ndarray, prefix: str) -> dict[str, float]:
    """{prefix/max, prefix/p99, prefix/mean} of the angles in degrees between unoriented
    normals a (M, 3) and b (M, 3), as atan2(|a x b|, |a . b|) (exact near 0, where the
    arccos of a rounded dot product is not)."""
    a, b = a.astype(np.float64), b.astype(np.float64)
    sin = np.linalg.norm(np.cross(a, b), axis=1)
    deg = np.degrees(np.arctan2(sin, np.abs(np.sum(a * b, axis=1))))
    return {f"{prefix}/max": float(deg.max()), f"{prefix}/p99": float(np.percentile(deg, 99)),
            f"{prefix}/mean": float(deg.mean())}


def worker(args: argparse.Namespace) -> None:
    """One configuration in this process (XLA_FLAGS already set): prints one JSON line."""
    parts = set(args.parts.split(","))
    line: dict[str, Any] = {"config": args.worker, "round": args.round, "status": "ok",
                            "xla_flags": os.environ.get("XLA_FLAGS", "")}
    if args.worker == "torch":
        import torch

        rates, per_cpu = torch_matmuls(args.square, args.repeats)
        line.update(torch=torch.__version__, threads=os.cpu_count(), matmul_gflops=rates,
                    matmul_gflops_per_cpu_s=per_cpu)
        print(json.dumps(line), flush=True)
        return
    import jax

    line["jax"] = jax.__version__
    fusions: dict[str, dict] = {}
    if "hlo" in parts:  # compile only: which programs each configuration makes
        fusions.update(xla_matmuls(args.square, args.repeats, timed=False)[2])
        fusions.update(network(args.mesh, 1, 1, None, "", timed=False)[3])
    if "matmul" in parts:
        line["matmul_gflops"], line["matmul_gflops_per_cpu_s"], fm = xla_matmuls(
            args.square, args.repeats)
        fusions.update(fm)
        # What is known so far, in case the network then crashes the process.
        print(json.dumps(dict(line, status="partial", done="matmul", fusions=fusions)),
              flush=True)
    if "net" in parts:
        rates, per_cpu, angles, fn = network(args.mesh, args.batches, args.net_repeats,
                                             args.normals_dir, f"{args.tag}-{args.round}")
        line.update(net_patches_per_s=rates, net_patches_per_cpu_s=per_cpu, net_angle_deg=angles)
        fusions.update(fn)
    line["fusions"] = fusions
    print(json.dumps(line), flush=True)


def run_one(name: str, flags: str, src: str, rnd: int, args: argparse.Namespace,
            normals_dir: str) -> dict[str, Any]:
    """Runs one worker subprocess; its JSON line, or a line saying why there is none."""
    env = dict(os.environ, XLA_FLAGS=flags, PYTHONPATH=src)
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", name.split("@")[0],
           "--round", str(rnd), "--square", str(args.square), "--repeats", str(args.repeats),
           "--net-repeats", str(args.net_repeats), "--batches", str(args.batches),
           "--parts", args.parts, "--normals-dir", normals_dir, "--tag", name]
    if args.mesh:
        cmd += ["--mesh", args.mesh]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    if proc.returncode == 0 and lines:
        line = json.loads(lines[-1])
    else:  # the figures printed before the failure, if any
        unknown = re.search(r"Unknown flags? in XLA_FLAGS: ?(.*)", proc.stderr)
        line = json.loads(lines[-1]) if lines else {"xla_flags": flags}
        line.update(round=rnd, status="not available" if unknown else "failed",
                    message=(unknown.group(0) if unknown else proc.stderr[-600:]).strip(),
                    returncode=proc.returncode)
    line.update(config=name, src=src, wall_s=round(wall, 1))
    return line


def add_angles_to_default(lines: list[dict[str, Any]], normals_dir: str, ref: str) -> None:
    """Adds net_angle_deg_vs_default (each variant vs `ref`'s float32, same round)."""
    for line in lines:
        if line.get("status") != "ok" or "net_patches_per_s" not in line:
            continue
        ref_file = Path(normals_dir) / f"{ref}-{line['round']}-float32.npy"
        if not ref_file.is_file():
            continue
        reference = np.load(ref_file)
        line["net_angle_deg_vs_default"] = {}
        for name in line["net_patches_per_s"]:
            mine = np.load(Path(normals_dir) / f"{line['config']}-{line['round']}-{name}.npy")
            line["net_angle_deg_vs_default"].update(angle_stats(mine, reference, name))


def summaries(lines: list[dict[str, Any]], ref: str) -> list[dict[str, Any]]:
    """One line per configuration: median over rounds of every figure, ratio to `ref`."""
    def figures(line):
        out = {}
        for group in ("matmul_gflops", "matmul_gflops_per_cpu_s", "net_patches_per_s",
                      "net_patches_per_cpu_s", "net_angle_deg", "net_angle_deg_vs_default"):
            for key, value in line.get(group, {}).items():
                out[f"{group}/{key}"] = value
        return out

    by_config: dict[str, list[dict]] = {}
    for line in lines:
        by_config.setdefault(line["config"], []).append(line)
    medians = {}
    for name, group in by_config.items():
        ok = [f for f in map(figures, group) if f]  # failed lines may hold some figures
        keys = sorted({k for f in ok for k in f})
        medians[name] = {k: statistics.median(f[k] for f in ok if k in f) for k in keys}
    out = []
    for name, group in by_config.items():
        base = medians.get(ref, {})
        ratios = {k: v / base[k] for k, v in medians[name].items()
                  if k in base and base[k] and "angle" not in k}
        out.append({"summary": name, "status": group[0].get("status"),
                    "message": group[0].get("message"), "rounds": len(group),
                    "xla_flags": group[0].get("xla_flags"), "median": medians[name],
                    f"ratio_to_{ref}": ratios})
    return out


def parent(args: argparse.Namespace) -> None:
    configs = dict(CONFIGS, **dict(e.split("=", 1) for e in args.extra))
    names = list(CONFIGS) if args.configs == "all" else args.configs.split(",")
    names += [e.split("=", 1)[0] for e in args.extra]
    unknown = [n for n in names if n not in configs]
    if unknown:
        raise SystemExit(f"unknown --configs {unknown}; known: {', '.join(CONFIGS)}")
    srcs = [s.split("=", 1) for s in args.src] or [["", str(ROOT)]]
    jobs = [(f"{n}@{label}" if label else n, configs[n], path) for n in names
            for label, path in srcs]
    if args.torch:
        jobs.append(("torch", "", str(ROOT)))
    out = Path(args.out or ROOT / "bench" / "results"
               / f"{datetime.date.today().isoformat()}-xla-cpu-flags.jsonl")
    out.parent.mkdir(parents=True, exist_ok=True)
    lines = []
    with tempfile.TemporaryDirectory() as tmp:
        normals_dir = args.normals_dir or tmp
        Path(normals_dir).mkdir(parents=True, exist_ok=True)
        for rnd in range(args.rounds):
            shift = rnd % len(jobs)
            for name, flags, src in jobs[shift:] + jobs[:shift]:
                if name == "torch" and rnd > 0:
                    continue
                line = run_one(name, flags, src, rnd, args, normals_dir)
                print(json.dumps(line), flush=True)
                lines.append(line)
        ref = jobs[0][0]
        add_angles_to_default(lines, normals_dir, ref)
    with open(out, "a") as f:
        for line in lines:
            f.write(json.dumps(line) + "\n")
        for summary in summaries(lines, ref):
            print(json.dumps(summary), flush=True)
            f.write(json.dumps(summary) + "\n")
    print(f"wrote {out}", file=sys.stderr)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--configs", default="all", help=f"comma-separated, of: {', '.join(CONFIGS)}")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--repeats", type=int, default=5, help="timed calls per matmul")
    p.add_argument("--net-repeats", type=int, default=12, help="timed calls of the network")
    p.add_argument("--square", type=int, default=4096, help="n of the n^3 matmul")
    p.add_argument("--batches", type=int, default=16, help="64-patch batches for the angles")
    p.add_argument("--parts", default="matmul,net",
                   help="matmul, net, both, or hlo (compile the matmuls only: fusions)")
    p.add_argument("--mesh", default=None, help="mesh file to cut the patches from")
    p.add_argument("--torch", action="store_true", help="add the PyTorch reference worker")
    p.add_argument("--src", action="append", default=[], metavar="LABEL=PATH",
                   help="run each configuration with PYTHONPATH=PATH (repeatable)")
    p.add_argument("--extra", action="append", default=[], metavar="NAME=FLAGS",
                   help="one more configuration (repeatable), e.g. a flag to probe")
    p.add_argument("--out", default=None, help="JSON lines file (appended)")
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    p.add_argument("--round", type=int, default=0, help=argparse.SUPPRESS)
    p.add_argument("--normals-dir", default=None,
                   help="keep the normals there (default: a temporary folder), e.g. to "
                        "compare runs made at once; the reference is the first config")
    p.add_argument("--tag", default="", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.worker:
        worker(args)
    else:
        parent(args)


if __name__ == "__main__":
    main()
