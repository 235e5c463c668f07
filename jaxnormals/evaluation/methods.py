"""Evaluation methods: a trained model, a classical baseline, or normals computed elsewhere
(a folder of ``.normals`` files), and the cloud they run on.

A *method* maps a test cloud (an :class:`EvalCloud`: the cloud, its evaluated points and a
shared cKDTree with a kNN cache) to a :class:`MethodOutput` at those points.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import os
import re
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from jaxnormals import baselines
from jaxnormals.errors import ConfigError, InputError
from jaxnormals.io import PCPNetShape
from jaxnormals.io.table import parse_table

__all__ = [
    "BASELINE_KINDS",
    "EvalCloud",
    "Method",
    "MethodOutput",
    "baseline_method",
    "check_normals_folder",
    "model_method",
    "normals_folder_method",
    "slugify",
]

#: Baseline names accepted by :func:`baseline_method` -> their display names.
BASELINE_KINDS: dict[str, str] = {"pca": "PCA", "jet": "Jet"}
#: Above this many evaluated points per cloud, plane labels are not requested from a model
#: (their (M, S, K) arrays would not fit comfortably in memory).
MAX_PLANE_POINTS = 20_000
#: Largest kNN index array (M * k entries) an EvalCloud keeps for the baseline sweep.
MAX_KNN_CACHE = 4_000_000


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
      cloud: the PCPNetShape (points (N, 3) float32, normals (N, 3) | None).
      query_indices: (M,) int64 indices of the evaluated points.
    """

    def __init__(self, cloud: PCPNetShape, query_indices: np.ndarray):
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


#: plane_patches(cloud, count P, seed) -> (patches (P, K, 3), predicted (P, K) bool,
#: labels (P, K) bool, radius): a few patches for the plane-classification picture.
PlanePatches = Callable[[EvalCloud, int, int], tuple[np.ndarray, np.ndarray, np.ndarray,
                                                     float]]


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


def normals_folder_method(folder: str | os.PathLike, *, name: str) -> Method:
    """Normals computed elsewhere, read from a folder of PCPNet prediction files.

    ``<folder>/<cloud>.normals`` holds one "nx ny nz" line per point of the cloud (N rows,
    as PCPNet's data and most tools write them) or one per ``.pidx`` point, in ``.pidx``
    order (as PCPNet's own evaluation writes them); the row count decides which. A file with
    N rows is read as one per point even when N equals the ``.pidx`` count. Signs are
    ignored (the error is unoriented) and rows need not be unit length.

    Args:
      folder: the folder of ``.normals`` files.
      name: display name (the table column), e.g. ``"DISE (k=64)"``.

    Returns:
      Method whose fingerprint names the folder and the size and modification time of every
      ``.normals`` file in it, so resumed records follow a change of the files.

    Raises:
      ConfigError: `folder` is not a folder, or `name` is empty.
      InputError (from ``predict``): a cloud's file is missing, malformed, has a row count
        other than N or the ``.pidx`` count, or a non-finite or zero row (naming the line).
    """
    folder = Path(folder)
    if not name.strip():
        raise ConfigError("a normals folder needs a non-empty name")
    if not folder.is_dir():
        raise ConfigError(f"normals folder {folder} does not exist (or is not a folder)")

    def predict(ec: EvalCloud) -> MethodOutput:
        return MethodOutput(normals=read_stored_normals(folder, ec, method=name))

    h = hashlib.sha1()
    for f in sorted(folder.glob("*.normals")):
        st = f.stat()
        h.update(f"{f.name}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    fp = {"normals_folder": os.path.abspath(folder), "files": h.hexdigest()}
    return Method(name=name, predict=predict, fingerprint=fp)


def check_normals_folder(folder: str | os.PathLike, names: Iterable[str], *,
                         method: str) -> None:
    """Raises InputError naming the first of `names` with no ``<folder>/<name>.normals``.

    The cheap check before any work; row counts are checked per cloud when it is read.
    """
    folder = Path(folder)
    names = list(names)
    missing = [n for n in names if not (folder / f"{n}.normals").is_file()]
    if missing:
        more = f" ({len(missing)} of {len(names)} listed shapes have none)" \
            if len(missing) > 1 else ""
        raise InputError(f"file not found: {method!r} has no normals for the listed shape "
                         f"{missing[0]!r}{more}", path=folder / f"{missing[0]}.normals")


def read_stored_normals(folder: Path, ec: EvalCloud, *, method: str) -> np.ndarray:
    """(M, 3) float64 normals of `ec`'s evaluated points from ``<folder>/<cloud>.normals``.

    Args:
      folder: the folder of ``.normals`` files.
      ec: the cloud (N points, optional ``.pidx`` of P points) and its M evaluated points.
      method: the method's name, for messages.

    Raises:
      InputError: see :func:`normals_folder_method`.
    """
    cloud = ec.cloud
    path = folder / f"{cloud.name}.normals"
    if not path.is_file():
        raise InputError(f"file not found: {method!r} has no normals for shape "
                         f"{cloud.name!r}", path=path)
    table = parse_table(path, (3,), what="normal components")
    bad = ~np.isfinite(table.values).all(axis=1)
    if bad.any():
        raise InputError("NaN or infinite normal", path=path,
                         line=int(table.lines[np.argmax(bad)]))
    bad = np.linalg.norm(table.values, axis=1) <= 1e-12
    if bad.any():
        raise InputError("zero-length normal", path=path, line=int(table.lines[np.argmax(bad)]))
    rows = table.values.shape[0]
    n = cloud.points.shape[0]
    pidx = cloud.pidx
    if rows == n:
        return table.values[ec.query_indices]
    if pidx is not None and rows == pidx.size:
        if not np.array_equal(ec.query_indices, pidx):
            raise InputError(f"{rows} rows, one per .pidx point of {cloud.name!r}, but all "
                             f"its {n} points are evaluated: give one row per point (or "
                             "evaluate the .pidx points only)", path=path)
        return table.values
    want = f"{n} (one per point of {cloud.name}.xyz)"
    if pidx is not None:
        want += f" or {pidx.size} (one per point of {cloud.name}.pidx)"
    raise InputError(f"expected {want} rows, found {rows}", path=path)


def model_method(model: Any, *, name: str | None = None, source: str | os.PathLike | None = None,
                 batch_size: int = 64, seed: int = 0) -> Method:
    """A trained (or random) :class:`jaxnormals.inference.Model` as a method.

    Predictions come from ``jaxnormals.inference.run_network`` (the network at every
    evaluated point), with the denoised view averaged in where ``inference.denoise_neighbours``
    is on (`inference.denoising`, as the network stage runs it); a model whose
    ``inference.filter_neighbours`` is on then gets the
    neighbour filter (`inference.filtering.filter_completed`) as ``inference.cloud_normals``
    runs it with the exact preset: where a point's nearest points are all evaluated too
    (``--all-points``), and at a sparse ``.pidx`` query's points whose weight is above
    ``inference.filter_complete_weight`` (their missing neighbours predicted the same way),
    else not. The cloud's ground-truth normals
    are passed along (when it has them and M <= ``MAX_PLANE_POINTS``) so that the LPFC
    labels and point logits come back for the plane-classification accuracy.

    Args:
      model: a ``jaxnormals.inference.Model``.
      name: display name; default ``model.name``.
      source: the checkpoint path it was loaded from (part of the resume fingerprint).
      batch_size: patches per forward pass.
      seed: seed of the random patch subsets.

    Returns:
      Method with the model's scales (multi-scale) and plane classifier flag.
    """
    from jaxnormals import inference  # deferred: importing JAX is not needed for baselines
    from jaxnormals.config import thetas_of
    from jaxnormals.inference import denoising, filtering

    mc, settings = model.config.model, model.config.inference
    name = name or str(model.name or "model")

    def predict(ec: EvalCloud) -> MethodOutput:
        gt = ec.cloud.normals
        if gt is not None and ec.query_indices.size > MAX_PLANE_POINTS:
            gt = None
        points, query = ec.cloud.points, ec.query_indices
        sampler = model.sampler(points, gt, name=ec.cloud.name)
        pred = inference.run_network(model, points, query, normals=gt, batch_size=batch_size,
                                     seed=seed, name=ec.cloud.name, sampler=sampler)
        viewed = denoising.runs_on(settings.denoise_neighbours, sampler.neighbourhood,
                                   len(points))
        view = None

        def network(at: np.ndarray, pred) -> tuple[np.ndarray, np.ndarray]:
            """The network's `pred` at cloud indices `at`, with the denoised view averaged
            in: (normals, filter weights)."""
            nonlocal view
            normals, weight = pred.normals, filtering.filter_weight(pred.scale_weights)
            if viewed:
                normals, view = denoising.with_view(model, sampler, at, normals, weight,
                                                    settings, view=view,
                                                    batch_size=batch_size, seed=seed,
                                                    name=ec.cloud.name)
            return normals, weight

        def neighbours(extra: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            return network(extra, inference.run_network(
                model, points, extra, batch_size=batch_size, seed=seed, name=ec.cloud.name,
                sampler=sampler))

        normals, weight = network(query, pred)
        if filtering.runs_on(settings.filter_neighbours, sampler.neighbourhood, len(points)):
            normals, _, _ = filtering.filter_completed(
                sampler.tree, sampler.points, query, normals, weight,
                settings.filter_neighbours, settings.filter_angle,
                settings.filter_complete_weight, neighbours)
        return MethodOutput(normals=normals, selected_scale=pred.selected_scale,
                            point_logits=pred.point_logits, plane_labels=pred.plane_labels)

    def plane_patches(ec: EvalCloud, count: int, pseed: int):
        s = 0  # the smallest radius, where the main plane matters most
        centres = plane_centres(ec, radius=mc.scales[s], theta=thetas_of(model.config)[s],
                                count=count, seed=pseed)
        pred = inference.run_network(model, ec.cloud.points, centres,
                                     normals=ec.cloud.normals, batch_size=batch_size,
                                     seed=pseed, keep_patches=True, name=ec.cloud.name)
        return (pred.patches[:, s], pred.point_logits[:, s] > 0, pred.plane_labels[:, s] > 0.5,
                float(mc.scales[s]))

    fp = {"model": name, "path": "" if source is None else os.path.abspath(source),
          "variables_sha1": _digest(model.variables),
          "scales": list(mc.scales), "num_points": int(mc.num_points),
          "batch_size": int(batch_size), "seed": int(seed)}
    if settings.filter_neighbours > 0 and mc.neighbourhood == "knn":
        # "complete": filtered where the neighbours are all evaluated (results cached by the
        # earlier stage, which predicted the neighbours of a sparse query, do not match).
        fp["filter"] = [int(settings.filter_neighbours), float(settings.filter_angle),
                        "complete"]
        if settings.filter_complete_weight > 0:  # absent for 0: earlier results stay valid
            fp["filter"].append(float(settings.filter_complete_weight))
    if settings.denoise_neighbours > 0 and mc.neighbourhood == "knn":
        fp["denoise"] = [int(settings.denoise_neighbours), float(settings.denoise_min_weight)]
        if settings.denoise_stride != 1:  # absent for 1, so that earlier results stay valid
            fp["denoise"].append(int(settings.denoise_stride))
    if settings.frame_flips != 1:  # absent for 1, so that earlier results stay valid
        fp["frame_flips"] = int(settings.frame_flips)
        if settings.frame_scales:
            fp["frame_scales"] = sorted(int(s) for s in set(settings.frame_scales))
        if settings.frame_min_weight:
            fp["frame_min_weight"] = float(settings.frame_min_weight)
        if settings.frame_neighbours:
            fp["frame_neighbours"] = sorted(int(c) for c in settings.frame_neighbours)
    return Method(name=name, predict=predict, fingerprint=fp,
                  scales=tuple(float(s) for s in mc.scales) if len(mc.scales) > 1 else None,
                  plane_classifier=mc.plane_classifier,
                  plane_patches=plane_patches if mc.plane_classifier else None)


def plane_centres(ec: EvalCloud, *, radius: float, theta: float, count: int,
                  seed: int) -> np.ndarray:
    """`count` evaluated points whose patches mix on- and off-plane points the most.

    Scores 64 random evaluated points by how far the on-plane share of their LPFC labels
    (all the points of the ball of `radius`, threshold `theta`) is from one half.

    Args:
      ec: a cloud with ground-truth normals.
      radius: patch radius, a fraction of the bounding-box diagonal.
      theta: the LPFC threshold at that radius.
      count: how many centres.
      seed: seed of the 64 candidates.
    Returns:
      (count,) int64 sorted point indices.
    """
    from jaxnormals.sampling import plane_labels

    rng = np.random.default_rng(seed)
    q = ec.query_indices
    cand = q[rng.choice(q.size, size=min(q.size, 64), replace=False)]
    pts, nrm = ec.cloud.points, ec.cloud.normals
    diag = float(np.linalg.norm(pts.max(0) - pts.min(0)))
    balls = ec.tree.query_ball_point(pts[cand], radius * diag)
    mix = np.array([abs(float(plane_labels(nrm[c], nrm[b], theta).mean()) - 0.5)
                    if len(b) > 2 else 1.0 for c, b in zip(cand, balls, strict=True)])
    return np.sort(cand[np.argsort(mix, kind="stable")[:count]])


def _digest(tree: Any) -> str:
    """SHA-1 of every array leaf of a pytree (so resumed results match the exact weights)."""
    import hashlib

    import jax

    h = hashlib.sha1()
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        h.update(jax.tree_util.keystr(path).encode())
        h.update(np.ascontiguousarray(np.asarray(leaf)).tobytes())
    return h.hexdigest()
