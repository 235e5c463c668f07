"""PCPNet's own PyTorch code and jaxnormals' PCPNet-equivalent network, timed in one process.

PCPNet's single-scale network (``pcpnet.PCPNet`` from a checkout of
https://github.com/paulguerrero/pcpnet, not shipped here: pass its folder) is timed as its
``train_pcpnet.py`` runs it: train mode, ``zero_grad``, the forward pass, its default loss
(``ms_euclidean`` on unoriented normals, the prediction rotated back by the point
transformer's matrix), ``backward`` and ``optim.SGD(lr=1e-4, momentum=0.9)``; inference in
eval mode under ``torch.no_grad``. Patches are `throughput.random_batch`'s, 500 points in
the unit ball (the cost does not depend on the values). Prints one JSON line per figure,
medians over repeats after a warm-up, in the form of `bench/throughput.py`;
``bench/throughput.py --pcpnet FILE`` takes them as its ``x_pcpnet`` reference in place of
the recorded figures.

Unless ``--torch-only``, each of ``--rounds`` rounds also times `bench/throughput.py`'s
``pcpnet-equivalent`` config (the same network in jaxnormals: point and feature transformers,
max pooling, the normal loss, SGD with momentum; the jitted step on a fixed device batch, and
inference in the best of ``--jax-layouts``) right after PCPNet's, so both share the machine's
state of the moment (its speed drifts by tens of percent within minutes here) and the
process's malloc settings. A ``summary`` line gives each figure's median over the rounds and
the median of the per-round ratios ``x_pcpnet``.

Usage: ``python bench/pcpnet_reference.py --pcpnet-dir PATH [--rounds 3] [--batch 64]
[--infer-batch 64] [--steps 10] [--repeats 3] [--torch-only] [--out FILE.jsonl]``.
Needs ``torch``. Unlike the commands, it does not restart itself with huge pages: set
``GLIBC_TUNABLES=glibc.malloc.hugetlb=1`` to time both with them.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import throughput  # noqa: E402  (bench/throughput.py)
from sampler import machine  # noqa: E402  (bench/sampler.py)

POINTS_PER_PATCH = 500


def load_pcpnet(folder: Path):
    """The ``pcpnet`` module of a PCPNet checkout (its ``pcpnet.py`` and ``utils.py``)."""
    if not (folder / "pcpnet.py").is_file():
        raise SystemExit(f"error: {folder}: no pcpnet.py here (a checkout of "
                         "https://github.com/paulguerrero/pcpnet is expected)")
    sys.path.insert(0, str(folder))
    import pcpnet
    return pcpnet


def rate(run_steps, steps: int, patches_per_step: int, repeats: int) -> float:
    """Patches/s of `steps` calls, from the median of `repeats` timings after two warm-up
    calls (`throughput.median_time`)."""
    run_steps(2)
    seconds = throughput.median_time(lambda: run_steps(steps), repeats=repeats, warmup=0)
    return steps * patches_per_step / seconds


def unit_of(figure: str) -> str:
    return "ratio" if figure.startswith("x_") else "patches/s"


def torch_runners(pcpnet, *, batch: int, infer_batch: int):
    """(train_steps, infer_steps) of PCPNet's network: each runs its argument's number of
    calls, as train_pcpnet.py trains and as its eval mode infers."""
    import torch
    torch.manual_seed(0)
    torch.set_num_threads(os.cpu_count() or 1)
    net = pcpnet.PCPNet(num_points=POINTS_PER_PATCH, output_dim=3)
    optimizer = torch.optim.SGD(net.parameters(), lr=1e-4, momentum=0.9)
    config = throughput.make_config("pcpnet-equivalent")

    def patches(n: int) -> torch.Tensor:
        # throughput.random_batch's (n, 1, 500, 3) patches as PCPNet's (n, 3, 500).
        cut = np.asarray(throughput.random_batch(config, n).patches)[:, 0]
        return torch.from_numpy(np.ascontiguousarray(cut.transpose(0, 2, 1)))

    train_points, infer_points = patches(batch), patches(infer_batch)
    target = torch.nn.functional.normalize(torch.randn(batch, 3), dim=1)

    def train_steps(steps: int) -> None:
        net.train()
        for _ in range(steps):
            optimizer.zero_grad()
            pred, rotation, _, _ = net(train_points)
            # train_pcpnet.compute_loss, 'unoriented_normals' with 'ms_euclidean'.
            pred = torch.bmm(pred.unsqueeze(1), rotation.transpose(2, 1)).squeeze(1)
            loss = torch.min((pred - target).pow(2).sum(1),
                             (pred + target).pow(2).sum(1)).mean()
            loss.backward()
            optimizer.step()

    def infer_steps(steps: int) -> None:
        net.eval()
        with torch.no_grad():
            for _ in range(steps):
                net(infer_points)

    return train_steps, infer_steps


def jax_runners(layouts: str):
    """(train_steps, train batch, [(infer_steps, batch, layout)]) of `bench/throughput.py`'s
    pcpnet-equivalent config, compiled once."""
    import jax

    from jaxnormals import nets
    from jaxnormals.training import create_train_state, make_train_step

    config = throughput.make_config("pcpnet-equivalent")
    batch = config.train.batch_size
    data = throughput.random_batch(config, batch)
    holder = [create_train_state(config, jax.random.key(0))]
    compiled = make_train_step(config).lower(holder[0], data).compile()

    def train_steps(steps: int) -> None:
        for _ in range(steps):
            holder[0], metrics = compiled(holder[0], data)
        jax.block_until_ready(metrics)

    variables = nets.init(jax.random.key(0), config.model)
    infer = []
    for infer_batch, chunk in throughput.parse_layouts(layouts):
        x = throughput.random_batch(config, infer_batch).patches
        fn = jax.jit(lambda v, p, c=chunk: nets.apply(v, p, config=config.model,
                                                       chunk_size=c)[0])
        forward = fn.lower(variables, x).compile()

        def infer_steps(steps: int, forward=forward, x=x) -> None:
            for _ in range(steps):
                out = forward(variables, x)
            out.block_until_ready()

        infer.append((infer_steps, infer_batch, f"{infer_batch}/{chunk or infer_batch}"))
    return train_steps, batch, infer


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pcpnet-dir", type=Path, required=True,
                        help="a checkout of github.com/paulguerrero/pcpnet")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--batch", type=int, default=64, help="train batch (PCPNet's default)")
    parser.add_argument("--infer-batch", type=int, default=64)
    parser.add_argument("--steps", type=int, default=10, help="calls per timing")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--jax-layouts", default="64,256/8",
                        help="jaxnormals inference layouts, as bench/throughput.py's")
    parser.add_argument("--torch-only", action="store_true", help="PCPNet's code alone")
    parser.add_argument("--out", type=Path, help="also append the JSON lines to this file")
    args = parser.parse_args(argv)

    try:
        import torch
    except ImportError:
        raise SystemExit("error: bench/pcpnet_reference.py needs torch (pip install torch)") \
            from None
    pcpnet = load_pcpnet(args.pcpnet_dir)
    torch_train, torch_infer = torch_runners(pcpnet, batch=args.batch,
                                             infer_batch=args.infer_batch)
    if not args.torch_only:
        jax_train, jax_batch, jax_infer = jax_runners(args.jax_layouts)
    info = {"machine": machine(), "torch": torch.__version__,
            "threads": torch.get_num_threads(), "code": "paulguerrero/pcpnet pcpnet.PCPNet",
            "glibc_tunables": os.environ.get("GLIBC_TUNABLES", "")}

    def emit(line: dict) -> None:
        text = json.dumps({**line, **info})
        print(text, flush=True)
        if args.out:
            with args.out.open("a") as f:
                f.write(text + "\n")

    per_round: dict[str, list[float]] = {}
    for round_ in range(args.rounds):
        figures = {
            "pcpnet_train_patches_per_s":
                rate(torch_train, args.steps, args.batch, args.repeats)}
        if not args.torch_only:
            figures["jax_train_patches_per_s"] = rate(jax_train, args.steps, jax_batch,
                                                      args.repeats)
        figures["pcpnet_infer_patches_per_s"] = rate(torch_infer, args.steps,
                                                     args.infer_batch, args.repeats)
        if not args.torch_only:
            layouts = {layout: rate(run, args.steps, b, args.repeats)
                       for run, b, layout in jax_infer}
            figures["jax_infer_patches_per_s"] = max(layouts.values())
            figures["x_pcpnet_train"] = (figures["jax_train_patches_per_s"]
                                         / figures["pcpnet_train_patches_per_s"])
            figures["x_pcpnet_infer"] = (figures["jax_infer_patches_per_s"]
                                         / figures["pcpnet_infer_patches_per_s"])
        for name, value in figures.items():
            per_round.setdefault(name, []).append(value)
            line = {"round": round_, "figure": name, "config": "pcpnet",
                    "value": round(value, 2), "unit": unit_of(name)}
            if name == "jax_infer_patches_per_s":
                line["all_layouts"] = {k: round(v, 1) for k, v in layouts.items()}
            emit(line)
    for name, values in per_round.items():
        # The figure names without "round" are what bench/throughput.py --pcpnet reads.
        emit({"summary": True, "figure": name, "config": "pcpnet", "rounds": len(values),
              "value": round(statistics.median(values), 2), "unit": unit_of(name),
              **({"batch": args.infer_batch if "infer" in name else args.batch}
                 if name.startswith("pcpnet_") else {})})


if __name__ == "__main__":
    main()
