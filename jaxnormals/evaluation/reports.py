"""Reports: category tables from per-cloud records, and every document an evaluation writes.

    OUT/results.json   {"methods": {NAME: {"No noise": x, ..., "Average": x}}}
    OUT/results.md     the angle-RMSE table (Markdown), then notes, the baseline sweep,
                       plane accuracy and scale selection
    OUT/details.json   plane accuracy, scale selection, the baseline sweep, categories
    OUT/index.md       the same tables with the pictures (:mod:`.pictures`)

The numbers come from :mod:`jaxnormals.metrics` (the PCPNet protocol); this module only
groups, formats and writes them.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from jaxnormals import metrics
from jaxnormals.datasets import pcpnet
from jaxnormals.io import atomic_write, read_shape_list

__all__ = [
    "EvaluationResults",
    "best_k_baseline",
    "format_table",
    "markdown_table",
    "read_categories",
    "results_json",
    "tabulate",
    "write_results",
]


@dataclasses.dataclass(frozen=True)
class EvaluationResults:
    """Everything an evaluation produced (also written to ``out_dir``).

    Attributes:
      table: method name -> category table of angle RMSE (degrees), the paper's table; the
        baselines appear once, at their best k.
      plane_accuracy: method name -> category table of plane-classification accuracy in
        [0, 1] (models with the classifier only).
      scale_selection: method name -> {"scales": [...], category: [% per scale]}
        (multi-scale models only).
      baseline_sweep: baseline display name (``"PCA"``) -> {k: category table}.
      best_k: baseline display name -> chosen k.
      per_cloud: method name -> cloud -> record (rmse, plane accuracy, scale counts, ...).
      categories: category -> evaluated clouds.
      no_ground_truth: clouds without ``.normals`` (predicted and written, not scored).
      out_dir: the output folder.
      notes: human-readable remarks (also printed and written to results.md).
    """

    table: dict[str, dict[str, float]]
    plane_accuracy: dict[str, dict[str, float]]
    scale_selection: dict[str, dict[str, Any]]
    baseline_sweep: dict[str, dict[int, dict[str, float]]]
    best_k: dict[str, int]
    per_cloud: dict[str, dict[str, dict[str, Any]]]
    categories: dict[str, list[str]]
    no_ground_truth: list[str]
    out_dir: str
    notes: list[str]

    def details(self) -> dict[str, Any]:
        """The JSON document written as ``details.json``."""
        return {"methods": results_json(self.table)["methods"],
                "plane_accuracy": self.plane_accuracy, "scale_selection": self.scale_selection,
                "baseline_sweep": {b: {str(k): t for k, t in s.items()}
                                   for b, s in self.baseline_sweep.items()},
                "best_k": self.best_k, "categories": self.categories,
                "no_ground_truth": self.no_ground_truth, "notes": self.notes}


# --- tables from records -------------------------------------------------------------------


def read_categories(data_dir: str | os.PathLike, clouds: Sequence[str]) -> dict[str, list[str]]:
    """The test categories of the evaluated clouds, from the category list files present.

    Each of ``pcpnet.TEST_CATEGORIES`` whose list file exists in `data_dir` contributes its
    clouds that are among `clouds`; a category with none is left out. When no category
    list exists, or none holds an evaluated cloud (a validation list, say), every cloud
    forms one category ``"All"``.

    Args:
      data_dir: the PCPNet-layout folder.
      clouds: the evaluated cloud names.

    Returns:
      {category: [cloud names]} in the benchmark's order.

    Raises:
      InputError: a category list that cannot be read (named, with its line).
    """
    wanted = set(clouds)
    out: dict[str, list[str]] = {}
    present = pcpnet.categories_present(data_dir)
    for cat, list_file in present:
        names = read_shape_list(Path(data_dir) / list_file, check_exists=False,
                                allow_empty=True)
        chosen = [n for n in names if n in wanted]
        if chosen:
            out[cat] = chosen
    if not out:
        out["All"] = list(clouds)
    return out


def best_k_baseline(tables_by_k: Mapping[int, Mapping[str, float]]) -> int | None:
    """The neighbourhood size whose table has the lowest Average (ties: the smaller k).

    Args:
      tables_by_k: k -> category table (with ``"Average"``, degrees).

    Returns:
      The best k, or None when no table has an Average (no ground truth anywhere).
    """
    scored = [(float(t[metrics.AVERAGE]), int(k)) for k, t in tables_by_k.items()
              if metrics.AVERAGE in t and math.isfinite(float(t[metrics.AVERAGE]))]
    return min(scored)[1] if scored else None


def tabulate(per_cloud: Mapping[str, Mapping[str, Any]], categories: Mapping[str, Sequence[str]],
             key: str = "rmse") -> dict[str, float]:
    """A category table of one per-cloud quantity (clouds where it is None are skipped).

    Args:
      per_cloud: cloud -> its per-cloud record (``{"rmse": degrees | None, ...}``).
      categories: category -> clouds.
      key: which record field to average (``"rmse"`` or ``"plane_accuracy"``).

    Returns:
      {category: mean over its clouds, ..., "Average": mean of the categories}; a category
      with no usable cloud is left out.
    """
    values = {c: float(r[key]) for c, r in per_cloud.items() if r.get(key) is not None}
    cats = {cat: [c for c in clouds if c in values] for cat, clouds in categories.items()}
    return metrics.category_table(values, {k: v for k, v in cats.items() if v})


def scale_shares(per_cloud: Mapping[str, Mapping[str, Any]],
                 categories: Mapping[str, Sequence[str]]) -> dict[str, list[float]]:
    """Category -> share (%) of the evaluated points at which each scale was selected."""
    out = {}
    for cat, clouds in categories.items():
        counts = [per_cloud[c]["scale_counts"] for c in clouds
                  if c in per_cloud and per_cloud[c].get("scale_counts") is not None]
        if counts:
            total = np.sum(np.asarray(counts, dtype=np.float64), axis=0)
            out[cat] = [float(x) for x in 100.0 * total / max(total.sum(), 1.0)]
    return out


# --- formatting ----------------------------------------------------------------------------


def results_json(methods: Mapping[str, Mapping[str, float]]) -> dict:
    """The results document: ``{"methods": {NAME: {"No noise": x, ..., "Average": x}}}``.

    Args:
      methods: method name -> category table (as returned by ``metrics.category_table``),
        degrees.

    Returns:
      JSON-serialisable dict; each method's keys in ``CATEGORY_ORDER`` then ``Average``.
    """
    out = {}
    for name, table in methods.items():
        row = {c: float(table[c]) for c in metrics.ordered_categories(table)}
        if metrics.AVERAGE in table:
            row[metrics.AVERAGE] = float(table[metrics.AVERAGE])
        out[str(name)] = row
    return {"methods": out}


def _rows(methods: Mapping[str, Mapping[str, float]]) -> list[str]:
    rows = metrics.ordered_categories(c for t in methods.values() for c in t)
    if any(metrics.AVERAGE in t for t in methods.values()):
        rows.append(metrics.AVERAGE)
    return rows


def _cell(table: Mapping[str, float], row: str) -> str:
    v = table.get(row)
    return "-" if v is None or not math.isfinite(float(v)) else f"{float(v):.2f}"


def markdown_table(methods: Mapping[str, Mapping[str, float]]) -> str:
    """Markdown table: one column per method, rows in ``CATEGORY_ORDER`` then ``Average``.

    Args:
      methods: method name -> category table, degrees.

    Returns:
      str, values with 2 decimals, ``-`` where a method lacks a category.
    """
    names = list(methods)
    lines = ["| Category | " + " | ".join(names) + " |",
             "|---|" + "---:|" * len(names)]
    for row in _rows(methods):
        cells = [_cell(methods[n], row) for n in names]
        label = f"**{row}**" if row == metrics.AVERAGE else row
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def format_table(methods: Mapping[str, Mapping[str, float]]) -> str:
    """The same table as aligned plain text, for the terminal.

    Args:
      methods: method name -> category table, degrees.

    Returns:
      str, one line per row, right-aligned columns of 2-decimal values.
    """
    names = list(methods)
    rows = _rows(methods)
    grid = [["Category", *names]] + [[r, *(_cell(methods[n], r) for n in names)] for r in rows]
    widths = [max(len(line[i]) for line in grid) for i in range(len(grid[0]))]
    out = []
    for li, line in enumerate(grid):
        out.append("  ".join([line[0].ljust(widths[0])]
                             + [c.rjust(w) for c, w in zip(line[1:], widths[1:], strict=True)]))
        if li == 0:
            out.append("  ".join("-" * w for w in widths))
    return "\n".join(out) + "\n"


def percent_tables(tables: Mapping[str, Mapping[str, float]]) -> dict[str, dict[str, float]]:
    """Fractions in [0, 1] -> percentages, table by table."""
    return {n: {c: 100.0 * v for c, v in t.items()} for n, t in tables.items()}


def _extra_markdown(res: EvaluationResults, *, data_dir: Path, test_list: str,
                    query_mode: str) -> str:
    parts = [f"Data: `{data_dir}` / `{test_list}`; evaluated points: "
             + ("every point" if query_mode == "all" else "the `.pidx` points")
             + "; angle error = arccos(|<n, n_gt>|); RMSE per cloud, mean per category."]
    if res.notes:
        parts.append("\n".join(f"- {n}" for n in res.notes))
    if res.baseline_sweep:
        cols = {f"{b} k={k}": t for b, s in res.baseline_sweep.items() for k, t in s.items()}
        parts.append("## Baseline neighbourhood sweep (angle RMSE, degrees)\n\n"
                     + markdown_table(cols)
                     + "\nReported at the best k: "
                     + ", ".join(f"{b} k={k}" for b, k in res.best_k.items()) + ".")
    if res.plane_accuracy:
        parts.append("## Main-plane classification accuracy (%, against the LPFC labels)\n\n"
                     + markdown_table(percent_tables(res.plane_accuracy)))
    for name, sel in res.scale_selection.items():
        scales = sel["scales"]
        head = "| Category | " + " | ".join(f"r={s:g}" for s in scales) + " |"
        rows = [head, "|---|" + "---:|" * len(scales)]
        rows += [f"| {cat} | " + " | ".join(f"{v:.1f}" for v in shares) + " |"
                 for cat, shares in sel.items() if cat != "scales"]
        parts.append(f"## Scale selection of {name} (% of points per scale)\n\n"
                     + "\n".join(rows) + "\n")
    return "\n\n".join(parts)


# --- writing -------------------------------------------------------------------------------


def write_results(out_dir: str | os.PathLike, methods: Mapping[str, Mapping[str, float]], *,
                  extra_md: str = "") -> tuple[str, str]:
    """Write ``results.json`` and ``results.md`` into ``out_dir`` (created), each atomically.

    Args:
      out_dir: folder to write into.
      methods: method name -> category table, degrees.
      extra_md: Markdown appended after the table (notes, settings).

    Returns:
      (json path, markdown path).
    """
    out_dir = os.fspath(out_dir)
    os.makedirs(out_dir, exist_ok=True)
    jpath = os.path.join(out_dir, "results.json")
    mpath = os.path.join(out_dir, "results.md")
    atomic_write(jpath, (json.dumps(results_json(methods), indent=2) + "\n").encode())
    md = "# Angle RMSE (degrees), PCPNet protocol\n\n" + markdown_table(methods)
    if extra_md:
        md += "\n" + extra_md.rstrip("\n") + "\n"
    atomic_write(mpath, md.encode())
    return jpath, mpath


def write_reports(out: Path, res: EvaluationResults, pictures: Mapping[str, list],
                  *, data_dir: Path, test_list: str, query_mode: str) -> None:
    """Writes results.json/.md, details.json and index.md (the tables with `pictures`:
    method name -> [(caption, path relative to `out`)])."""
    extra = _extra_markdown(res, data_dir=data_dir, test_list=test_list, query_mode=query_mode)
    write_results(out, res.table, extra_md=extra)
    atomic_write(out / "details.json", (json.dumps(res.details(), indent=1) + "\n").encode(),
                 make_parents=True)
    page = ["# Evaluation", "", "## Angle RMSE (degrees)", "", markdown_table(res.table),
            extra, ""]
    for name, pics in pictures.items():
        if pics:
            page.append(f"## Pictures: {name}\n")
            for caption, rel in pics:
                page.append(f"**{caption}**\n\n![{caption}]({rel})\n")
    atomic_write(out / "index.md", ("\n".join(page) + "\n").encode(), make_parents=True)
