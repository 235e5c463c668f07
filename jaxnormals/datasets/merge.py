"""Merging PCPNet-layout folders into one: renamed sources, training-only sources, and a
training list with repeated entries (clouds that weigh more in an epoch).

A merged folder holds symlinks (or copies) of the listed clouds' files and the concatenated
list files, so a training run reads it like any dataset. The options here are what the
recipes' fine-tuning stages need (recipes/bbox-v1.sh): a further draw of the training meshes
merged under new names (``--suffix``) and without its validation and test clouds
(``--train-only``), and a training list that lists some clouds again (``--repeat``), built
on the list an earlier merge wrote (``--train-from``).
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path

from jaxnormals.datasets import pcpnet
from jaxnormals.datasets.builtin import MARKER, write_marker
from jaxnormals.errors import ConfigError, InputError
from jaxnormals.io import read_shape_list, write_shape_list

#: Every cloud file a merge carries, by extension (the ones a source lacks are skipped).
CLOUD_EXTENSIONS = (".xyz", ".normals", ".curv", ".pidx")


def list_files() -> list[str]:
    """The PCPNet list files a merge concatenates: training, validation, the six test
    categories and the whole test split."""
    return [pcpnet.TRAINING_LIST, pcpnet.VALIDATION_LIST,
            *(f for _, f in pcpnet.TEST_CATEGORIES), pcpnet.TEST_ALL_LIST]


def _source_key(sources: Sequence[Path], key: str | os.PathLike, option: str) -> Path:
    """The source (resolved) that `key` names: a path given in `sources`, compared resolved."""
    wanted = Path(key).resolve()
    for source in sources:
        if source.resolve() == wanted:
            return wanted
    raise ConfigError(f"{option} names {str(key)!r}, which is not one of the sources "
                      f"{[str(s) for s in sources]}")


def _repeat_rules(sources: Sequence[Path], repeat: Mapping[str, int]
                  ) -> list[tuple[Path, str, int]]:
    """(resolved source, name substring or "", times) of each ``SOURCE[:TEXT]=N`` rule."""
    rules = []
    for spec, times in repeat.items():
        if not isinstance(times, int) or times < 1:
            raise ConfigError(f"--repeat {spec}={times}: the count must be an integer >= 1")
        path, text = spec, ""
        if not Path(spec).exists() and ":" in spec:
            path, text = spec.rsplit(":", 1)
            if not text:
                raise ConfigError(f"--repeat {spec}: the text after ':' is empty")
        rules.append((_source_key(sources, path, "--repeat"), text, times))
    return rules


def merge_datasets(out_dir: str | os.PathLike, *sources: str | os.PathLike, link: bool = True,
                   suffix: Mapping[str, str] | None = None,
                   train_only: Sequence[str | os.PathLike] = (),
                   repeat: Mapping[str, int] | None = None,
                   train_from: Mapping[str, str] | None = None,
                   train_list: str = pcpnet.TRAINING_LIST) -> Path:
    """Combines PCPNet-layout folders into one: list files are concatenated (in source order,
    duplicates dropped) and each listed cloud's files are symlinked (or copied) into `out_dir`.

    Sources are named in the keyword options by their path as given (compared resolved).
    With none of the options, the result is the plain merge (every list file concatenated).

    Args:
      out_dir: destination folder (created).
      *sources: dataset folders.
      link: symlink the cloud files (default; to the resolved source file, so a merge of a
        merge links the original files); copy them when False.
      suffix: {source: text} appended to the names of that source's clouds (files and list
        entries), e.g. a second draw of the same meshes as ``bunny100k_s1``.
      train_only: sources that give only the clouds of their training list (their validation
        and test clouds are left out, so the merged validation and test splits stay those of
        the other sources).
      repeat: {``SOURCE`` or ``SOURCE:TEXT``: N}: in `train_list`, that source's training
        clouds (with ``:TEXT``, those whose name in the source contains TEXT, e.g. the
        medium-noise level ``5.00e-02``) are listed N times in all. A cloud several rules
        match is listed the largest of their N times.
      train_from: {source: list file}: that source's entries of `train_list` are read from
        this list file of the source (e.g. the `train_list` an earlier merge wrote), verbatim,
        repeated entries included; its plain training list still goes into the merged one.
      train_list: the file name of the training list with the `repeat` and `train_from`
        rules applied. It is written in passes: pass 1 lists each source's training entries
        in source order (duplicates dropped, but a `train_from` list kept verbatim); pass
        r >= 2 lists again, in pass 1's order, the entries listed at least r times. When it is
        not PCPNet's training list, that list is written too, plain (without the rules).

    Returns:
      The output folder.

    Raises:
      InputError: a source's list names a missing cloud, or two sources hold different clouds
        of the same (suffixed) name. ConfigError: an option names no source, a bad repeat
        count, or a suffix that would make a name with a space or path separator.
    """
    out = Path(out_dir)
    given = [Path(s) for s in sources]
    if not given:
        raise ConfigError("merge needs at least one source folder")
    suffixes = {_source_key(given, k, "--suffix"): v for k, v in (suffix or {}).items()}
    for text in suffixes.values():
        if not text or any(c in text for c in " /\\"):
            raise ConfigError(f"--suffix {text!r}: a suffix must be non-empty, without spaces "
                              f"or path separators")
    only_train = {_source_key(given, k, "--train-only") for k in train_only}
    rules = _repeat_rules(given, repeat or {})
    verbatim = {_source_key(given, k, "--train-from"): v for k, v in (train_from or {}).items()}
    if train_list in list_files()[1:] or not train_list.endswith(".txt") or "/" in train_list:
        raise ConfigError(f"--train-list {train_list!r}: a .txt file name that is not one of "
                          f"the validation or test lists")
    out.mkdir(parents=True, exist_ok=True)
    merged: dict[str, list[str]] = {f: [] for f in list_files()}
    origin: dict[str, tuple[Path, str]] = {}  # merged name -> (resolved source, name there)
    passes: list[tuple[str, int]] = []  # pass 1 of train_list: (merged name, times listed)

    def take(source: Path, name: str, path: Path) -> str:
        """Links (or copies) one cloud of `source`; returns its merged name."""
        resolved = source.resolve()
        new = name + suffixes.get(resolved, "")
        if new in origin and origin[new] != (resolved, name):
            raise InputError(f"cloud {new!r} exists in both {origin[new][0]} and {source} "
                             f"(give one of them a --suffix)", path=path)
        if new not in origin:
            origin[new] = (resolved, name)
            for ext in CLOUD_EXTENSIONS:
                src = source / (name + ext)
                if not src.is_file():
                    continue
                dst = out / (new + ext)
                if dst.is_symlink() or dst.exists():
                    dst.unlink()
                if link:
                    dst.symlink_to(src.resolve())
                else:
                    shutil.copyfile(src, dst)
        return new

    def times(source: Path, name: str) -> int:
        hits = [n for s, text, n in rules if s == source.resolve() and text in name]
        return max(hits, default=1)

    for source in given:
        resolved = source.resolve()
        wanted = [pcpnet.TRAINING_LIST] if resolved in only_train else list(merged)
        for list_file in wanted:
            path = source / list_file
            if not path.is_file():
                continue
            for name in read_shape_list(path, check_exists=True, allow_empty=True):
                new = take(source, name, path)
                if new not in merged[list_file]:
                    merged[list_file].append(new)
                    if list_file == pcpnet.TRAINING_LIST and resolved not in verbatim:
                        passes.append((new, times(source, name)))
        if resolved in verbatim:
            path = source / verbatim[resolved]
            for name in read_shape_list(path, check_exists=True):
                passes.append((take(source, name, path), times(source, name)))
    rounds = max((n for _, n in passes), default=1)
    repeated = [name for r in range(1, rounds + 1) for name, n in passes if n >= r]
    for list_file, names in merged.items():
        if names:
            write_shape_list(out / list_file, names)
    if train_list != pcpnet.TRAINING_LIST or rules or verbatim:
        write_shape_list(out / train_list, repeated)
    (out / MARKER).unlink(missing_ok=True)
    info = {"kind": "merged", "sources": [str(s.resolve()) for s in given]}
    if suffixes or only_train or rules or verbatim or train_list != pcpnet.TRAINING_LIST:
        info.update({"suffix": {str(k): v for k, v in suffixes.items()},
                     "train_only": sorted(map(str, only_train)),
                     "repeat": [[str(s), text, n] for s, text, n in rules],
                     "train_from": {str(k): v for k, v in verbatim.items()},
                     "train_list": train_list, "train_entries": len(repeated)})
    write_marker(out, info)
    return out
