"""Evaluate normal estimators on a PCPNet-layout test set and print the paper's table.

    python evaluate.py --ckpt runs/ms-0.01-0.03-0.05                 # built-in test split
    python evaluate.py --ckpt runs/A --ckpt default -o results/ab    # side by side
    python evaluate.py --data pcpnet/ --testset testset_all.txt --ckpt runs/A
    python evaluate.py --baselines-only                              # PCA and jet only
    python evaluate.py --ckpt runs/A --radii 0.03,0.04 --testset validationset_whitenoise.txt
    python evaluate.py --data pcpnet/ --ckpt default --normals "DISE=out/dise"  # a peer's files

Baselines: ``--baselines pca,jet`` is the default whether or not checkpoints are given (they
are cheap at the .pidx points and belong beside the model in the table); ``--baselines none``
skips them. Without ``--ckpt`` only the baselines run. ``--normals NAME=DIR`` (repeatable)
scores normals computed elsewhere as a column NAME: DIR holds ``<shape>.normals`` for every
listed shape, one "nx ny nz" line per point of the cloud or per ``.pidx`` point (PCPNet's
formats; the row count decides). Each baseline is swept over
``--k-sweep`` and reported at the k with the lowest Average. Results go to ``--out``
(default ``results/<ckpt name>``, or ``results/baselines``); see ``jaxnormals.evaluation``.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

from jaxnormals.errors import ConfigError, JaxNormalsError


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The command line (see the module docstring)."""
    from jaxnormals import flags  # no JAX

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    flags.add_version(p)
    p.add_argument("--ckpt", action="append", default=[], metavar="RUN",
                   help="training run or checkpoint folder, or 'default' for the shipped weights "
                        "(repeat to compare models)")
    p.add_argument("--normals", action="append", default=[], metavar="NAME=DIR",
                   help="also score the normals in DIR/<shape>.normals (one row per point "
                        "or per .pidx point) as the column NAME (repeatable)")
    p.add_argument("--data", default=None, metavar="DIR",
                   help="PCPNet-layout folder (default: the built-in benchmark)")
    p.add_argument("--testset", default="testset_all.txt", metavar="LIST",
                   help="list file inside --data naming the test clouds")
    p.add_argument("-o", "--output", "--out", dest="out", default=None, metavar="DIR",
                   help="output folder")
    p.add_argument("--radii", default=None, metavar="R,R,...",
                   help="run every --ckpt at these patch radii (one per scale, fractions of "
                        "the bounding-box diagonal) instead of its trained ones: a diagnostic")
    p.add_argument("--all-points", action="store_true",
                   help="evaluate every point instead of the .pidx points")
    p.add_argument("--baselines", default="pca,jet",
                   help="comma-separated baselines (pca, jet) or 'none' (default: pca,jet)")
    p.add_argument("--baselines-only", action="store_true", help="evaluate only the baselines")
    p.add_argument("--k-sweep", default=None, metavar="K,K,...",
                   help="baseline neighbourhood sizes (default: 18,64,112,256)")
    p.add_argument("--no-plots", action="store_true", help="draw no pictures")
    p.add_argument("--plots", choices=("some", "all"), default="some",
                   help="'some': one cloud per category per method; 'all': every cloud")
    p.add_argument("--recompute", action="store_true",
                   help="recompute clouds already evaluated in --out")
    p.add_argument("--batch-size", type=flags.positive_int, default=64,
                   help="patches per network call")
    p.add_argument("--seed", type=flags.non_negative_int, default=0,
                   help="seed of the random patch subsets")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p.parse_args(argv)


def _csv(text: str, flag: str, cast: type = int) -> tuple:
    """``"1,2"`` -> ``(1, 2)`` with `cast` per item; a ConfigError naming `flag` otherwise."""
    try:
        return tuple(cast(t) for t in text.split(",") if t.strip())
    except ValueError:
        kind = "integers" if cast is int else "numbers"
        raise ConfigError(f"{flag} expects comma-separated {kind}, got {text!r}") from None


def _normals_method(spec: str):
    """``"NAME=DIR"`` -> the stored-normals method; a ConfigError naming --normals otherwise.

    NAME may hold '=' (``"DISE (k=64)=out/dise"``): the split is at the last '=' whose right
    side is a folder (at the last '=' when none is).
    """
    from jaxnormals import evaluation

    cuts = [i for i, ch in enumerate(spec) if ch == "="]
    cut = next((i for i in reversed(cuts) if os.path.isdir(spec[i + 1:])), cuts[-1] if cuts
               else -1)
    name, folder = spec[:cut], spec[cut + 1:]
    if cut < 0 or not name.strip() or not folder.strip():
        raise ConfigError(f"--normals expects NAME=DIR, got {spec!r}")
    try:
        return evaluation.normals_folder_method(folder, name=name.strip())
    except ConfigError as exc:
        raise ConfigError(f"--normals {spec}: {exc}") from None


def _check_stored(stored: list, data: str | os.PathLike, testset: str) -> None:
    """Every listed shape has a file in every --normals folder (before any work)."""
    from jaxnormals import evaluation
    from jaxnormals.io import read_shape_list

    names = read_shape_list(os.path.join(data, testset), check_exists=True)
    for m in stored:
        evaluation.check_normals_folder(m.fingerprint["normals_folder"], names, method=m.name)


def run(args: argparse.Namespace) -> int:
    """Runs the evaluation described by parsed arguments; returns the exit code."""
    from jaxnormals import baselines, evaluation
    from jaxnormals.datasets import ensure_builtin

    # Every argument is checked here, before a model is loaded or a benchmark built.
    if args.baselines_only and (args.ckpt or args.normals):
        raise ConfigError("--baselines-only cannot be combined with --ckpt or --normals")
    kinds = [] if args.baselines.strip().lower() == "none" else \
        [b.strip().lower() for b in args.baselines.split(",") if b.strip()]
    unknown = [b for b in kinds if b not in evaluation.BASELINE_KINDS]
    if unknown:
        raise ConfigError(f"--baselines: unknown baseline {unknown[0]!r}; choose from "
                          f"{', '.join(evaluation.BASELINE_KINDS)} or 'none'")
    if args.radii is not None and not args.ckpt:
        raise ConfigError("--radii applies to checkpoints: give --ckpt RUN")
    if not args.ckpt and not kinds and not args.normals:
        raise ConfigError("nothing to evaluate: give --ckpt RUN, --normals NAME=DIR or some "
                          "--baselines")
    k_sweep = baselines.DEFAULT_K_SWEEP if args.k_sweep is None else \
        _csv(args.k_sweep, "--k-sweep")
    if kinds and min(k_sweep, default=0) < 3:
        raise ConfigError(f"--k-sweep needs neighbourhood sizes >= 3, got {args.k_sweep!r}")
    radii = None if args.radii is None else _csv(args.radii, "--radii", float)
    if args.data is not None:
        for path, what in ((args.data, "folder"), (os.path.join(args.data, args.testset),
                                                   "list file")):
            if not (os.path.isdir(path) if what == "folder" else os.path.isfile(path)):
                raise ConfigError(f"--data/--testset: {what} {path} does not exist")
    stored = [_normals_method(spec) for spec in args.normals]
    if args.data is not None and stored:
        _check_stored(stored, args.data, args.testset)
    methods = []
    if args.ckpt:
        from jaxnormals.inference import at_radii, load_model

        names: dict[str, int] = {}
        for path in args.ckpt:
            if path == "default":  # the weights shipped inside the package
                from jaxnormals.predict import load_default_model

                model = load_default_model()
                name = "jaxnormals (shipped)"
            else:
                model = load_model(path)
                name = model.name
            if radii is not None:  # the same networks at other radii, named name@r1,r2
                model = at_radii(dataclasses.replace(model, name=name), radii)
                name = model.name
            names[name] = names.get(name, 0) + 1
            if names[name] > 1:
                name = f"{name}-{names[name]}"
            methods.append(evaluation.model_method(model, name=name, source=path,
                                                   batch_size=args.batch_size, seed=args.seed))
    data = args.data if args.data is not None else ensure_builtin(
        progress=not args.no_progress)
    if args.data is None and stored:
        _check_stored(stored, data, args.testset)
    methods += stored
    out = args.out or os.path.join(
        "results", "+".join(m.slug for m in methods) if methods else "baselines")
    start = time.perf_counter()
    res = evaluation.evaluate_methods(
        data, args.testset, methods, out_dir=out, baseline_kinds=kinds, k_sweep=k_sweep,
        all_points=args.all_points, plots="none" if args.no_plots else args.plots,
        progress=not args.no_progress, resume=not args.recompute)
    print("Angle RMSE (degrees), PCPNet protocol")
    if res.table and any(res.table.values()):
        print(evaluation.format_table(res.table))
    else:
        print("(no error computed: no evaluated cloud has ground-truth normals)")
    if res.plane_accuracy:
        print("Main-plane classification accuracy (%)")
        print(evaluation.format_table({n: {c: 100 * v for c, v in t.items()}
                                    for n, t in res.plane_accuracy.items()}))
    print(f"results in {out}/ (results.md, results.json, index.md, per_cloud/); "
          f"{time.perf_counter() - start:.1f} s")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point: parse, run, and turn JaxNormalsError into ``error: ...`` and exit code 2."""
    args = parse_args(argv)
    try:
        return run(args)
    except JaxNormalsError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted (finished clouds are saved; rerun to resume)", file=sys.stderr)
        return 130


if __name__ == "__main__":
    from jaxnormals import runtime  # no JAX

    runtime.restart_with_huge_pages()  # first: it re-executes the command
    sys.exit(main())
