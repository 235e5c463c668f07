"""Evaluation: predict normals on a PCPNet-layout test set, score, tabulate, plot.

A *method* is anything that maps a test cloud and its evaluated points to normals: a trained
model (:func:`model_method`), a classical baseline at a fixed neighbourhood size
(:func:`baseline_method`), or normals another tool computed, read from a folder of
``<cloud>.normals`` files (:func:`normals_folder_method`), so that any method's predictions
are scored on one table. :func:`evaluate_methods` runs every method on every cloud of a
test list, at the cloud's ``.pidx`` points (or all points), and writes into ``out_dir``:

    per_cloud/<method>/<cloud>.*        predictions and records (:mod:`.records`)
    results.json / results.md           the angle-RMSE table, one entry per method
    details.json                        plane accuracy, scale selection, the baseline sweep
    plots/<method>/*.png, index.md      pictures and the page showing them with the table

The table follows the PCPNet protocol (see :mod:`jaxnormals.metrics`): RMSE of the angle
errors per cloud, mean over a category's clouds, and the Average over the categories whose
list file (``testset_no_noise.txt`` ...) is present. A cloud whose record exists with the
same settings is not recomputed (``resume``), so a long run can be interrupted and resumed,
and the tables rebuilt without predicting again.

Baselines are swept over neighbourhood sizes (``baselines.DEFAULT_K_SWEEP``) on the same
points; each is reported at the k that minimises its Average (:func:`best_k_baseline`).

The modules, by job:

    methods    Method, MethodOutput, EvalCloud (shared cKDTree, kNN cache), the model,
               baseline and stored-normals methods
    records    the per-cloud files: predict, score, save one (method, cloud); resume
    reports    category tables from records; results.json/.md, details.json, index.md
    pictures   which clouds and patches to draw (the drawing is jaxnormals.plots)
    pipeline   evaluate_methods: the loop over clouds, then reports and pictures
"""

from jaxnormals.evaluation.methods import (
    BASELINE_KINDS,
    EvalCloud,
    Method,
    MethodOutput,
    baseline_method,
    check_normals_folder,
    model_method,
    normals_folder_method,
    slugify,
)
from jaxnormals.evaluation.pipeline import FALLBACK_K, evaluate_methods
from jaxnormals.evaluation.reports import (
    EvaluationResults,
    best_k_baseline,
    format_table,
    markdown_table,
    read_categories,
    results_json,
    tabulate,
    write_results,
)

__all__ = [
    "BASELINE_KINDS",
    "EvalCloud",
    "EvaluationResults",
    "FALLBACK_K",
    "Method",
    "MethodOutput",
    "baseline_method",
    "best_k_baseline",
    "check_normals_folder",
    "evaluate_methods",
    "format_table",
    "markdown_table",
    "model_method",
    "normals_folder_method",
    "read_categories",
    "results_json",
    "slugify",
    "tabulate",
    "write_results",
]
