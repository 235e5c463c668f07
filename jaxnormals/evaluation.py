"""The evaluation pipeline: predict normals on a PCPNet-layout test set, score, tabulate, plot.

A *method* is anything that maps a test cloud and its evaluated points to normals: a trained
model (:func:`model_method`) or a classical baseline at a fixed neighbourhood size
(:func:`baseline_method`). :func:`evaluate_methods` runs every method on every cloud of a
test list, at the cloud's ``.pidx`` points (or all points), and writes into ``out_dir``:

    per_cloud/<method>/<cloud>.normals  predicted unoriented normals, one row per evaluated
                                        point, in .pidx order (PCPNet's prediction format)
    per_cloud/<method>/<cloud>.npz      evaluated indices, per-point errors, selected scales
    per_cloud/<method>/<cloud>.json     RMSE, plane accuracy, scale counts, settings; written
                                        last, so its presence marks the cloud as done
    results.json / results.md           the angle-RMSE table, one entry per method
    details.json                        plane accuracy, scale selection, the baseline sweep
    plots/<method>/*.png, index.md      pictures and the page showing them with the table

The table follows the PCPNet protocol (see :mod:`jaxnormals.metrics`): RMSE of the angle
errors per cloud, mean over a category's clouds, and the Average over the categories whose
list file (``testset_no_noise.txt`` ...) is present. A cloud whose ``.json`` exists with the
same settings is not recomputed (``resume``), so a long run can be interrupted and resumed,
and the tables rebuilt without predicting again.

Baselines are swept over neighbourhood sizes (``DEFAULT_K_SWEEP``) on the same points; each
is reported at the k that minimises its Average (:func:`best_k_baseline`).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import re
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree
from tqdm import tqdm

from jaxnormals import baselines, metrics
from jaxnormals.datasets import pcpnet
from jaxnormals.errors import ConfigError, InputError
from jaxnormals.io import PointCloud, atomic_write, read_pcpnet_cloud, read_shape_list

__all__ = [
    "BASELINE_KINDS",
    "EvalCloud",
    "EvaluationResults",
    "FALLBACK_K",
    "Method",
    "MethodOutput",
    "baseline_method",
    "best_k_baseline",
    "evaluate_methods",
    "model_method",
    "read_categories",
    "slugify",
    "tabulate",
]

#: Baseline names accepted by :func:`baseline_method` -> their display names.
BASELINE_KINDS: dict[str, str] = {"pca": "PCA", "jet": "Jet"}
#: Neighbourhood size reported for a baseline when no cloud has ground truth to choose by.
FALLBACK_K = 64
#: Above this many evaluated points per cloud, plane labels are not requested from a model
#: (their (M, S, K) arrays would not fit comfortably in memory).
MAX_PLANE_POINTS = 20_000
#: Largest kNN index array (M * k entries) an EvalCloud keeps for the baseline sweep.
MAX_KNN_CACHE = 4_000_000
#: Patches drawn per plane-classification picture.
PLANE_PLOT_PATCHES = 3
#: Categories whose first cloud gets a plane-classification picture (plots="some"); when
#: none of them is present, the first category's.
PLANE_PLOT_CATEGORIES = ("No noise", "High")
_FORMAT = 1  # version of the per-cloud files; bump when their meaning changes


# ---------------------------------------------------------------------------
# Methods.
# ---------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class MethodOutput:
    """What a method predicts on one cloud's M evaluated points.

    Attributes:
      normals: (M, 3) float unoriented normals (normalised when written).
      selected_scale: (M,) int index of the scale the gate picked, or None (single-scale
        models and baselines).
      point_logits: (M, S, K) float main-plane logits of each patch point, or None.
      plane_labels: (M, S, K) {0, 1} LPFC labels of the same patch points, or None.
    """

    normals: np.ndarray
    selected_scale: np.ndarray | None = None
    point_logits: np.ndarray | None = None
    plane_labels: np.ndarray | None = None


class EvalCloud:
    """One test cloud with its evaluated point indices and a lazily built, shared cKDTree.

    Args:
      cloud: the PointCloud (points (N, 3) float32, normals (N, 3) | None).
      query_indices: (M,) int64 indices of the evaluated points.
    """

    def __init__(self, cloud: PointCloud, query_indices: np.ndarray):
        self.cloud = cloud
        self.query_indices = np.asarray(query_indices, dtype=np.int64)

    @functools.cached_property
    def tree(self) -> cKDTree:
        """``cKDTree`` of all the cloud's points, built on first use and then shared."""
        return cKDTree(np.asarray(self.cloud.points, dtype=np.float64))

    def knn(self, k: int, *, workers: int = -1) -> np.ndarray | None:
        """(M, >= k) int kNN indices of the evaluated points, nearest first, or None.

        The largest query made so far is kept and its first columns reused, so a sweep
        that asks for its largest k first queries the tree once. None (the caller queries
        itself) when M * k exceeds ``MAX_KNN_CACHE`` indices.
        """
        cached = self.__dict__.get("_knn")
        if cached is not None and cached.shape[1] >= k:
            return cached
        m = self.query_indices.size
        if m * k > MAX_KNN_CACHE or k > self.cloud.points.shape[0]:
            return None
        _, idx = self.tree.query(self.cloud.points[self.query_indices], k=k, workers=workers)
        self.__dict__["_knn"] = idx.reshape(m, k)
        return self.__dict__["_knn"]


#: plane_patches(cloud, center_indices (P,), seed) -> (patches (P, K, 3), predicted (P, K),
#: labels (P, K), radius): a few patches for the plane-classification picture.
PlanePatches = Callable[[EvalCloud, np.ndarray, int], tuple[np.ndarray, np.ndarray,
                                                             np.ndarray, float]]


@dataclasses.dataclass(frozen=True)
class Method:
    """A named normal estimator.

    Attributes:
      name: display name (table column), e.g. ``"PCA (k=64)"`` or a run folder's name.
      predict: ``predict(EvalCloud) -> MethodOutput``.
      fingerprint: JSON-able description of what produces the predictions (model path,
        k, ...); a saved per-cloud result is reused only if it matches.
      scales: the S patch radii of a multi-scale model (for the scale histograms), or None.
      plane_classifier: whether the method's plane logits are meaningful.
      plane_patches: optional, for the plane-classification picture (see ``PlanePatches``).
    """

    name: str
    predict: Callable[[EvalCloud], MethodOutput]
    fingerprint: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    scales: tuple[float, ...] | None = None
    plane_classifier: bool = False
    plane_patches: PlanePatches | None = None

    @property
    def slug(self) -> str:
        """File-system-safe folder name of the method."""
        return slugify(self.name)


def slugify(name: str) -> str:
    """``"PCA (k=64)"`` -> ``"pca_k64"``: lower case, runs of other characters -> ``_``."""
    s = re.sub(r"[^a-z0-9.+-]+", "_", name.lower().replace("=", "")).strip("_.")
    return s or "method"


def baseline_method(kind: str, *, k: int, order: int = 2, workers: int = -1) -> Method:
    """A classical baseline at a fixed neighbourhood size.

    Args:
      kind: ``"pca"`` (Hoppe et al.) or ``"jet"`` (Cazals & Pouget, polynomial of `order`).
      k: neighbourhood size in points (query point included); clamped to the cloud's N.
      order: jet order (2 = the benchmark's).
      workers: threads of the kNN queries (-1 = all cores).

    Returns:
      Method named e.g. ``"PCA (k=64)"``.

    Raises:
      ConfigError: unknown kind.
    """
    kind = kind.strip().lower()
    if kind not in BASELINE_KINDS:
        raise ConfigError(f"unknown baseline {kind!r}; choose from {', '.join(BASELINE_KINDS)}")
    k = int(k)

    def predict(ec: EvalCloud) -> MethodOutput:
        kk = min(k, ec.cloud.points.shape[0])
        common = dict(k=kk, tree=ec.tree, neighbours=ec.knn(kk, workers=workers),
                      workers=workers, source=ec.cloud.name)
        if kind == "pca":
            n = baselines.pca_normals(ec.cloud.points, ec.query_indices, **common)
        else:
            n = baselines.jet_normals(ec.cloud.points, ec.query_indices, order=order, **common)
        return MethodOutput(normals=n)

    fp = {"baseline": kind, "k": k} | ({"order": order} if kind == "jet" else {})
    return Method(name=f"{BASELINE_KINDS[kind]} (k={k})", predict=predict, fingerprint=fp)


def model_method(model: Any, *, name: str | None = None, source: str | os.PathLike | None = None,
                 batch_size: int = 64, seed: int = 0) -> Method:
    """A trained (or random) :class:`jaxnormals.inference.Model` as a method.

    Predictions come from ``jaxnormals.inference.predict_cloud``; the cloud's ground-truth
    normals are passed along (when it has them and M <= ``MAX_PLANE_POINTS``) so that the
    LPFC labels and point logits come back for the plane-classification accuracy.

    Args:
      model: a ``jaxnormals.inference.Model`` (``.config``, ``.variables``, ``.name``).
      name: display name; default ``model.name``.
      source: the checkpoint path it was loaded from (part of the resume fingerprint).
      batch_size: patches per forward pass.
      seed: seed of the random patch subsets.

    Returns:
      Method with the model's scales (multi-scale) and plane classifier flag.
    """
    from jaxnormals import inference  # deferred: importing JAX is not needed for baselines

    mc = model.config.model
    name = name or str(getattr(model, "name", None) or "model")

    def predict(ec: EvalCloud) -> MethodOutput:
        gt = ec.cloud.normals
        if gt is not None and ec.query_indices.size > MAX_PLANE_POINTS:
            gt = None
        pred = inference.predict_cloud(model, ec.cloud.points, ec.query_indices,
                                       batch_size=batch_size, seed=seed, normals=gt)
        sel = getattr(pred, "selected_scale", None)
        return MethodOutput(normals=np.asarray(pred.normals),
                            selected_scale=None if sel is None else np.asarray(sel),
                            point_logits=_maybe(getattr(pred, "point_logits", None)),
                            plane_labels=_maybe(getattr(pred, "plane_labels", None)))

    @functools.cache
    def logits_fn():
        import jax

        from jaxnormals import nets
        from jaxnormals.inference import inference_chunk

        chunk = inference_chunk(mc)
        return jax.jit(lambda v, p: nets.apply(v, p, config=mc, chunk_size=chunk)[1][
            "point_logits"])

    def plane_patches(ec: EvalCloud, centres: np.ndarray, pseed: int):
        from jaxnormals.sampling import PatchSampler

        sampler = PatchSampler.for_model(model.config, ec.cloud.points, ec.cloud.normals,
                                         name=ec.cloud.name)
        batch = sampler.sample(centres, np.random.default_rng(pseed))
        logits = np.asarray(logits_fn()(model.variables, batch.patches))
        s = 0  # the smallest radius, where the main plane matters most
        return (batch.patches[:, s], logits[:, s] > 0, batch.plane_labels[:, s] > 0.5,
                float(mc.scales[s]))

    fp = {"model": name, "path": "" if source is None else os.path.abspath(source),
          "variables_sha1": _digest(model.variables),
          "scales": list(mc.scales), "num_points": int(mc.num_points),
          "batch_size": int(batch_size), "seed": int(seed)}
    has_classifier = bool(getattr(mc, "plane_classifier", True))
    return Method(name=name, predict=predict, fingerprint=fp,
                  scales=tuple(float(s) for s in mc.scales) if len(mc.scales) > 1 else None,
                  plane_classifier=has_classifier,
                  plane_patches=plane_patches if has_classifier else None)


def _digest(tree: Any) -> str:
    """SHA-1 of every array leaf of a pytree (so resumed results match the exact weights)."""
    import hashlib

    import jax

    h = hashlib.sha1()
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        h.update(jax.tree_util.keystr(path).encode())
        h.update(np.ascontiguousarray(np.asarray(leaf)).tobytes())
    return h.hexdigest()


def _maybe(a) -> np.ndarray | None:
    return None if a is None else np.asarray(a)


# ---------------------------------------------------------------------------
# Categories and tables.
# ---------------------------------------------------------------------------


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


def _scale_shares(per_cloud: Mapping[str, Mapping[str, Any]],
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


# ---------------------------------------------------------------------------
# Per-cloud files.
# ---------------------------------------------------------------------------


def _normals_text(normals: np.ndarray) -> bytes:
    rows = np.asarray(normals, dtype=np.float64)
    line = "%.6f %.6f %.6f\n"
    return ((line * rows.shape[0]) % tuple(rows.ravel().tolist())).encode("ascii")


def _npz_bytes(**arrays: np.ndarray) -> bytes:
    import io

    buf = io.BytesIO()
    np.savez_compressed(buf, **{k: v for k, v in arrays.items() if v is not None})
    return buf.getvalue()


def _unit(normals: np.ndarray, method: str, cloud: str, m: int) -> np.ndarray:
    n = np.asarray(normals, dtype=np.float64)
    if n.shape != (m, 3):
        raise InputError(f"method {method!r} returned normals of shape {n.shape} for "
                         f"{m} evaluated points", path=cloud)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    bad = ~np.isfinite(n).all(axis=1) | (length[:, 0] == 0)
    if bad.any():
        raise InputError(f"method {method!r} returned {int(bad.sum())} non-finite or zero "
                         f"normals (first at evaluated point {int(np.argmax(bad))})", path=cloud)
    return (n / length).astype(np.float32)


def _record_path(out_dir: Path, method: Method, cloud: str, ext: str) -> Path:
    return out_dir / "per_cloud" / method.slug / (cloud + ext)


def _load_record(out_dir: Path, method: Method, cloud: str,
                 settings: Mapping[str, Any]) -> dict[str, Any] | None:
    """The saved record of (method, cloud) when complete and made with the same settings."""
    jpath = _record_path(out_dir, method, cloud, ".json")
    try:
        rec = json.loads(jpath.read_text())
    except (OSError, ValueError):
        return None
    if rec.get("settings") != json.loads(json.dumps(settings)):
        return None
    if not (_record_path(out_dir, method, cloud, ".normals").is_file()
            and _record_path(out_dir, method, cloud, ".npz").is_file()):
        return None
    return rec


def _run_one(out_dir: Path, method: Method, ec: EvalCloud,
             settings: Mapping[str, Any]) -> dict[str, Any]:
    """Predicts, scores and saves one (method, cloud); returns its record."""
    name = ec.cloud.name
    m = ec.query_indices.size
    start = time.perf_counter()
    out = method.predict(ec)
    seconds = time.perf_counter() - start
    normals = _unit(out.normals, method.name, name, m)
    errors = rmse = None
    if ec.cloud.normals is not None:
        errors = metrics.angle_errors_deg(normals, ec.cloud.normals[ec.query_indices])
        rmse = float(np.sqrt(np.mean(errors * errors)))
    sel = counts = None
    if method.scales is not None and out.selected_scale is not None:
        sel = np.asarray(out.selected_scale, dtype=np.int64).reshape(m)
        counts = [int(c) for c in np.bincount(sel, minlength=len(method.scales))]
    acc = acc_scales = None
    if (method.plane_classifier and out.point_logits is not None
            and out.plane_labels is not None):
        lg = np.asarray(out.point_logits)
        lb = np.asarray(out.plane_labels)
        if lg.ndim == 2:  # (M, K) single-scale form
            lg, lb = lg[:, None], lb[:, None]
        acc = metrics.plane_accuracy(lg.reshape(-1, lg.shape[-1]), lb.reshape(-1, lb.shape[-1]))
        acc_scales = [metrics.plane_accuracy(lg[:, s], lb[:, s]) for s in range(lg.shape[1])]
    rec = {"format": _FORMAT, "cloud": name, "method": method.name, "rmse": rmse,
           "num_points": int(m), "plane_accuracy": acc, "plane_accuracy_per_scale": acc_scales,
           "scale_counts": counts, "seconds": round(seconds, 3), "settings": settings}
    atomic_write(_record_path(out_dir, method, name, ".normals"), _normals_text(normals),
                 make_parents=True)
    atomic_write(_record_path(out_dir, method, name, ".npz"), _npz_bytes(
        query_indices=ec.query_indices,
        errors_deg=None if errors is None else errors.astype(np.float32),
        selected_scale=None if sel is None else sel.astype(np.int16)), make_parents=True)
    atomic_write(_record_path(out_dir, method, name, ".json"),
                 (json.dumps(rec, indent=1) + "\n").encode(), make_parents=True)
    return rec


# ---------------------------------------------------------------------------
# The pipeline.
# ---------------------------------------------------------------------------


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
        return {"methods": metrics.results_json(self.table)["methods"],
                "plane_accuracy": self.plane_accuracy, "scale_selection": self.scale_selection,
                "baseline_sweep": {b: {str(k): t for k, t in s.items()}
                                   for b, s in self.baseline_sweep.items()},
                "best_k": self.best_k, "categories": self.categories,
                "no_ground_truth": self.no_ground_truth, "notes": self.notes}


def _query_for(cloud: PointCloud, all_points: bool) -> np.ndarray:
    if all_points or cloud.pidx is None:
        return np.arange(cloud.points.shape[0], dtype=np.int64)
    return np.asarray(cloud.pidx, dtype=np.int64)


def _read_cloud(data_dir: Path, list_path: Path, name: str) -> PointCloud:
    try:
        return read_pcpnet_cloud(data_dir, name)
    except InputError as exc:
        raise InputError(f"{exc.problem} (shape {name!r} listed in {list_path})",
                         path=exc.path, line=exc.line) from None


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
    settings = {m.name: {"format": _FORMAT, "query": query_mode, **m.fingerprint}
                for m in everything}
    out.mkdir(parents=True, exist_ok=True)

    per_cloud: dict[str, dict[str, dict[str, Any]]] = {m.name: {} for m in everything}
    no_gt: list[str] = []
    bar = tqdm(names, desc="evaluating", unit="cloud", disable=not progress, file=sys.stderr,
               dynamic_ncols=True)
    for name in bar:
        todo = []
        for m in everything:
            rec = _load_record(out, m, name, settings[m.name]) if resume else None
            if rec is None:
                todo.append(m)
            else:
                per_cloud[m.name][name] = rec
        if todo:
            cloud = _read_cloud(data_dir, list_path, name)
            ec = EvalCloud(cloud, _query_for(cloud, all_points))
            for m in todo:
                bar.set_postfix_str(f"{m.name}: {name}", refresh=True)
                per_cloud[m.name][name] = _run_one(out, m, ec, settings[m.name])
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
            shares = _scale_shares(per_cloud[m.name], categories)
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
        pictures = _make_plots(out, data_dir, user + reported, per_cloud, categories,
                               all_clouds=plot_mode == "all", progress=progress)
    _write_outputs(out, res, pictures, data_dir=data_dir, test_list=test_list,
                   query_mode=query_mode)
    return res


# ---------------------------------------------------------------------------
# Outputs: tables, pictures, index page.
# ---------------------------------------------------------------------------


def _percent_tables(tables: Mapping[str, Mapping[str, float]]) -> dict[str, dict[str, float]]:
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
                     + metrics.markdown_table(cols)
                     + "\nReported at the best k: "
                     + ", ".join(f"{b} k={k}" for b, k in res.best_k.items()) + ".")
    if res.plane_accuracy:
        parts.append("## Main-plane classification accuracy (%, against the LPFC labels)\n\n"
                     + metrics.markdown_table(_percent_tables(res.plane_accuracy)))
    for name, sel in res.scale_selection.items():
        scales = sel["scales"]
        head = "| Category | " + " | ".join(f"r={s:g}" for s in scales) + " |"
        rows = [head, "|---|" + "---:|" * len(scales)]
        rows += [f"| {cat} | " + " | ".join(f"{v:.1f}" for v in shares) + " |"
                 for cat, shares in sel.items() if cat != "scales"]
        parts.append(f"## Scale selection of {name} (% of points per scale)\n\n"
                     + "\n".join(rows) + "\n")
    return "\n\n".join(parts)


def _write_outputs(out: Path, res: EvaluationResults, pictures: Mapping[str, list],
                   *, data_dir: Path, test_list: str, query_mode: str) -> None:
    extra = _extra_markdown(res, data_dir=data_dir, test_list=test_list, query_mode=query_mode)
    metrics.write_results(out, res.table, extra_md=extra)
    atomic_write(out / "details.json", (json.dumps(res.details(), indent=1) + "\n").encode(),
                 make_parents=True)
    page = ["# Evaluation", "", "## Angle RMSE (degrees)", "", metrics.markdown_table(res.table),
            extra, ""]
    for name, pics in pictures.items():
        if pics:
            page.append(f"## Pictures: {name}\n")
            for caption, rel in pics:
                page.append(f"**{caption}**\n\n![{caption}]({rel})\n")
    atomic_write(out / "index.md", ("\n".join(page) + "\n").encode(), make_parents=True)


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


def _plane_centres(ec: EvalCloud, m: Method, count: int, seed: int) -> np.ndarray:
    """`count` evaluated points whose patches mix on- and off-plane points the most.

    Scores 64 random evaluated points by how far the on-plane share of their LPFC labels
    (at the method's first radius, all ball points) is from one half; returns (count,) int64.
    """
    from jaxnormals.sampling import default_theta, plane_labels

    rng = np.random.default_rng(seed)
    q = ec.query_indices
    cand = q[rng.choice(q.size, size=min(q.size, 64), replace=False)]
    radius = float((m.fingerprint.get("scales") or [0.05])[0])
    pts, nrm = ec.cloud.points, ec.cloud.normals
    diag = float(np.linalg.norm(pts.max(0) - pts.min(0)))
    balls = ec.tree.query_ball_point(pts[cand], radius * diag)
    theta = default_theta(radius)
    mix = np.array([abs(float(plane_labels(nrm[c], nrm[b], theta).mean()) - 0.5)
                    if len(b) > 2 else 1.0 for c, b in zip(cand, balls, strict=True)])
    return np.sort(cand[np.argsort(mix, kind="stable")[:count]])


def _make_plots(out: Path, data_dir: Path, methods: Sequence[Method],
                per_cloud: Mapping[str, Mapping[str, Any]],
                categories: Mapping[str, Sequence[str]], *, all_clouds: bool,
                progress: bool) -> dict[str, list[tuple[str, str]]]:
    """Draws the pictures from the saved per-cloud files; returns method -> (caption, path)."""
    from jaxnormals import plots

    jobs = [(m, cat, c) for m in methods
            for cat, c in _plot_clouds(categories, per_cloud[m.name], all_clouds)]
    pictures: dict[str, list[tuple[str, str]]] = {m.name: [] for m in methods}
    clouds: dict[str, PointCloud] = {}
    for m, cat, c in tqdm(jobs, desc="plots", unit="cloud", disable=not progress,
                          file=sys.stderr, dynamic_ncols=True):
        if c not in clouds:
            clouds = {c: read_pcpnet_cloud(data_dir, c)}  # keep one cloud in memory
        cloud = clouds[c]
        with np.load(_record_path(out, m, c, ".npz")) as z:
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
            ec = EvalCloud(cloud, q)
            centres = _plane_centres(ec, m, PLANE_PLOT_PATCHES, seed=0)
            patches, pred, lab, radius = m.plane_patches(ec, centres, 0)
            p = plots.plot_plane_patches(patches, pred, lab, folder / f"{c}_planes.png",
                                         title=f"{m.name} - {c}", radius=radius)
            pictures[m.name].append((f"{label} - main-plane classification",
                                     os.path.relpath(p, out)))
    return pictures
