"""The ``jaxnormals`` command line (also ``python -m jaxnormals``).

    jaxnormals predict scan.ply -o scan_normals.ply             # shipped weights
    jaxnormals predict scan.xyz -o out.xyz --ckpt runs/cpu --orient
    jaxnormals predict a.laz b.e57 scans/ -o results/           # many files, one model load
    jaxnormals predict rgb.txt -o out.txt --columns x,y,z,r,g,b --viewpoint 0,0,10
    jaxnormals export runs/a runs/b -o runs/soup                # weight average of runs
    jaxnormals predict big.ply -o out.ply --distributed \
        --coordinator host0:1234 --num-processes 2 --process-id 0  # and 1 on the other
    jaxnormals --version

Every argument and path is checked before any work. Every expected failure (bad input
file, unwritable output, output equal to the input, missing model, mismatched scales)
prints ``error: ...`` to stderr and exits with status 2, without a traceback; Ctrl-C
exits with 130. A cloud's output is written only when its prediction succeeds.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence

from jaxnormals import flags, runtime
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
        description="Reads clouds (.ply, .xyz/.pts/.txt/.csv, .npy; .las/.laz/.e57 with "
                    "pip install 'jaxnormals[las]') and writes each with normals: the input "
                    "plus normals (every PLY property/element/comment, text column, LAS "
                    "dimension kept, in the input's precision; LAS normals as NormalX/Y/Z "
                    "extra bytes). Normals are unoriented unless --orient or --viewpoint is "
                    "given.")
    p.add_argument("inputs", nargs="+", metavar="INPUT",
                   help="point cloud files, or folders of them")
    p.add_argument("-o", "--output", required=True, metavar="OUTPUT",
                   help="the file to write (format from its extension), or a folder (an "
                        "existing one, a name without extension or ending in '/', or any "
                        "name with several inputs; created if missing): each result under "
                        "its input's name (.e57 inputs become .ply)")
    p.add_argument("--ckpt", metavar="MODEL", default=None,
                   help="a run or model folder, or 'default' for the shipped weights "
                        "(the default)")
    p.add_argument("--scales", type=flags.comma_list(flags.positive_float, what="scales"),
                   default=None, metavar="S,S,...",
                   help="patch radii as fractions of the bbox diagonal; must equal the "
                        "model's (checked), since they are part of the trained model")
    hood = p.add_mutually_exclusive_group()
    hood.add_argument("--neighbours", type=flags.positive_int, default=None, metavar="K",
                      help="the smallest patch is the K nearest points (the other scales keep "
                           "their ratio); default: the model's rule")
    hood.add_argument("--radius", type=flags.positive_float, default=None, metavar="R",
                      help="the smallest patch is the ball of radius R, in the cloud's units "
                           "(the other scales keep their ratio); default: the model's rule")
    p.add_argument("--fast-variation", type=flags.finite_float, default=None, metavar="T",
                   help="the fast path's surface-variation threshold: PCA normals where a "
                        "16-point neighbourhood is flatter than T, the network elsewhere; 0 "
                        "turns it off (and --share-angle 0 too: the network everywhere; "
                        "default: the model's)")
    p.add_argument("--wide-variation", type=flags.finite_float, default=None, metavar="T",
                   help="the fast path's wide tier: of the rest, PCA normals where a wide "
                        "neighbourhood (the model's, 512 points) is flatter than T (noisy, "
                        "dense scans); 0 turns it off (default: the model's)")
    p.add_argument("--share-angle", type=flags.finite_float, default=None, metavar="DEG",
                   help="the shared tier (knn models, dense queries): the network at every "
                        "4th point (the model's share_stride), and those normals' mean at the "
                        "points between where they agree within DEG degrees; 0 turns it off "
                        "(default: the model's)")
    p.add_argument("--dtype", choices=INFERENCE_DTYPES, default=None,
                   help="the network's compute dtype: auto = bfloat16 where matmuls in it are "
                        "fast (GPU, a CPU with AMX or AVX512-BF16), else float32 (default: "
                        "the model's)")
    p.add_argument("--columns", type=flags.column_names, default=None, metavar="NAME,...",
                   help="text/.npy inputs: the name of every column, e.g. x,y,z,r,g,b "
                        "(x,y,z required; nx,ny,nz mark normals). Default: a header line's "
                        "names, else x y z, the rest as extra columns except a unit-length "
                        "last three (normals)")
    p.add_argument("--batch-size", type=flags.positive_int, default=64,
                   help="patches per network call")
    p.add_argument("--seed", type=flags.non_negative_int, default=0,
                   help="seed of the random patch subsets")
    p.add_argument("--chunk-size", type=flags.positive_int, default=100_000,
                   help="points per chunk (does not change the result)")
    group = p.add_mutually_exclusive_group()
    group.add_argument("--orient", action="store_true",
                       help="orient consistently (MST propagation; outward on closed shapes)")
    group.add_argument("--viewpoint", type=flags.viewpoint, default=None, metavar="X,Y,Z",
                       help="orient every normal toward this point (e.g. the scanner)")
    p.add_argument("--k", type=flags.positive_int, default=10,
                   help="neighbours of the --orient graph")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.add_argument("-q", "--quiet", action="store_true", help="print nothing on success")
    flags.add_distributed(p, work="the clouds (or each cloud's points)")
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


def _trained_patches(summary: dict) -> str:
    """'knn 64, 256' for a knn model (its scales are not radii), else 'scales 0.01, 0.03'."""
    if summary.get("neighbours"):
        return "knn " + ", ".join(map(str, summary["neighbours"]))
    return "scales " + ", ".join(map(str, summary["scales"]))


def _tier_shares(hood: dict) -> str:
    """' (16-point PCA 30.0%, 512-point PCA 15.1%)' for a fast path of two tiers, else ''."""
    tiers = hood.get("fast_tiers", [])
    if len(tiers) < 2:
        return ""
    return " (" + ", ".join(f"{k}-point PCA {share:.1%}" for (k, _), share in
                            zip(tiers, hood["fast_shares"], strict=True)) + ")"


def _predict(args: argparse.Namespace) -> None:
    from jaxnormals import distributed, predict  # imports JAX: only when needed

    if args.distributed:  # before anything touches a device
        distributed.initialize(args.coordinator, args.num_processes, args.process_id)

    def report(summary: dict) -> None:
        hood = summary["neighbourhood"]
        for warning in hood["warnings"]:
            print(f"warning: {summary['input']}: {warning}", file=sys.stderr)
        if not args.quiet:
            print(f"{summary['input']}: patches {hood['rule']} (median radius "
                  f"{', '.join(f'{r:.4g}' for r in hood['radii'])} in the cloud's units, "
                  f"{', '.join(map(str, hood['points']))} points); fast path on "
                  f"{hood.get('fast_share', 0.0):.1%} of the points{_tier_shares(hood)}"
                  + (f"; shared tier on {hood['shared_share']:.1%}"
                     if hood.get("shared_share") else ""))
            print(f"{summary['output']}: {summary['points']} points, model "
                  f"{summary['model']} ({_trained_patches(summary)}), "
                  f"{summary['seconds']:.1f} s, {summary['points_per_second']:.0f} points/s",
                  flush=True)

    predict.predict_files(
        args.inputs, args.output, model=args.ckpt, scales=args.scales, columns=args.columns,
        orient=args.orient, viewpoint=args.viewpoint, k=args.k, batch_size=args.batch_size,
        seed=args.seed, chunk_size=args.chunk_size, radius=args.radius,
        neighbours=args.neighbours, fast_variation=args.fast_variation,
        wide_variation=args.wide_variation, share_angle=args.share_angle, dtype=args.dtype,
        progress=not (args.no_progress or args.quiet), report=report)


def main(argv: Sequence[str] | None = None) -> int:
    """Runs the command line; returns the exit status (0 ok, 2 error, 130 interrupted).

    Sets the process's malloc thresholds first (`runtime.tune_malloc`: without them a third
    of a prediction's CPU time went to page faults; ``JAXNORMALS_MALLOC=default`` keeps
    glibc's defaults).
    """
    runtime.tune_malloc()
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command == "predict":
        flags.check_distributed(parser, args)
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
