"""The whole-cloud prediction as explicit stages: `cloud_normals`.

The query points go through the stages in order; each takes the points left, answers some
of them (returns their positions, normals and sources) and reports one line of the summary:

    classical   a cloud smaller than the model's smallest patch: PCA normals everywhere
    flat PCA    the PCA normal of the inference.fast_neighbours nearest points where they are
                flatter than inference.fast_variation (clean flat regions)
    wide PCA    of the rest, the PCA normal of inference.wide_neighbours points where they are
                flatter than inference.wide_variation (noisy dense scans; the fast preset);
                with the shared tier on, tested at its anchors and shared between them
                (`sharing.share_flat`)
    shared      knn models: the network at every share_stride-th point (the anchors), their
                agreeing mean between them, the network where they disagree (`sharing`)
    network     the network (`run_network`) at every point left (with the shipped weights, the
                small scale averaged over its patch's PCA frames where the gate reads it);
                where inference.denoise_neighbours > 0 (knn models), also on the cloud
                projected onto its local PCA planes, averaged in by the gate's weight of the
                larger scales (`denoising`; the shared tier's anchors get it too)
    filter      then, where inference.filter_neighbours > 0 (knn models; the shipped weights,
                not the fast preset), each network normal moved towards its neighbours'
                (`filtering`) where those are all in the query (a whole cloud: everywhere);
                with inference.filter_complete_weight > 0, a sparse query's points above
                that weight have their missing neighbours answered by the stages above
                first, else a sparse query keeps the network's normals

A stage whose threshold is 0 does not run (the exact preset turns every classical stage off).
Where the network runs, a knn model's normal is exactly the full network's: a knn patch
depends on (seed, its centre) alone. The result depends only on the cloud, the seed and the
settings, not on the batch size, the chunk size or the number of processes; with
inference.frame_min_weight > 0 (the shipped weights) only up to float rounding, because the
later frames run on as many patches as pass in each batch (measured: at most 0.0002 degrees
when far strays reorder the batches of 8 validation clouds).
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Callable
from typing import Any

import jax
import numpy as np
from scipy.spatial import cKDTree
from tqdm.auto import tqdm

from jaxnormals import baselines, distributed
from jaxnormals.checks import check_cloud, check_indices
from jaxnormals.config import InferenceConfig, knn_neighbour_counts
from jaxnormals.errors import InputError
from jaxnormals.inference import denoising, filtering, sharing
from jaxnormals.inference.models import Model
from jaxnormals.inference.prediction import BLOCK, FALLBACK_NEIGHBOURS, run_network
from jaxnormals.options import Neighbourhood, PredictOptions, Rule
from jaxnormals.sampling import PatchSampler, leaf_rank

__all__ = ["CLASSICAL", "FLAT_PCA", "MIN_PATCH_POINTS", "NETWORK", "SHARED", "SOURCE_NAMES",
           "WIDE_PCA", "CloudNormals", "StageResult", "cloud_normals", "neighbourhood_summary",
           "run_tiers", "source_shares"]

# Where a normal came from: the codes of `CloudNormals.sources`, indices into SOURCE_NAMES.
SOURCE_NAMES = ("network", "shared", "flat PCA", "wide PCA", "classical")
NETWORK, SHARED, FLAT_PCA, WIDE_PCA, CLASSICAL = range(len(SOURCE_NAMES))
# A patch should hold at least this many distinct points: fewer and the network sees a
# handful of resampled points (`neighbourhood_summary` warns). It is also the smallest
# patch of a ball rule: a smaller cloud gets classical normals.
MIN_PATCH_POINTS = 32
# Query points per piece of a flat-PCA stage (the progress bar advances per piece).
TIER_PIECE = 65_536
# A flat-PCA stage runs on more than TIER_PROBE_FROM query points only when a probe of
# TIER_PROBE of them, evenly spread over the query, finds at least TIER_MIN_SHARE flat: on a
# noisy scan no point passes the test, and the pass over every point was time for nothing.
TIER_PROBE = 4096
TIER_PROBE_FROM = 16 * TIER_PROBE
TIER_MIN_SHARE = 0.01
# Query points per piece of the neighbour filter (its (piece, k, 3) arrays stay small).
FILTER_PIECE = 65_536


@dataclasses.dataclass(frozen=True)
class StageResult:
    """What one stage answered.

    Attributes:
      taken: (T,) int64 positions into the query of the points it answered.
      normals: (T, 3) float32 their unit normals (unoriented).
      sources: (T,) int8 their sources (SOURCE_NAMES codes).
      line: the stage's line of the summary, in plain words.
    """

    taken: np.ndarray
    normals: np.ndarray
    sources: np.ndarray
    line: str

    @classmethod
    def nothing(cls, line: str) -> StageResult:
        return cls(np.zeros(0, np.int64), np.zeros((0, 3), np.float32), np.zeros(0, np.int8),
                   line)


@dataclasses.dataclass(frozen=True)
class CloudNormals:
    """The result of `cloud_normals`.

    Attributes:
      normals: (M, 3) float32 unit normals at the query points (unoriented).
      sources: (M,) int8 where each came from: an index into `source_names`.
      source_names: SOURCE_NAMES.
      summary: a JSON-ready dict: ``rule``, ``radii``, ``points`` and ``warnings`` (see
        `neighbourhood_summary`), ``patches`` (the patches in words), ``stages`` (each
        stage's line), ``shares`` ({source name: fraction of the query}), ``sources_text``
        ("network 29%, shared 43%, flat PCA 28%"), and for existing readers
        ``fast_share``, ``fast_tiers``, ``fast_shares``, ``shared_share``.
    """

    normals: np.ndarray
    sources: np.ndarray
    source_names: tuple[str, ...]
    summary: dict[str, Any]


@dataclasses.dataclass
class _Run:
    """One call's state, shared by the stages."""

    points: np.ndarray
    tree: cKDTree
    rank: np.ndarray
    query: np.ndarray
    bar: tqdm
    name: str | os.PathLike | None = None
    split: bool = False
    overridden: bool = False
    model: Model | None = None
    sampler: PatchSampler | None = None
    settings: InferenceConfig = InferenceConfig()
    options: PredictOptions = PredictOptions()
    # (query.size,) filtering.filter_weight where the network ran, else 0
    # (the neighbour filter's blend; `network` fills it).
    large_weight: np.ndarray | None = None
    # The denoised view (inference.denoising): on, the cloud's View once built, and the number
    # of query points it joined.
    denoised: bool = False
    denoised_view: denoising.View | None = None
    viewed: int = 0

    def view(self, query: np.ndarray, normals: np.ndarray, weight: np.ndarray) -> np.ndarray:
        """`normals` (M, 3) of the network at cloud indices `query` (M,), with the denoised
        view averaged in where `weight` (M,) passes (`denoising.with_view`)."""
        if not self.denoised:
            return normals
        hood = self.options.neighbourhood
        normals, self.denoised_view = denoising.with_view(
            self.model, self.sampler, query, normals, weight, self.settings,
            view=self.denoised_view, batch_size=self.options.batch_size,
            seed=self.options.seed, name=self.name, radius=hood.radius,
            neighbours=hood.neighbours)
        return normals

    def network(self, positions: np.ndarray) -> np.ndarray:
        """The network's normals at ``query[positions]``: `chunk_size` positions per
        `run_network` call, advancing the bar; with `split`, each process computes whole
        BLOCKs of its share (numbered as in one process) and the shares are gathered.
        Returns (positions.size, 3) float32."""
        label = None if self.name is None else os.fspath(self.name)
        chunk = max(BLOCK, math.ceil(self.settings.chunk_size / BLOCK) * BLOCK)
        first, stop = distributed.process_rows(positions.size, align=BLOCK) if self.split \
            else (0, positions.size)
        mine = np.empty((stop - first, 3), dtype=np.float32)
        weight = np.empty(stop - first, dtype=np.float32)
        for start in range(first, stop, chunk):
            part = np.arange(start, min(start + chunk, stop))
            pred = run_network(
                self.model, self.points, self.query[positions[part]],
                batch_size=self.options.batch_size, seed=self.options.seed,
                progress=False if self.split else self.bar, name=label,
                block_start=start // BLOCK, sampler=self.sampler,
                settings=self.settings)
            large = filtering.filter_weight(pred.scale_weights)
            mine[part - first] = self.view(self.query[positions[part]], pred.normals, large)
            weight[part - first] = large
        if self.split:
            mine, weight = distributed.gather_rows(mine), distributed.gather_rows(weight)
            self.bar.update(positions.size)
        if self.denoised:  # counted on the gathered weights: every process says the same
            self.viewed += denoising.view_rows(weight, self.settings.denoise_min_weight).size
        if self.large_weight is not None:
            self.large_weight[positions] = weight
        return mine


def _percent(share: float) -> str:
    return "0%" if share == 0 else "<1%" if share < 0.005 else f"{share:.0%}"


def _ordinal(n: int) -> str:
    """2 -> "2nd", 4 -> "4th", 11 -> "11th", 23 -> "23rd"."""
    suffix = "th" if n % 100 in (11, 12, 13) else {1: "st", 2: "nd", 3: "rd"}.get(n % 10, "th")
    return f"{n}{suffix}"


def _not_overridden(run: _Run, what: str) -> str:
    return f" ({what}: the neighbourhood override does not apply)" if run.overridden else ""


def flat_pca_stage(run: _Run, left: np.ndarray, *, k: int, threshold: float,
                   source: int, shared: bool = False) -> StageResult:
    """PCA normals at the points of `left` whose `k`-point neighbourhood has a surface
    variation below `threshold` (`baselines.pca_with_variation`).

    On more than TIER_PROBE_FROM points it first tests TIER_PROBE of them, evenly spread,
    and answers none when fewer than TIER_MIN_SHARE of those pass. With `shared` and the
    shared tier on (share_angle > 0), the test runs at the shared tier's anchors and its
    verdict is shared between them (`sharing.share_flat`, with the share_* settings);
    otherwise at every point. Across processes each computes its share of the PCA and the
    shares are gathered.
    """
    name = SOURCE_NAMES[source]
    if threshold <= 0:
        return StageResult.nothing(f"{name}: off")
    n = run.points.shape[0]
    if n < k:
        return StageResult.nothing(f"{name}: off (the cloud has fewer than {k} points)")
    query, points = run.query, run.points
    where = f"{k} nearest points flatter than {threshold:g}"
    if left.size > TIER_PROBE_FROM:
        probe = query[left[np.linspace(0, left.size - 1, TIER_PROBE).astype(np.int64)]]
        _, variation = baselines.pca_with_variation(points, probe, k=k, tree=run.tree,
                                                    workers=-1, source=run.name,
                                                    rank=run.rank, checked=True)
        if np.mean(variation < threshold) < TIER_MIN_SHARE:
            return StageResult.nothing(f"{name}: 0% (a probe of {TIER_PROBE} points found "
                                       f"too few flat: skipped)")

    def flat_pca(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """((R, 3) normals, (R,) flat) at left[rows], TIER_PIECE at a time, the flat ones
        counted on the bar."""
        lo, hi = distributed.process_rows(rows.size) if run.split else (0, rows.size)
        candidates = query[left[rows[lo:hi]]]
        flat = np.zeros(candidates.size, dtype=bool)
        normals = np.empty((candidates.size, 3), dtype=np.float32)
        for start in range(0, candidates.size, TIER_PIECE):
            piece = slice(start, start + TIER_PIECE)
            normals[piece], variation = baselines.pca_with_variation(
                points, candidates[piece], k=k, tree=run.tree, workers=-1,
                source=run.name, rank=run.rank, checked=True)
            flat[piece] = variation < threshold
            if not run.split:
                run.bar.update(int(flat[piece].sum()))
        if run.split:  # the flat points and their normals of every share
            flat = distributed.gather_rows(flat)
            normals = distributed.gather_rows(normals)
            run.bar.update(int(flat.sum()))
        return normals, flat

    s = run.settings
    if shared and s.share_angle > 0:
        normals, flat, _ = sharing.share_flat(
            points, run.tree, query[left], flat_pca, stride=s.share_stride,
            neighbours=s.share_neighbours, min_anchors=s.share_min_anchors,
            max_angle=s.share_angle, on_shared=run.bar.update)
        where += f", tested at every {_ordinal(s.share_stride)} point and shared"
    else:
        normals, flat = flat_pca(np.arange(left.size))
    taken = left[flat]
    return StageResult(taken, normals[flat], np.full(taken.size, source, np.int8),
                       f"{name}: {_percent(taken.size / query.size)} ({where})"
                       + _not_overridden(run, f"{k} points"))


def shared_stage(run: _Run, left: np.ndarray) -> StageResult:
    """The shared tier on `left` (knn patches only): answers every point of `left`, with a
    shared normal or the network's (`sharing.predict_shared`)."""
    s = run.settings
    if s.share_angle <= 0:
        return StageResult.nothing("shared: off")
    if run.sampler.neighbourhood != "knn":
        return StageResult.nothing("shared: off (it needs knn patches; these are balls)")
    if left.size <= 1:
        return StageResult.nothing("shared: off (one point left)")
    normals, shared = sharing.predict_shared(
        run.points, run.tree, run.query[left], lambda rows: run.network(left[rows]),
        stride=s.share_stride,
        neighbours=s.share_neighbours, min_anchors=s.share_min_anchors,
        max_angle=s.share_angle, on_shared=run.bar.update)
    sources = np.where(shared, np.int8(SHARED), np.int8(NETWORK))
    return StageResult(left, normals, sources,
                       f"shared: {_percent(shared.sum() / run.query.size)} (the mean of the "
                       f"network's normals at every {_ordinal(s.share_stride)} point, where those "
                       f"among the {s.share_neighbours} nearest agree within "
                       f"{s.share_angle:g} degrees)"
                       + _not_overridden(run, f"{s.share_neighbours} points"))


def network_stage(run: _Run, left: np.ndarray) -> StageResult:
    """The network at every point of `left`."""
    normals = run.network(left)
    return StageResult(left, normals, np.full(left.size, NETWORK, np.int8),
                       f"network: {_percent(left.size / run.query.size)}")


def classical_stage(points: np.ndarray, query: np.ndarray, *, name=None) -> StageResult:
    """PCA normals of the FALLBACK_NEIGHBOURS nearest points (all of a smaller cloud) at
    every query point: three points get their exact plane."""
    k = min(points.shape[0], FALLBACK_NEIGHBOURS)
    normals = baselines.pca_normals(points, query, k=k, source=name).astype(np.float32)
    return StageResult(np.arange(query.size), normals, np.full(query.size, CLASSICAL, np.int8),
                       f"classical: 100% (PCA of the {k} nearest points)")


def _knn_counts(model: Model, hood: Neighbourhood) -> tuple[int, ...] | None:
    """The neighbour count of each scale under a knn rule, unclamped, else None (balls):
    the counts `PatchSampler.for_model` builds."""
    mc = model.config.model
    if hood.rule is Rule.RADIUS or (hood.rule is Rule.MODEL and mc.neighbourhood != "knn"):
        return None
    counts = np.asarray(knn_neighbour_counts(mc), dtype=np.float64)
    if hood.rule is Rule.KNN:
        counts = hood.neighbours * counts / counts[0]
    return tuple(max(1, round(c)) for c in counts)


def neighbourhood_summary(sampler: PatchSampler, hood: Neighbourhood | None = None, *,
                          probe: int = 256) -> dict[str, Any]:
    """What the sampler's neighbourhood rule gives on its cloud, for the user: the rule, the
    median patch radius of each scale in the cloud's units and the median number of cloud
    points a patch is cut from (measured at `probe` fixed random centres), the patches in
    words, and warnings when the cloud is too sparse for sensible patches.

    Args:
      sampler: the cloud's sampler.
      hood: the neighbourhood it was built from (its rule names the summary's); None: the
        model's.
    Returns:
      {"rule": str, "radii": [S floats], "points": [S ints], "patches": str,
      "warnings": [str, ...]}.
    """
    hood = Neighbourhood() if hood is None else hood
    n = sampler.num_cloud_points
    centres = np.random.default_rng(0).choice(n, size=min(n, probe), replace=False)
    radii = np.median(sampler.patch_radii(centres, np.random.default_rng(0)), axis=0)
    whose = "the model's rule" if hood.rule is Rule.MODEL else f"neighbourhood {hood}"
    sizes = " and ".join(f"{r:.4g}" for r in radii)
    if sampler.neighbourhood == "knn":
        rule = "knn " + ",".join(map(str, sampler.neighbours))
        counts = np.asarray(sampler.neighbours)
        words = (f"{' and '.join(map(str, counts))} nearest points ({whose}; median radius "
                 f"{sizes} in the cloud's units)")
    else:
        rule = ("radius " if hood.rule is Rule.RADIUS else "bbox ")
        rule += ",".join(f"{r:.4g}" for r in sampler.radii)
        counts = np.array([np.median(sampler.tree.query_ball_point(
            sampler.points[centres], r, return_length=True)) for r in sampler.radii])
        words = (f"balls of radius {' and '.join(f'{r:.4g}' for r in sampler.radii)} in the "
                 f"cloud's units ({whose}; median {' and '.join(map(str, counts.astype(int)))} "
                 f"points)")
    warnings = []
    if n < 10 * MIN_PATCH_POINTS:
        warnings.append(f"the cloud has only {n} points: patches span much of it, so "
                        f"normals are smoothed (a classical estimator may do as well)")
    if counts.min() < MIN_PATCH_POINTS:
        warnings.append(f"the smallest patch holds a median {int(counts.min())} points "
                        f"(fewer than {MIN_PATCH_POINTS}): the cloud is too sparse for this "
                        f"neighbourhood; choose a larger neighbourhood (radius:R or knn:K)")
    return {"rule": rule, "radii": [float(r) for r in radii],
            "points": [int(c) for c in counts], "patches": words, "warnings": warnings}


def source_shares(sources: np.ndarray) -> dict[str, float]:
    """{source name: fraction of the points} for the sources present."""
    counts = np.bincount(sources, minlength=len(SOURCE_NAMES))
    return {SOURCE_NAMES[i]: counts[i] / sources.size for i in range(len(SOURCE_NAMES))
            if counts[i]}


def _sources_text(shares: dict[str, float]) -> str:
    return ", ".join(f"{name} {_percent(share)}" for name, share in shares.items())


def cloud_normals(model: Model, points: np.ndarray, options: PredictOptions | None = None,
                  *, query_indices: np.ndarray | None = None, progress: bool = False,
                  name: str | os.PathLike | None = None,
                  across_processes: bool = False) -> CloudNormals:
    """Unoriented normals at `query_indices` of a cloud, stage by stage, in bounded memory.

    The cloud is checked once (`checks.check_cloud` with ``plane=True``); the options'
    neighbourhood, preset and settings are resolved against the model
    (`PredictOptions.inference`). A neighbourhood of K nearest points with K larger than
    the cloud is an error; a cloud smaller than the model's smallest patch (a knn rule's
    smallest count, else MIN_PATCH_POINTS) gets classical normals, with a warning.

    With `across_processes` (a run started with `distributed.initialize`) every process
    calls this with the same cloud and options; each runs its share of every stage and the
    shares are gathered: every process returns the whole result, bit-identical to one
    process's.

    Args:
      model: the model.
      points: (N, 3) float coordinates (any units).
      options: the prediction's choices (its orientation is not applied here); None: the
        defaults.
      query_indices: (M,) int indices of the points to estimate; None for all N.
      progress: show one tqdm bar over the whole query, with points/s.
      name: the cloud's file or name, for messages and the bar.
      across_processes: split the work over every process of the run.
    Returns:
      a `CloudNormals`.
    Raises:
      InputError: bad points or indices, a neighbourhood the cloud cannot satisfy.
    """
    options = PredictOptions() if options is None else options
    points, _ = check_cloud(points, name=name, plane=True)
    settings = options.inference(model.config.inference, model.config.model)
    hood = options.neighbourhood
    n = points.shape[0]
    query = np.arange(n) if query_indices is None else check_indices(
        query_indices, n, what="query_indices", allow_empty=False, name=name)
    counts = _knn_counts(model, hood)
    warnings: list[str] = []
    if hood.rule is Rule.KNN and hood.neighbours > n:
        raise InputError(f"neighbourhood {hood}: the cloud has only {n} points; choose "
                         f"K <= {n}", path=name)
    smallest = MIN_PATCH_POINTS if counts is None else min(counts)
    if n < smallest:
        warnings.append(f"the cloud has {n} points, fewer than the model's smallest patch "
                        f"({smallest} points): classical normals (PCA of the "
                        f"{min(n, FALLBACK_NEIGHBOURS)} nearest points) instead of the "
                        f"network's")
        stage = classical_stage(points, query, name=name)
        summary = {"rule": "classical", "radii": [], "points": [], "patches": "none",
                   "warnings": warnings}
        return _finish(*_assembled(query.size, [stage]), [stage.line], summary, [])
    if counts is not None and max(counts) > n:
        warnings.append(f"the patches of {' and '.join(map(str, counts))} nearest points are "
                        f"clamped to the cloud's {n} points")
    sampler = model.sampler(points, radius=hood.radius, neighbours=hood.neighbours, name=name,
                            checked=True)
    summary = neighbourhood_summary(sampler, hood)
    summary["warnings"] = warnings + summary["warnings"]
    filtered = filtering.runs_on(settings.filter_neighbours, sampler.neighbourhood, n)
    split = across_processes and jax.process_count() > 1
    label = None if name is None else os.fspath(name)
    bar = tqdm(total=query.size, unit="pt", disable=not progress, desc=label or "predict",
               smoothing=0.05)
    run = _Run(points=sampler.points, tree=sampler.tree, rank=sampler.leaf_rank, query=query,
               bar=bar, name=name, split=split, overridden=hood.rule is not Rule.MODEL,
               model=model, sampler=sampler, settings=settings, options=options,
               large_weight=np.zeros(query.size, np.float32) if filtered else None,
               denoised=denoising.runs_on(settings.denoise_neighbours, sampler.neighbourhood, n))
    results = _answered(run)
    tiers = [(k, t, source) for k, t, source in (
        (settings.fast_neighbours, settings.fast_variation, FLAT_PCA),
        (settings.wide_neighbours, settings.wide_variation, WIDE_PCA)) if t > 0 and n >= k]
    normals, sources = _assembled(query.size, results)
    lines = [r.line for r in results]
    if run.denoised:
        lines.append(_view_line(run, settings))
    elif settings.denoise_neighbours > 0:  # asked for, but it cannot run here
        why = ("it needs knn patches; these are balls" if sampler.neighbourhood != "knn"
               else f"the cloud has fewer than {settings.denoise_neighbours} points")
        lines.append(f"denoised view: off ({why})")
    if filtered:
        normals, complete, added = filtering.filter_completed(
            sampler.tree, sampler.points, query, normals, run.large_weight,
            settings.filter_neighbours, settings.filter_angle,
            settings.filter_complete_weight, lambda extra: _neighbours_answered(run, extra),
            piece=FILTER_PIECE)
        lines.append(_filter_line(complete, run.large_weight, settings, added))
    elif settings.filter_neighbours > 0:  # asked for, but it cannot run here
        why = ("it needs knn patches; these are balls" if sampler.neighbourhood != "knn"
               else f"the cloud has no more than {settings.filter_neighbours} points")
        lines.append(f"filter: off ({why})")
    bar.close()
    return _finish(normals, sources, lines, summary, tiers)


def _answered(run: _Run) -> list[StageResult]:
    """The stages in order on ``run.query``, each on the points the earlier ones left."""
    settings = run.settings
    stages: list[Callable[[np.ndarray], StageResult]] = [
        lambda left: flat_pca_stage(run, left, k=settings.fast_neighbours,
                                    threshold=settings.fast_variation, source=FLAT_PCA),
        lambda left: flat_pca_stage(run, left, k=settings.wide_neighbours,
                                    threshold=settings.wide_variation, source=WIDE_PCA,
                                    shared=True),
        lambda left: shared_stage(run, left),
        lambda left: network_stage(run, left),
    ]
    results = []
    left = np.arange(run.query.size)
    for stage in stages:
        if left.size == 0:
            break
        result = stage(left)
        results.append(result)
        left = np.setdiff1d(left, result.taken, assume_unique=True)
    return results


def _neighbours_answered(run: _Run, extra: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The stages at cloud indices `extra` (P,) that the neighbour filter needs and the query
    lacks (`filtering.filter_completed`), as `run` answered its own query, with the cloud's
    denoised view kept: ((P, 3) normals, (P,) filter weights)."""
    run.bar.total += extra.size
    run.bar.refresh()
    more = dataclasses.replace(run, query=extra, viewed=0,
                               large_weight=np.zeros(extra.size, np.float32))
    normals, _ = _assembled(extra.size, _answered(more))
    run.denoised_view = more.denoised_view
    return normals, more.large_weight


def _view_line(run: _Run, settings: InferenceConfig) -> str:
    share = run.viewed / run.query.size
    shared = ""
    if settings.denoise_stride > 1:
        shared = (f"; its network at every {_ordinal(settings.denoise_stride)} point, "
                  f"shared to the others")
        # Each process counts its own rows' view only: the share is said in one process.
        if run.denoised_view is not None and not run.split:
            shared += f", on {_percent(run.denoised_view.runs / run.query.size)}"
    return (f"denoised view: {_percent(share)} (the network also on the cloud projected onto "
            f"the planes of {settings.denoise_neighbours} nearest points, averaged in by the "
            f"gate's weight of the larger scales where it is above "
            f"{settings.denoise_min_weight:g}{shared})")


def _filter_line(complete: np.ndarray, large_weight: np.ndarray,
                 settings: InferenceConfig, added: int = 0) -> str:
    k = settings.filter_neighbours
    if not complete.any():
        return (f"filter: 0% (no asked point has its {k} nearest points in the query: a "
                f"sparse query keeps the network's normals)")
    moved = float(np.mean(complete & (large_weight > 0)))
    where = f"where the {k} nearest points are all in the query"
    if added:
        where = (f"where the {k} nearest points are in the query or, for a weight above "
                 f"{settings.filter_complete_weight:g}, were predicted too: {added} more "
                 f"points")
    return (f"filter: {_percent(moved)} (towards the mean of the {k} nearest normals within "
            f"{settings.filter_angle:g} degrees, by the gate's weight of the larger scales; "
            f"{where})")


def _assembled(m: int, results: list[StageResult]) -> tuple[np.ndarray, np.ndarray]:
    """The stages' answers put together: (m, 3) float32 normals, (m,) int8 sources."""
    normals = np.empty((m, 3), dtype=np.float32)
    sources = np.full(m, -1, dtype=np.int8)
    for result in results:
        normals[result.taken] = result.normals
        sources[result.taken] = result.sources
    if (sources < 0).any():  # a stage that answered nothing left nothing behind
        raise AssertionError("a query point was answered by no stage")
    return normals, sources


def _finish(normals: np.ndarray, sources: np.ndarray, lines: list[str],
            summary: dict[str, Any], tiers: list[tuple[int, float, int]]) -> CloudNormals:
    """The result and its summary: the stages' `lines`, the shares of `sources` (`tiers`:
    the flat-PCA stages that ran, as (k, threshold, source))."""
    shares = source_shares(sources)
    summary = dict(summary, stages=lines, shares=shares, sources_text=_sources_text(shares))
    summary["fast_shares"] = [shares.get(SOURCE_NAMES[s], 0.0) for _, _, s in tiers]
    summary["fast_tiers"] = [[k, t] for k, t, _ in tiers]
    summary["fast_share"] = float(sum(summary["fast_shares"]))
    summary["shared_share"] = shares.get("shared", 0.0)
    return CloudNormals(normals, sources, SOURCE_NAMES, summary)


def run_tiers(points: np.ndarray, query: np.ndarray, tiers: list[tuple[int, float]],
              out: np.ndarray, *, tree: cKDTree | None = None) -> tuple[np.ndarray, list[int]]:
    """The flat-PCA stages alone, in order, on a query (for benchmarks that score them):
    writes the taken points' normals into `out`.

    Args:
      points: (N, 3) float the cloud.
      query: (M,) int centre indices.
      tiers: [(neighbour count, variation threshold), ...].
      out: (M, 3) float32, written at the points taken.
      tree: the cloud's cKDTree, or None to build one.
    Returns:
      (M,) bool the points taken, and the number each tier took.
    """
    points, _ = check_cloud(points, extent=False)
    tree = cKDTree(points) if tree is None else tree
    run = _Run(points=points, tree=tree, rank=leaf_rank(tree), query=np.asarray(query, np.int64),
               bar=tqdm(disable=True))
    taken = np.zeros(query.size, dtype=bool)
    counts = []
    for k, threshold in tiers:
        result = flat_pca_stage(run, np.flatnonzero(~taken), k=k, threshold=threshold,
                                source=FLAT_PCA)
        out[result.taken] = result.normals
        taken[result.taken] = True
        counts.append(int(result.taken.size))
    return taken, counts
