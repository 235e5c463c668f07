"""Train a jaxnormals model: argument parsing that fills a config and calls the library.

    python train.py --scales 0.05                          # single scale, CPU preset
    python train.py --scales 0.01,0.03,0.05                # multi-scale model
    python train.py --config configs/paper.py --scales 0.03 --data /data/pcpnet
    python train.py --scales 0.01,0.03,0.05 --init-from runs/a,runs/b,runs/c
    python train.py --scales 0.03,0.04 --init-from default  # fine-tune the shipped weights
    python train.py --workdir runs/x --resume               # continue an interrupted run
    python train.py --set train.learning_rate=3e-4 --set model.pooling=mean

Several processes or hosts: start the same command in each with --distributed (see the
README): every process samples its own rows of each batch and the gradients are averaged
over every device of every process.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
DEFAULT_PRESET = HERE / "configs" / "cpu.py"


def parse_args(argv=None) -> argparse.Namespace:
    from jaxnormals import flags  # no JAX

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    flags.add_version(p)
    p.add_argument("--config", default=str(DEFAULT_PRESET),
                   help="preset file with get_config() (default: configs/cpu.py)")
    p.add_argument("--scales", help="comma-separated patch radii (fractions of the bbox "
                   "diagonal); one trains a single-scale network, several the multi-scale model")
    p.add_argument("--data", help="PCPNet-layout folder (default: the built-in benchmark)")
    p.add_argument("--workdir", help="run folder (default: runs/<preset>-<scales>)")
    p.add_argument("--epochs", type=flags.positive_int)
    p.add_argument("--batch-size", type=flags.positive_int)
    p.add_argument("--seed", type=flags.non_negative_int)
    p.add_argument("--init-from", help="comma-separated single-scale run folders, one per "
                   "scale; or one run with as many scales ('default': the shipped weights), "
                   "to fine-tune it (at its radii or at new ones)")
    p.add_argument("--resume", action="store_true", help="continue the run in --workdir")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="override any config field (repeatable)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    flags.add_distributed(p, work="each batch (every process samples its own rows)")
    args = p.parse_args(argv)
    flags.check_distributed(p, args)
    return args


def _runs(text: str) -> str:
    """``--init-from`` with the model name 'default' replaced by the shipped weights' folder."""
    from jaxnormals.predict import DEFAULT_MODEL, default_model_path

    return ",".join(str(default_model_path()) if r.strip() == DEFAULT_MODEL else r.strip()
                    for r in text.split(","))


def build_config(args: argparse.Namespace):
    from jaxnormals import config as config_lib

    try:
        scales = [float(s) for s in args.scales.split(",") if s.strip()] if args.scales else None
    except ValueError:
        scales = None  # the model.scales override below reports it
    config = config_lib.load_preset(args.config, scales=scales)
    if args.resume and args.workdir and not args.scales and (
            Path(args.workdir) / "config.json").is_file():
        config = config_lib.load_json(Path(args.workdir) / "config.json")
    overrides = []
    if args.scales:
        overrides.append(f"model.scales={args.scales}")
    if args.data:
        overrides.append(f"data.data_dir={args.data}")
    if args.epochs is not None:
        overrides.append(f"train.epochs={args.epochs}")
    if args.batch_size is not None:
        overrides.append(f"train.batch_size={args.batch_size}")
    if args.seed is not None:
        overrides.append(f"train.seed={args.seed}")
    if args.init_from:
        overrides.append(f"train.init_from={_runs(args.init_from)}")
    config = config_lib.override(config, overrides + list(args.set))
    return config_lib.validate(config)


def main(argv=None) -> int:
    args = parse_args(argv)
    from jaxnormals.errors import JaxNormalsError

    try:
        config = build_config(args)
        if args.distributed:  # before anything touches a device
            from jaxnormals import distributed

            distributed.initialize(args.coordinator, args.num_processes, args.process_id)
        import jax

        from jaxnormals.training import train_and_evaluate

        main_process = jax.process_index() == 0  # only process 0 prints
        workdir = args.workdir or os.path.join(
            "runs", f"{config.name}-" + "-".join(f"{s:g}" for s in config.model.scales))
        if main_process:
            print(f"training {config.name} at scales {config.model.scales} into {workdir}"
                  + (f" ({jax.process_count()} processes)" if jax.process_count() > 1 else ""),
                  file=sys.stderr)
        summary = train_and_evaluate(config, workdir, resume=args.resume,
                                     progress=not args.no_progress)
    except JaxNormalsError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as stop:
        # SIGTERM (a scheduler) exits 143, Ctrl-C 130, as shells report them.
        signum = getattr(stop, "signum", signal.SIGINT)
        print(str(stop) if hasattr(stop, "signum")
              else "interrupted: checkpoint saved; continue with --resume", file=sys.stderr)
        return 128 + int(signum)
    summary.pop("final_state")
    if main_process:
        print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
