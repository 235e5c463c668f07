"""Command line: ``python -m jaxnormals.datasets {builtin,meshes,merge} ...``."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from jaxnormals.datasets.builtin import generate_builtin
from jaxnormals.datasets.meshes import MESH_EXTENSIONS, convert_meshes, merge_datasets
from jaxnormals.errors import JaxNormalsError


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m jaxnormals.datasets",
                                     description="Write datasets in the PCPNet layout.")
    sub = parser.add_subparsers(dest="command", required=True)
    b = sub.add_parser("builtin", help="the built-in benchmark of analytic shapes")
    b.add_argument("--out", required=True, type=Path, help="destination folder")
    m = sub.add_parser("meshes", help="sample a folder of meshes (default split for the "
                                      "shared meshes; see DEFAULT_MESH_SPLIT)")
    m.add_argument("--meshes", required=True, type=Path, help="folder of obj/ply/off/stl files")
    m.add_argument("--out", required=True, type=Path, help="destination folder")
    m.add_argument("--test", nargs="*", default=None,
                   help="mesh stems for the test split (all others train) instead of the default")
    m.add_argument("--validation", nargs="*", default=(), help="stems for validation (with --test)")
    m.add_argument("--crops", type=int, default=0,
                   help="also this many cropped pieces of each training mesh (finer detail "
                        "relative to the patch radius; see crop_mesh)")
    m.add_argument("--crop-size", type=float, default=0.5,
                   help="the pieces' cube side, a fraction of the mesh's largest side")
    for p in (b, m):
        p.add_argument("--num-points", type=int, default=100_000, help="points per cloud")
        p.add_argument("--num-pidx", type=int, default=5000, help="evaluated indices per cloud")
        p.add_argument("--seed", type=int, default=0, help="random seed")
    g = sub.add_parser("merge", help="combine dataset folders (list files concatenated)")
    g.add_argument("--out", required=True, type=Path, help="destination folder")
    g.add_argument("sources", nargs="+", type=Path, help="dataset folders")
    g.add_argument("--copy", action="store_true", help="copy cloud files instead of symlinks")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Runs the command line; returns the exit status."""
    args = _parser().parse_args(argv)
    start = time.perf_counter()
    try:
        if args.command == "builtin":
            out = generate_builtin(args.out, seed=args.seed, num_points=args.num_points,
                                   num_pidx=args.num_pidx)
        elif args.command == "meshes":
            paths = sorted(p for p in args.meshes.iterdir()
                           if p.suffix.lower() in MESH_EXTENSIONS)
            split = None
            if args.test is not None:
                split = {p.stem: "train" for p in paths}
                split.update({s: "validation" for s in args.validation})
                split.update({s: "test" for s in args.test})
            out = convert_meshes(paths, args.out, split=split, seed=args.seed,
                                 num_points=args.num_points, num_pidx=args.num_pidx,
                                 crops=args.crops, crop_size=args.crop_size)
        else:
            out = merge_datasets(args.out, *args.sources, link=not args.copy)
    except JaxNormalsError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {out} in {time.perf_counter() - start:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
