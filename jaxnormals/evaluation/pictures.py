"""The pictures of an evaluation, drawn from the saved per-cloud files.

    OUT/plots/<method>/<cloud>_error.png    angle error per evaluated point
    OUT/plots/<method>/<cloud>_scales.png   the scale the gate selected (multi-scale models)
    OUT/plots/<method>/<cloud>_planes.png   main-plane classification of a few patches

The drawing itself is :mod:`jaxnormals.plots`; this module picks the clouds and patches.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from jaxnormals.evaluation.methods import EvalCloud, Method
from jaxnormals.evaluation.records import record_path
from jaxnormals.io import PCPNetShape, read_pcpnet_cloud

#: Patches drawn per plane-classification picture.
PLANE_PLOT_PATCHES = 3
#: Categories whose first cloud gets a plane-classification picture (plots="some"); when
#: none of them is present, the first category's.
PLANE_PLOT_CATEGORIES = ("No noise", "High")


def _plot_clouds(categories: Mapping[str, Sequence[str]], done: Mapping[str, Any],
                 all_clouds: bool) -> list[tuple[str, str]]:
    """(category, cloud) pairs to draw: the first cloud per category, or all clouds."""
    pairs, seen = [], set()
    for cat, clouds in categories.items():
        for c in clouds:
            if c in done and c not in seen:
                pairs.append((cat, c))
                seen.add(c)
                if not all_clouds:
                    break
    if all_clouds:
        pairs += [("", c) for c in done if c not in seen]
    return pairs


def make_plots(out: Path, data_dir: Path, methods: Sequence[Method],
               per_cloud: Mapping[str, Mapping[str, Any]],
               categories: Mapping[str, Sequence[str]], *, all_clouds: bool,
               progress: bool) -> dict[str, list[tuple[str, str]]]:
    """Draws the pictures from the saved per-cloud files; returns method -> (caption, path
    relative to `out`)."""
    from jaxnormals import plots

    jobs = [(m, cat, c) for m in methods
            for cat, c in _plot_clouds(categories, per_cloud[m.name], all_clouds)]
    pictures: dict[str, list[tuple[str, str]]] = {m.name: [] for m in methods}
    clouds: dict[str, PCPNetShape] = {}
    for m, cat, c in tqdm(jobs, desc="plots", unit="cloud", disable=not progress,
                          file=sys.stderr, dynamic_ncols=True):
        if c not in clouds:
            clouds = {c: read_pcpnet_cloud(data_dir, c)}  # keep one cloud in memory
        cloud = clouds[c]
        with np.load(record_path(out, m, c, ".npz")) as z:
            q = z["query_indices"]
            err = z["errors_deg"] if "errors_deg" in z else None
            sel = z["selected_scale"] if "selected_scale" in z else None
        pts = cloud.points[q]
        folder = out / "plots" / m.slug
        label = f"{cat}: {c}" if cat else c
        if err is not None:
            p = plots.plot_error_cloud(pts, err, folder / f"{c}_error.png",
                                       title=f"{m.name} - {c}", rmse=per_cloud[m.name][c]["rmse"])
            pictures[m.name].append((f"{label} - angle error", os.path.relpath(p, out)))
        if sel is not None and m.scales is not None:
            p = plots.plot_scale_selection(pts, sel, folder / f"{c}_scales.png", scales=m.scales,
                                           title=f"{m.name} - {c}: selected scale")
            pictures[m.name].append((f"{label} - selected scale", os.path.relpath(p, out)))
        planes = all_clouds or cat in PLANE_PLOT_CATEGORIES or (
            cat == next(iter(categories), None)
            and not any(c in categories for c in PLANE_PLOT_CATEGORIES))
        if m.plane_patches is not None and cloud.normals is not None and planes:
            patches, pred, lab, radius = m.plane_patches(EvalCloud(cloud, q),
                                                         PLANE_PLOT_PATCHES, 0)
            p = plots.plot_plane_patches(patches, pred, lab, folder / f"{c}_planes.png",
                                         title=f"{m.name} - {c}", radius=radius)
            pictures[m.name].append((f"{label} - main-plane classification",
                                     os.path.relpath(p, out)))
    return pictures
