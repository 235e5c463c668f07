"""Where each result goes: the input and output files of a prediction, all checked first."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

from jaxnormals.errors import InputError
from jaxnormals.io.formats import CLOUD_EXTENSIONS, check_extension
from jaxnormals.io.scans import E57_EXTENSIONS, LAS_EXTENSIONS

__all__ = ["output_name", "plan_outputs"]


def output_name(path: Path) -> str:
    """The file name a result of input `path` takes in an output folder: the input's, with
    ``.ply`` for an ``.e57`` input (E57 is read only)."""
    if path.suffix.lower() in E57_EXTENSIONS:
        return path.stem + ".ply"
    return path.name


def _expand(inputs: Sequence[str | os.PathLike]) -> tuple[list[Path], bool]:
    """The input files (a folder: the clouds directly inside it, sorted); and whether a
    folder was given."""
    files: list[Path] = []
    folder_given = False
    for item in inputs:
        path = Path(item)
        if path.is_dir():
            folder_given = True
            found = sorted(p for p in path.iterdir() if p.is_file()
                           and not p.name.startswith(".")
                           and p.suffix.lower() in CLOUD_EXTENSIONS)
            if not found:
                raise InputError(f"no point cloud file in this folder (looked for "
                                 f"{', '.join(CLOUD_EXTENSIONS)})", path=path)
            files += found
        elif not path.exists():
            raise InputError("file not found", path=path)
        elif not path.is_file():
            raise InputError("not a file", path=path)
        else:
            files.append(path)
    return files, folder_given


def _writable_folder(folder: Path, target: Path, *, create: bool) -> None:
    """Raises unless `folder` exists and is writable, or (with `create`) could be created:
    its nearest existing ancestor is a writable folder."""
    if not create and not folder.is_dir():
        problem = "is not a folder" if folder.exists() else "does not exist"
        raise InputError(f"cannot write output: folder {folder} {problem}", path=target)
    probe = folder
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if not probe.is_dir():
        raise InputError(f"cannot write output: {probe} is not a folder", path=target)
    if probe != folder and not os.access(probe, os.W_OK | os.X_OK):
        raise InputError(f"cannot create output folder {folder}: {probe} is not writable",
                         path=target)
    if probe == folder and not os.access(folder, os.W_OK | os.X_OK):
        raise InputError(f"cannot write output: folder {folder} is not writable", path=target)


def _same_file(a: Path, b: Path) -> bool:
    try:
        return b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


def plan_outputs(inputs: Sequence[str | os.PathLike],
                 output: str | os.PathLike) -> list[tuple[Path, Path]]:
    """Pairs every input cloud with the file its result is written to, checking it all.

    Args:
      inputs: cloud files, or folders (every cloud file directly inside, sorted by name).
      output: a folder (created when the first result is written) when it is an existing
        folder, ends with a path separator, has no extension, or there are several inputs
        or a folder input; else the output file of the one input. In a folder each result
        takes its input's file name (``.ply`` for an ``.e57`` input).
    Returns:
      (input, output) path pairs, in input order.
    Raises:
      InputError: a missing input, an unsupported or unwritable extension, a folder with no
        cloud, an output that is one of the inputs (any spelling of its path, links
        included), two inputs with one output name, LAS/LAZ output of a non-LAS input, a
        missing optional package, an output folder that cannot be written or created.
    """
    if not inputs:
        raise InputError("no input file given")
    files, folder_given = _expand(inputs)
    out = Path(output)
    into_folder = (out.is_dir() or str(output).endswith((os.sep, "/")) or not out.suffix
                   or len(files) > 1 or folder_given)
    pairs = [(src, out / output_name(src) if into_folder else out) for src in files]
    seen: dict[Path, Path] = {}
    for src, dst in pairs:
        in_ext = check_extension(src)
        out_ext = check_extension(dst, output=True)
        if out_ext in LAS_EXTENSIONS and in_ext not in LAS_EXTENSIONS:
            raise InputError(f"LAS/LAZ output needs a LAS/LAZ input (its header, scales and "
                             f"offsets are reused); {src} is {in_ext}: write .ply or .xyz",
                             path=dst)
        if dst.is_dir():
            raise InputError("the output is a folder, not a file", path=dst)
        same = next((other for other in files if _same_file(other, dst)), None)
        if same is not None:
            raise InputError(f"the output is the input file {same}; name another file or "
                             f"folder (inputs are never overwritten)", path=dst)
        key = Path(os.path.realpath(dst))
        if key in seen:
            raise InputError(f"{seen[key]} and {src} would both be written to this file",
                             path=dst)
        seen[key] = src
        _writable_folder(dst.parent, dst, create=into_folder)
    return pairs
