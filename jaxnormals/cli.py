"""The ``jaxnormals`` command line (also ``python -m jaxnormals``).

    jaxnormals predict scan.ply -o scan_normals.ply             # shipped weights
    jaxnormals predict scan.xyz -o out.xyz --ckpt runs/cpu --orient
    jaxnormals predict scan.npy -o out.npy --viewpoint 0,0,10
    jaxnormals export runs/a runs/b -o runs/soup                # weight average of runs

Every expected failure (bad input file, unwritable output, missing model, mismatched
scales) prints ``error: ...`` to stderr and exits with status 2, without a traceback;
Ctrl-C exits with 130. Nothing is written unless prediction succeeds.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence

from jaxnormals import runtime
from jaxnormals.errors import InputError, JaxNormalsError

__all__ = ["build_parser", "main"]


def _viewpoint(text: str) -> tuple[float, float, float]:
    try:
        values = tuple(float(v) for v in text.replace(" ", "").split(","))
    except ValueError:
        values = ()
    if len(values) != 3 or not all(abs(v) < float("inf") for v in values):
        raise argparse.ArgumentTypeError(f"expected three finite numbers x,y,z, got {text!r}")
    return values  # type: ignore[return-value]


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def _non_negative(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = -1
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text!r}")
    return value


def _scale(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = -1.0
    if not 0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``jaxnormals`` command."""
    parser = argparse.ArgumentParser(
        prog="jaxnormals", description="Learned normal estimation for 3D point clouds.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    p = sub.add_parser(
        "predict", help="estimate the normals of a point cloud file",
        description="Reads a cloud (.ply ASCII/binary, .xyz/.pts/.txt 'x y z' rows, .npy "
                    "(N, 3)) and writes it with normals nx ny nz (PLY properties, six text "
                    "columns, or an (N, 6) .npy). Normals are unoriented unless --orient or "
                    "--viewpoint is given.")
    p.add_argument("input", metavar="INPUT", help="the point cloud to read")
    p.add_argument("-o", "--output", required=True, metavar="OUTPUT",
                   help="the file to write (format from its extension)")
    p.add_argument("--ckpt", metavar="RUN", default=None,
                   help="a run folder written by train.py (default: the shipped weights)")
    p.add_argument("--scales", type=_scale, nargs="+", default=None, metavar="S",
                   help="patch radii as fractions of the bbox diagonal; must equal the "
                        "model's (checked), since they are part of the trained model")
    hood = p.add_mutually_exclusive_group()
    hood.add_argument("--neighbours", type=_positive, default=None, metavar="K",
                      help="the smallest patch is the K nearest points (the other scales keep "
                           "their ratio); default: the model's rule")
    hood.add_argument("--radius", type=_scale, default=None, metavar="R",
                      help="the smallest patch is the ball of radius R, in the cloud's units "
                           "(the other scales keep their ratio); default: the model's rule")
    p.add_argument("--fast-variation", type=float, default=None, metavar="T",
                   help="the fast path's surface-variation threshold: PCA normals where a "
                        "16-point neighbourhood is flatter than T, the network elsewhere; 0 "
                        "runs the network everywhere (default: the model's)")
    p.add_argument("--batch-size", type=_positive, default=64, help="patches per network call")
    p.add_argument("--seed", type=_non_negative, default=0,
                   help="seed of the random patch subsets")
    p.add_argument("--chunk-size", type=_positive, default=100_000,
                   help="points per chunk (does not change the result)")
    group = p.add_mutually_exclusive_group()
    group.add_argument("--orient", action="store_true",
                       help="orient consistently (MST propagation; outward on closed shapes)")
    group.add_argument("--viewpoint", type=_viewpoint, default=None, metavar="X,Y,Z",
                       help="orient every normal toward this point (e.g. the scanner)")
    p.add_argument("--k", type=_positive, default=10,
                   help="neighbours of the --orient graph")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.add_argument("-q", "--quiet", action="store_true", help="print nothing on success")
    e = sub.add_parser(
        "export", help="write a run's weights (or several runs' average) as a model folder",
        description="Writes the variables of a training run, without optimizer state, as a "
                    "folder that --ckpt, evaluate.py and load_model read. With several runs "
                    "of one architecture (fine-tuned from one another), writes their uniform "
                    "weight average (a model soup).")
    e.add_argument("runs", nargs="+", metavar="RUN", help="run or model folders")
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

    target = os.path.realpath(args.output)
    if any(os.path.realpath(r) == target for r in args.runs):
        raise InputError("the output folder is one of the runs read; name another folder",
                         path=args.output)
    models = [inference.load_model(r, which=args.which) for r in args.runs]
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


def _predict(args: argparse.Namespace) -> None:
    from jaxnormals import predict  # imports JAX: only when needed

    summary = predict.predict_file(
        args.input, args.output, model=args.ckpt, scales=args.scales, orient=args.orient,
        viewpoint=args.viewpoint, k=args.k, batch_size=args.batch_size, seed=args.seed,
        chunk_size=args.chunk_size, radius=args.radius, neighbours=args.neighbours,
        fast_variation=args.fast_variation, progress=not (args.no_progress or args.quiet))
    hood = summary["neighbourhood"]
    for warning in hood["warnings"]:
        print(f"warning: {args.input}: {warning}", file=sys.stderr)
    if not args.quiet:
        print(f"{args.input}: patches {hood['rule']} (median radius "
              f"{', '.join(f'{r:.4g}' for r in hood['radii'])} in the cloud's units, "
              f"{', '.join(map(str, hood['points']))} points); fast path on "
              f"{hood.get('fast_share', 0.0):.1%} of the points")
        print(f"{args.output}: {summary['points']} points, model {summary['model']} "
              f"(scales {', '.join(map(str, summary['scales']))}), "
              f"{summary['seconds']:.1f} s, {summary['points_per_second']:.0f} points/s")


def main(argv: Sequence[str] | None = None) -> int:
    """Runs the command line; returns the exit status (0 ok, 2 error, 130 interrupted).

    Sets the process's malloc thresholds first (`runtime.tune_malloc`: without them a third
    of a prediction's CPU time went to page faults; ``JAXNORMALS_MALLOC=default`` keeps
    glibc's defaults).
    """
    runtime.tune_malloc()
    args = build_parser().parse_args(argv)
    try:
        if args.command == "predict":
            _predict(args)
        elif args.command == "export":
            _export(args)
    except JaxNormalsError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted (nothing written)", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())


def entry_point() -> None:
    """The console script: `main`, and after Ctrl-C an immediate exit.

    After an interrupt the interpreter's normal shutdown can crash inside XLA's threads
    (seen as a segfault after "interrupted"); nothing is left to clean up by then, so
    the process exits at once with 130.
    """
    code = main()
    if code == 130:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(130)
    sys.exit(code)
