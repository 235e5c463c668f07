"""The evaluation pipeline: every method on every cloud of a test list, then the reports.

Per cloud, each method whose saved record (:mod:`.records`) is missing or made with other
settings is run, scored and saved; then the tables are built from the records
(:mod:`.reports`), the pictures drawn (:mod:`.pictures`), and everything written.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from tqdm import tqdm

from jaxnormals import baselines
from jaxnormals.datasets import pcpnet
from jaxnormals.errors import ConfigError
from jaxnormals.evaluation.methods import BASELINE_KINDS, EvalCloud, Method, baseline_method
from jaxnormals.evaluation.pictures import make_plots
from jaxnormals.evaluation.records import FORMAT, load_record, query_for, read_cloud, run_one
from jaxnormals.evaluation.reports import (
    EvaluationResults,
    best_k_baseline,
    read_categories,
    scale_shares,
    tabulate,
    write_reports,
)
from jaxnormals.io import read_shape_list

__all__ = ["FALLBACK_K", "evaluate_methods"]

#: Neighbourhood size reported for a baseline when no cloud has ground truth to choose by.
FALLBACK_K = 64


def evaluate_methods(data_dir: str | os.PathLike, test_list: str,
                     methods: Mapping[str, Method] | Sequence[Method], *,
                     out_dir: str | os.PathLike, baseline_kinds: Sequence[str] = (),
                     k_sweep: Sequence[int] = baselines.DEFAULT_K_SWEEP,
                     all_points: bool = False, plots: bool | str = True,
                     progress: bool = True, resume: bool = True,
                     log: Callable[[str], None] | None = None) -> EvaluationResults:
    """Runs methods (and swept baselines) on a test list; writes and returns the results.

    Args:
      data_dir: PCPNet-layout folder (``<name>.xyz``, ``.normals``, ``.pidx``, list files).
      test_list: list file inside `data_dir` naming the clouds, e.g. ``"testset_all.txt"``.
      methods: the methods (a sequence, or a mapping whose keys are ignored); names must
        be distinct.
      out_dir: output folder (created).
      baseline_kinds: baselines to sweep over `k_sweep` (``"pca"``, ``"jet"``); each is
        reported at its best k (:func:`best_k_baseline`).
      k_sweep: neighbourhood sizes (points) of the sweep.
      all_points: evaluate every point instead of the ``.pidx`` points (clouds without a
        ``.pidx`` always use every point).
      plots: False/"none" = no pictures; True/"some" = the first cloud of each category per
        method; "all" = every cloud.
      progress: tqdm bar on stderr, one step per cloud.
      resume: reuse saved per-cloud results made with the same settings (False recomputes).
      log: where notes go as they arise (default: stderr).

    Returns:
      EvaluationResults (also written as results.json/.md, details.json, index.md).

    Raises:
      InputError: a missing/empty test list, a listed shape that is missing or malformed
        (named with its list), a method returning malformed normals.
      ConfigError: duplicate method names, bad ``plots`` or ``k_sweep``, nothing to run.
    """
    data_dir, out = Path(data_dir), Path(out_dir)
    say = log or (lambda msg: print(msg, file=sys.stderr))
    plot_mode = {True: "some", False: "none"}.get(plots, plots) if isinstance(plots, bool) \
        else str(plots)
    if plot_mode not in ("none", "some", "all"):
        raise ConfigError(f"plots must be 'none', 'some' or 'all', got {plots!r}")
    user = list(methods.values()) if isinstance(methods, Mapping) else list(methods)
    ks = sorted({int(k) for k in k_sweep})
    if baseline_kinds and (not ks or ks[0] < 3):
        raise ConfigError(f"k_sweep needs neighbourhood sizes >= 3, got {list(k_sweep)}")
    sweep: dict[str, list[Method]] = {}
    for kind in dict.fromkeys(b.strip().lower() for b in baseline_kinds):
        members = [baseline_method(kind, k=k) for k in reversed(ks)]  # largest k first:
        # its kNN query then serves the smaller ks (EvalCloud.knn)
        sweep[BASELINE_KINDS[kind]] = members
    everything = user + [m for ms in sweep.values() for m in ms]
    if not everything:
        raise ConfigError("nothing to evaluate: give at least one model or baseline")
    seen: dict[str, str] = {}
    for m in everything:
        if m.slug in seen:
            raise ConfigError(f"two methods share the name {m.name!r} (or folder {m.slug!r}); "
                              "rename one")
        seen[m.slug] = m.name

    list_path = data_dir / test_list
    names = read_shape_list(list_path, check_exists=True)
    names = list(dict.fromkeys(names))
    categories = read_categories(data_dir, names)
    query_mode = "all" if all_points else "pidx"
    settings = {m.name: {"format": FORMAT, "query": query_mode, **m.fingerprint}
                for m in everything}
    out.mkdir(parents=True, exist_ok=True)

    per_cloud: dict[str, dict[str, dict[str, Any]]] = {m.name: {} for m in everything}
    no_gt: list[str] = []
    bar = tqdm(names, desc="evaluating", unit="cloud", disable=not progress, file=sys.stderr,
               dynamic_ncols=True)
    for name in bar:
        todo = []
        for m in everything:
            rec = load_record(out, m, name, settings[m.name]) if resume else None
            if rec is None:
                todo.append(m)
            else:
                per_cloud[m.name][name] = rec
        if todo:
            cloud = read_cloud(data_dir, list_path, name)
            ec = EvalCloud(cloud, query_for(cloud, all_points))
            for m in todo:
                bar.set_postfix_str(f"{m.name}: {name}", refresh=True)
                per_cloud[m.name][name] = run_one(out, m, ec, settings[m.name])
        if all(per_cloud[m.name][name]["rmse"] is None for m in everything):
            no_gt.append(name)
    bar.close()

    notes: list[str] = []
    if no_gt:
        shown = ", ".join(no_gt[:5]) + (f" (and {len(no_gt) - 5} more)" if len(no_gt) > 5 else "")
        notes.append(f"{len(no_gt)} of {len(names)} cloud(s) have no ground-truth normals "
                     f"({shown}): their normals were predicted and written, but no error can "
                     "be computed for them.")
    listed = {c for cs in categories.values() for c in cs}
    unlisted = [n for n in names if n not in listed]
    if unlisted:
        notes.append(f"{len(unlisted)} evaluated cloud(s) belong to no category list and are "
                     "left out of the table (their per-cloud results are saved).")
    absent = [c for c, lst in pcpnet.TEST_CATEGORIES if c not in categories]
    if absent and "All" not in categories:
        notes.append("categories absent (no list file or no evaluated cloud): "
                     + ", ".join(absent) + "; the Average is over the categories present.")

    table: dict[str, dict[str, float]] = {}
    for m in user:
        table[m.name] = tabulate(per_cloud[m.name], categories)
    baseline_sweep: dict[str, dict[int, dict[str, float]]] = {}
    best: dict[str, int] = {}
    reported: list[Method] = []
    for disp, members in sweep.items():
        by_k = {int(m.fingerprint["k"]): tabulate(per_cloud[m.name], categories)
                for m in sorted(members, key=lambda m: m.fingerprint["k"])}
        baseline_sweep[disp] = by_k
        k = best_k_baseline(by_k)
        if k is None:
            k = min(ks, key=lambda x: (abs(x - FALLBACK_K), x))
            notes.append(f"{disp}: no ground truth to choose k by; reporting k={k}.")
        elif len(ks) > 1 and k in (ks[0], ks[-1]):
            notes.append(f"{disp}: the best k ({k}) is at the edge of the sweep {ks}; a wider "
                         "--k-sweep may do better.")
        best[disp] = k
        chosen = next(m for m in members if m.fingerprint["k"] == k)
        table[chosen.name] = by_k[k]
        reported.append(chosen)

    plane = {m.name: tabulate(per_cloud[m.name], categories, "plane_accuracy")
             for m in user if m.plane_classifier}
    plane = {k: v for k, v in plane.items() if v}
    scale_sel = {}
    for m in user:
        if m.scales is not None:
            shares = scale_shares(per_cloud[m.name], categories)
            if shares:
                scale_sel[m.name] = {"scales": list(m.scales), **shares}

    res = EvaluationResults(table=table, plane_accuracy=plane, scale_selection=scale_sel,
                            baseline_sweep=baseline_sweep, best_k=best,
                            per_cloud=per_cloud, categories=categories,
                            no_ground_truth=no_gt, out_dir=os.fspath(out), notes=notes)
    for n in notes:
        say("note: " + n)
    pictures: dict[str, list[tuple[str, str]]] = {}
    if plot_mode != "none":
        pictures = make_plots(out, data_dir, user + reported, per_cloud, categories,
                               all_clouds=plot_mode == "all", progress=progress)
    write_reports(out, res, pictures, data_dir=data_dir, test_list=test_list,
                   query_mode=query_mode)
    return res


