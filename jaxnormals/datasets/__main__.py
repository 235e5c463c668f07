"""Command line: ``python -m jaxnormals.datasets {builtin,meshes,scenes,strays,merge} ...``."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from jaxnormals.datasets import pcpnet
from jaxnormals.datasets.builtin import generate_builtin
from jaxnormals.datasets.merge import merge_datasets
from jaxnormals.datasets.meshes import (
    DEFAULT_MESH_SPLIT,
    MESH_EXTENSIONS,
    SPLITS,
    add_strays,
    convert_meshes,
)
from jaxnormals.datasets.scenes import write_scenes
from jaxnormals.errors import InputError, JaxNormalsError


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
    m.add_argument("--train", nargs="+", default=None,
                   help="with --test: the stems for training; the folder's other meshes (in "
                        "none of --train, --validation, --test) are left out (default: all "
                        "others train)")
    m.add_argument("--crops", type=int, default=0,
                   help="also this many cropped pieces of each training mesh (finer detail "
                        "relative to the patch radius; see crop_mesh)")
    m.add_argument("--crop-size", type=float, default=0.5,
                   help="the pieces' cube side, a fraction of the mesh's largest side")
    m.add_argument("--size-tag", default=pcpnet.SIZE_TAG,
                   help="tag between a cloud's stem and suffix (default PCPNet's 100k; e.g. 10k)")
    m.add_argument("--splits", nargs="+", choices=SPLITS, default=SPLITS,
                   help="convert only the meshes of these splits")
    r = sub.add_parser("scenes", help="rooms furnished with meshes, scanner-like density")
    r.add_argument("--meshes", required=True, type=Path, help="folder of obj/ply/off/stl files")
    r.add_argument("--out", required=True, type=Path, help="destination folder")
    r.add_argument("--split", choices=SPLITS, required=True,
                   help="which meshes of the default split furnish the rooms, and which list "
                        "the rooms go in")
    r.add_argument("--count", type=int, default=4, help="rooms")
    r.add_argument("--objects", type=int, default=6, help="meshes per room")
    r.add_argument("--num-points", type=int, default=300_000, help="points per cloud")
    r.add_argument("--num-pidx", type=int, default=5000, help="evaluated indices per cloud")
    r.add_argument("--seed", type=int, default=0, help="random seed")
    st = sub.add_parser("strays", help="copy a list's clouds with far stray points added")
    st.add_argument("--data", required=True, type=Path, help="source dataset folder")
    st.add_argument("--out", required=True, type=Path, help="destination folder")
    st.add_argument("--count", type=int, default=20, help="stray points per cloud")
    st.add_argument("--list", default=pcpnet.TEST_ALL_LIST, help="list file of the clouds")
    st.add_argument("--seed", type=int, default=0, help="random seed")
    for p in (b, m):
        p.add_argument("--num-points", type=int, default=100_000, help="points per cloud")
        p.add_argument("--num-pidx", type=int, default=5000, help="evaluated indices per cloud")
        p.add_argument("--seed", type=int, default=0, help="random seed")
    g = sub.add_parser(
        "merge", help="combine dataset folders (list files concatenated)",
        description="Combine PCPNet-layout folders: each list file is concatenated in source "
                    "order (duplicates dropped) and the listed clouds are symlinked (or "
                    "copied). The options name a source by its path as given. --train-list "
                    "writes a training list in passes: pass 1 lists every source's training "
                    "clouds in order (a --train-from list verbatim), pass r >= 2 lists again, "
                    "in that order, the entries a --repeat rule lists at least r times.",
        epilog="example (a second draw of the training meshes as *_s1, its medium-noise clouds "
               "and those of data/merged listed twice): merge --out data/merged2 data/merged "
               "data/meshes-s1 --suffix data/meshes-s1=_s1 --train-only data/meshes-s1 "
               "--train-list trainingset_mesh2med.txt --repeat data/merged:5.00e-02=2 "
               "--repeat data/meshes-s1:5.00e-02=2")
    g.add_argument("--out", required=True, type=Path, help="destination folder")
    g.add_argument("sources", nargs="+", type=Path, help="dataset folders")
    g.add_argument("--copy", action="store_true", help="copy cloud files instead of symlinks")
    g.add_argument("--suffix", action="append", default=[], metavar="SOURCE=TEXT",
                   help="append TEXT to the names of SOURCE's clouds (e.g. _s1 for a second "
                        "draw of the same meshes); without it a name in two sources is refused")
    g.add_argument("--train-only", action="append", default=[], metavar="SOURCE",
                   help="take only SOURCE's training clouds (not its validation or test ones)")
    g.add_argument("--repeat", action="append", default=[], metavar="SOURCE[:TEXT]=N",
                   help="in --train-list, list SOURCE's training clouds (with :TEXT those whose "
                        "name contains TEXT, e.g. 5.00e-02) N times; the largest N of the "
                        "rules that match a cloud counts")
    g.add_argument("--train-from", action="append", default=[], metavar="SOURCE=LIST",
                   help="SOURCE's entries of --train-list come from its list file LIST (e.g. "
                        "the --train-list of an earlier merge), verbatim with its repeats")
    g.add_argument("--train-list", default=pcpnet.TRAINING_LIST, metavar="NAME",
                   help="the file name of the training list the rules make (default "
                        f"{pcpnet.TRAINING_LIST}; another name keeps that one plain)")
    return parser


def _mesh_files(folder: Path) -> list[Path]:
    if not folder.is_dir():
        raise InputError("not a folder of meshes", path=folder)
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in MESH_EXTENSIONS)


def _pairs(items: list[str], option: str) -> dict[str, str]:
    """{KEY: VALUE} of ``KEY=VALUE`` arguments (split at the last '=')."""
    pairs = {}
    for item in items:
        key, eq, value = item.rpartition("=")
        if not eq or not key or not value:
            raise InputError(f"{option} {item!r}: expected KEY=VALUE")
        if key in pairs:
            raise InputError(f"{option} {key!r} given twice")
        pairs[key] = value
    return pairs


def _count(text: str, key: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise InputError(f"--repeat {key}={text}: N must be an integer") from None


def main(argv: list[str] | None = None) -> int:
    """Runs the command line; returns the exit status."""
    args = _parser().parse_args(argv)
    start = time.perf_counter()
    try:
        if args.command == "builtin":
            out = generate_builtin(args.out, seed=args.seed, num_points=args.num_points,
                                   num_pidx=args.num_pidx)
        elif args.command == "meshes":
            paths = _mesh_files(args.meshes)
            split = dict(DEFAULT_MESH_SPLIT)
            if args.train is not None and args.test is None:
                raise InputError("--train needs --test (and --validation): the whole split")
            if args.test is not None:
                named = {p.stem for p in paths}
                missing = sorted({*args.test, *args.validation, *(args.train or ())} - named)
                if args.train is not None and missing:
                    raise InputError(f"no mesh named {missing} in the folder", path=args.meshes)
                split = {p.stem: "train" for p in paths if args.train is None}
                split.update({s: "train" for s in args.train or ()})
                split.update({s: "validation" for s in args.validation})
                split.update({s: "test" for s in args.test})
                paths = [p for p in paths if p.stem in split]
            paths = [p for p in paths if split.get(p.stem, "train") in args.splits
                     or p.stem not in split]
            out = convert_meshes(paths, args.out, split=split, seed=args.seed,
                                 num_points=args.num_points, num_pidx=args.num_pidx,
                                 crops=args.crops, crop_size=args.crop_size,
                                 size_tag=args.size_tag)
        elif args.command == "scenes":
            paths = [p for p in _mesh_files(args.meshes)
                     if DEFAULT_MESH_SPLIT.get(p.stem) == args.split]
            out = write_scenes(paths, args.out, split=args.split, count=args.count,
                               seed=args.seed, num_points=args.num_points,
                               num_pidx=args.num_pidx, objects=args.objects)
        elif args.command == "strays":
            out = add_strays(args.data, args.out, count=args.count, seed=args.seed,
                             list_file=args.list)
        else:
            out = merge_datasets(args.out, *args.sources, link=not args.copy,
                                 suffix=_pairs(args.suffix, "--suffix"),
                                 train_only=args.train_only,
                                 repeat={k: _count(v, k) for k, v in
                                         _pairs(args.repeat, "--repeat").items()},
                                 train_from=_pairs(args.train_from, "--train-from"),
                                 train_list=args.train_list)
    except JaxNormalsError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {out} in {time.perf_counter() - start:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
