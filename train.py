"""Train a jaxnormals model: argument parsing that fills a config and calls the library.

    python train.py --scales 0.05                          # single scale, CPU preset
    python train.py --scales 0.01,0.03,0.05                # multi-scale model
    python train.py --config configs/paper.py --scales 0.03 --data /data/pcpnet
    python train.py --scales 0.01,0.03,0.05 --init-from runs/a,runs/b,runs/c
    python train.py --scales 0.03,0.04 --init-from default  # fine-tune the shipped weights
    python train.py --workdir runs/x --resume               # continue an interrupted run
    python train.py --set train.learning_rate=3e-4 --set model.pooling=mean
    python train.py --epochs 5 --set train.epochs=3         # the later wins: 3 epochs

--scales, --data, --epochs, --batch-size, --seed and --init-from are shorthands of --set
(each flag's help names its field), applied with it in command-line order.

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


# The common flags are documented shorthands of --set: `--epochs 5` appends the string
# "train.epochs=5" to the list that --set fills, at its place on the command line, and
# build_config applies that one list with config.override. The last assignment of a field
# wins, whichever form it came in: `--epochs 5 --set train.epochs=3` trains 3 epochs.
# (flag, config field, argparse type, metavar, help)
SHORTHANDS = (
    ("--scales", "model.scales", None, "R,R,...", "comma-separated patch radii (fractions "
     "of the bbox diagonal); one trains a single-scale network, several the multi-scale "
     "model"),
    ("--data", "data.data_dir", None, "DIR", "PCPNet-layout folder (default: the built-in "
     "benchmark)"),
    ("--epochs", "train.epochs", "positive_int", "N", "epochs to train"),
    ("--batch-size", "train.batch_size", "positive_int", "B", "patches per step"),
    ("--seed", "train.seed", "non_negative_int", "S", "the run's seed (initialisation and "
     "data order)"),
    ("--init-from", "train.init_from", None, "RUN,RUN,...", "comma-separated single-scale "
     "run folders, one per scale; or one run with as many scales ('default': the shipped "
     "weights), to fine-tune it (at its radii or at new ones)"),
)


class _SetField(argparse.Action):
    """A shorthand of --set: ``--flag VALUE`` appends "FIELD=VALUE" to ``args.set``."""

    def __init__(self, option_strings, dest, *, field: str, **kwargs):
        super().__init__(option_strings, "set", default=argparse.SUPPRESS, **kwargs)
        self.field = field

    def __call__(self, parser, namespace, values, option_string=None):
        namespace.set = [*(getattr(namespace, "set", None) or []), f"{self.field}={values}"]


def parse_args(argv=None) -> argparse.Namespace:
    """The command line; the shorthands' assignments are in ``args.set``, in order."""
    from jaxnormals import flags  # no JAX

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    flags.add_version(p)
    p.add_argument("--config", default=str(DEFAULT_PRESET),
                   help="preset file with get_config() (default: configs/cpu.py)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="override any config field (repeatable); the flags below are "
                   "shorthands of it,\nand of two assignments of one field the later wins")
    for flag, field, kind, metavar, text in SHORTHANDS:
        p.add_argument(flag, action=_SetField, field=field, metavar=metavar,
                       type=getattr(flags, kind) if kind else None,
                       help=f"{text}\n(shorthand of --set {field}={metavar})")
    p.add_argument("--workdir", help="run folder (default: runs/<preset>-<scales>)")
    p.add_argument("--resume", action="store_true", help="continue the run in --workdir "
                   "(with its config.json, unless model.scales is set)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    flags.add_distributed(p, work="each batch (every process samples its own rows)")
    args = p.parse_args(argv)
    flags.check_distributed(p, args)
    return args


def _last_assignment(assignments, field: str) -> str | None:
    """The value of the last ``field=value`` among `assignments`, None if none sets it."""
    values = [raw for key, eq, raw in (a.partition("=") for a in assignments)
              if eq and key.strip() == field]
    return values[-1].strip() if values else None


def _with_shipped_weights(config):
    """``train.init_from`` with the model name 'default' replaced by the shipped weights."""
    import dataclasses

    if not config.train.init_from:
        return config
    from jaxnormals.inference import DEFAULT_MODEL, default_model_path

    runs = tuple(str(default_model_path()) if r == DEFAULT_MODEL else r
                 for r in config.train.init_from)
    return dataclasses.replace(config, train=dataclasses.replace(config.train, init_from=runs))


def build_config(args: argparse.Namespace):
    """The config of the command line: the preset (given the scales, when set, so that it
    can derive fields from them) or, with --resume, the run's config.json; then every
    assignment of --set and its shorthands, in order."""
    from jaxnormals import config as config_lib

    scales_text = _last_assignment(args.set, "model.scales")
    try:
        scales = ([float(s) for s in scales_text.split(",") if s.strip()]
                  if scales_text else None)
    except ValueError:
        scales = None  # the model.scales override below reports it
    config = config_lib.load_preset(args.config, scales=scales)
    if args.resume and args.workdir and scales_text is None and (
            Path(args.workdir) / "config.json").is_file():
        config = config_lib.load_json(Path(args.workdir) / "config.json")
    config = _with_shipped_weights(config_lib.override(config, args.set))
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
    from jaxnormals import runtime  # no JAX

    runtime.restart_with_huge_pages()  # first: it re-executes the command
    sys.exit(main())
