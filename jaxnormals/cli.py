"""The ``jaxnormals`` command line (also ``python -m jaxnormals``).

    jaxnormals predict scan.ply -o scan_normals.ply             # shipped weights
    jaxnormals predict scan.xyz -o out.xyz --model runs/cpu --orient consistent
    jaxnormals predict a.laz b.e57 scans/ -o results/           # many files, one model load
    jaxnormals predict rgb.txt -o out.txt --columns x,y,z,r,g,b --orient 0,0,10
    jaxnormals predict scan.e57 -o out.ply --orient sensor --picture
    jaxnormals predict big.ply -o out.ply --preset exact --set inference.chunk_size=50000
    jaxnormals export runs/a runs/b -o runs/soup                # weight average of runs
    jaxnormals predict big.ply -o out.ply --distributed host0:1234,2,0  # and ...,2,1
    jaxnormals --version

The predict options are those of `jaxnormals.estimate_normals` (`options.PredictOptions`).
Every argument and path is checked before any work; a bad one prints ``error: ...`` and
exits with status 2, without a traceback. Of many clouds, one that fails is reported and the
others go on; the run ends with a summary and status 2 if any failed. Ctrl-C exits with 130.
A cloud's output is written only when its prediction succeeds.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence

from jaxnormals import flags, options, runtime
from jaxnormals.config import INFERENCE_DTYPES
from jaxnormals.errors import InputError, JaxNormalsError

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``jaxnormals`` command."""
    parser = argparse.ArgumentParser(
        prog="jaxnormals", description="Learned normal estimation for 3D point clouds.")
    flags.add_version(parser)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    p = sub.add_parser(
        "predict", help="estimate the normals of point cloud files",
        description="Writes each cloud with normals (every field kept). Expert settings: "
                    "--set inference.FIELD=VALUE (config.InferenceConfig).")
    flags.add_version(p)
    p.add_argument("inputs", nargs="+", metavar="INPUT",
                   help="point cloud files, or folders of them")
    p.add_argument("-o", "--output", required=True, metavar="OUTPUT",
                   help="the file to write (format from its extension), or a folder")
    p.add_argument("--model", "--ckpt", dest="model", metavar="MODEL", default=None,
                   help="a run or model folder (default: the shipped weights)")
    p.add_argument("--neighbourhood", default=None, metavar="RULE",
                   type=_option_type(options.Neighbourhood.parse),
                   help="model (the default), knn:K (K nearest points) or radius:R (the "
                        "cloud's units)")
    p.add_argument("--preset", choices=[m.value for m in options.Preset], default="balanced",
                   help="exact: the network everywhere; balanced (default); fast")
    p.add_argument("--orient", default=None, metavar="HOW",
                   type=_option_type(options.Orientation.parse),
                   help="none (default), consistent, X,Y,Z (face a point) or sensor")
    p.add_argument("--dtype", choices=INFERENCE_DTYPES, default=None,
                   help="the network's compute dtype (default: the model's)")
    p.add_argument("--batch-size", type=flags.positive_int, default=options.DEFAULT_BATCH_SIZE,
                   help="patches per network call on each device")
    p.add_argument("--seed", type=flags.non_negative_int, default=0,
                   help="seed of the random patch subsets")
    p.add_argument("--set", action="append", default=[], dest="settings",
                   metavar="inference.FIELD=VALUE", help="an expert setting (repeatable)")
    p.add_argument("--columns", type=flags.column_names, default=None, metavar="NAME,...",
                   help="text/.npy inputs: every column's name, e.g. x,y,z,r,g,b")
    p.add_argument("--picture", nargs="?", const=True, default=None, metavar="PATH",
                   help="also draw each result as a PNG (default: beside it)")
    p.add_argument("-q", "--quiet", action="store_true",
                   help="print nothing on success")
    flags.add_distributed_value(p, work="the clouds (or each cloud's points)")
    e = sub.add_parser(
        "export", help="write a run's weights (or several runs' average) as a model folder",
        description="Writes the variables of a training run, without optimizer state, as a "
                    "folder that --ckpt, evaluate.py and load_model read. With several runs "
                    "of one architecture (fine-tuned from one another), writes their uniform "
                    "weight average (a model soup).")
    e.add_argument("runs", nargs="+", metavar="RUN",
                   help="run or model folders, or 'default' (the shipped weights)")
    e.add_argument("-o", "--output", required=True, metavar="DIR",
                   help="the folder to write (an earlier export there is replaced)")
    e.add_argument("--which", choices=("best", "last"), default="best",
                   help="each run's best-validation checkpoint (default) or its last")
    e.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="override a config field of the written model, e.g. "
                        "inference.fast_variation=0.01 (not its parameter layout)")
    return parser


def _export(args: argparse.Namespace) -> None:
    from jaxnormals import config, inference, predict  # imports JAX: only when needed

    runs = [str(predict.default_model_path()) if r == predict.DEFAULT_MODEL else r
            for r in args.runs]
    target = os.path.realpath(args.output)
    if any(os.path.realpath(r) == target for r in runs):
        raise InputError("the output folder is one of the runs read; name another folder",
                         path=args.output)
    models = [inference.load_model(r, which=args.which) for r in runs]
    model = models[0] if len(models) == 1 else inference.average_models(
        models, name=os.path.basename(os.path.normpath(args.output)))
    if args.set:
        changed = config.validate(config.override(model.config, args.set))
        if not config.same_network(changed.model, model.config.model):
            raise InputError(f"--set {' '.join(args.set)} changes the network's parameters; "
                             "only patch, compute and inference fields may change on export")
        model = inference.Model(changed, model.variables, model.name)
    out = predict.export_model(model, args.output)
    print(f"{out}: {'average of ' if len(models) > 1 else ''}{', '.join(args.runs)}")


def _option_type(parse):
    """An argparse type from an `options` parser (an InputError becomes a usage error)."""
    def convert(text: str):
        try:
            return parse(text)
        except InputError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    convert.__name__ = "value"
    return convert


def _trained_patches(summary: dict) -> str:
    """'knn 64, 256' for a knn model (its scales are not radii), else 'scales 0.01, 0.03'."""
    if summary.get("neighbours"):
        return "knn " + ", ".join(map(str, summary["neighbours"]))
    return "scales " + ", ".join(map(str, summary["scales"]))


def _printer(quiet: bool):
    """The `write_normals` report callback: warnings and failures on stderr, one line per
    cloud (where its normals came from, its patches, its output) unless `quiet`."""
    def report(kind: str, item) -> None:
        if kind == "skipped":
            if not quiet:
                print(f"skipped: {item[0]}: {item[1]}", flush=True)
            return
        if kind == "failed":
            print(f"error: {item[1]}", file=sys.stderr, flush=True)
            return
        hood = item["neighbourhood"]
        for warning in hood["warnings"]:
            print(f"warning: {item['input']}: {warning}", file=sys.stderr)
        if quiet:
            return
        unreached = [line.split(":")[0] for line in hood["stages"]
                     if "override does not apply" in line]
        note = (f"; the neighbourhood override does not reach {', '.join(unreached)} (they "
                f"use their own)" if unreached else "")
        print(f"{item['input']}: normals from {hood['sources_text']}; patches: "
              f"{hood['patches']}{note}")
        print(f"{item['output']}: {item['points']} points, model {item['model']} "
              f"({_trained_patches(item)}), {item['seconds']:.1f} s, "
              f"{item['points_per_second']:.0f} points/s"
              + (f"; {item['holes']} points without coordinates "
                 + ("kept, with NaN normals" if item["holes_kept"] else "left out")
                 if item.get("holes") else "")
              + (f"; picture {item['picture']}" if item.get("picture") else ""), flush=True)

    return report


def _predict(args: argparse.Namespace) -> int:
    from jaxnormals import distributed, predict  # imports JAX: only when needed

    choices = options.PredictOptions(
        neighbourhood=args.neighbourhood, preset=args.preset, orient=args.orient,
        dtype=args.dtype, batch_size=args.batch_size, seed=args.seed,
        settings=tuple(args.settings))
    if args.distributed is not None:  # before anything touches a device
        distributed.initialize(*args.distributed)
    done = predict.write_normals(args.inputs, args.output, choices, model=args.model,
                                 columns=args.columns, picture=args.picture,
                                 progress=not args.quiet, report=_printer(args.quiet))
    total = len(done.written) + len(done.failed) + len(done.skipped)
    if total > 1 and distributed.is_main() and (not args.quiet or done.failed):
        print(f"{len(done.written)} written, {len(done.skipped)} skipped, "
              f"{len(done.failed)} failed"
              + "".join(f"\n  failed: {reason}" for _, reason in done.failed),
              file=sys.stderr if done.failed else sys.stdout, flush=True)
    return 0 if done.ok else 2


def main(argv: Sequence[str] | None = None) -> int:
    """Runs the command line; returns the exit status (0 ok, 2 error, 130 interrupted).

    Sets the process's malloc thresholds first (`runtime.tune_malloc`: without them much
    of a prediction's CPU time goes to page faults; ``JAXNORMALS_MALLOC=default`` keeps
    glibc's defaults).
    """
    runtime.tune_malloc()
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.command == "predict":
            return _predict(args)
        if args.command == "export":
            _export(args)
    except JaxNormalsError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted (nothing written)", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    runtime.restart_with_huge_pages()
    sys.exit(main())


def entry_point() -> None:
    """The console script: `main`, and after Ctrl-C an immediate exit.

    After an interrupt the interpreter's normal shutdown can crash inside XLA's threads
    (seen as a segfault after "interrupted"); nothing is left to clean up by then, so
    the process exits at once with 130. The process is first restarted with huge pages for
    malloc's large blocks where that helps (`runtime.restart_with_huge_pages`).
    """
    runtime.restart_with_huge_pages()
    code = main()
    if code == 130:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(130)
    sys.exit(code)
