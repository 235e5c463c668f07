"""Pictures of an evaluation (PNG, matplotlib's non-interactive Agg backend).

- :func:`plot_error_cloud`: a cloud's evaluated points coloured by unoriented angle error
  on a fixed 0-60 degree colour map, two orthographic views, RMSE in the title.
- :func:`plot_scale_selection`: the scale the gate picked at each point, and its histogram.
- :func:`plot_plane_patches`: a few patches' points coloured by the predicted and the true
  LPFC main-plane label.
- :func:`cloud_picture`: a predicted cloud (a user's scan) shaded by its normals from two
  sides, and coloured by where each normal came from (``jaxnormals predict --picture``).

Every function writes one small PNG (low dpi, at most ``max_points`` points drawn, a
reproducible random subset when there are more) and returns its path. Figures are built
with the object-oriented API on a private ``Figure`` (no pyplot global state), so this
module is safe to use from threads and never opens a window.
"""

from __future__ import annotations

import io
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import BoundaryNorm, ListedColormap, Normalize, to_rgb
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from scipy.spatial import cKDTree

from jaxnormals.errors import InputError
from jaxnormals.io.atomic import atomic_write

__all__ = [
    "CLOUD_MAX_POINTS",
    "ERROR_CMAP",
    "ERROR_MAX_DEG",
    "MAX_POINTS",
    "cloud_picture",
    "plot_error_cloud",
    "plot_plane_patches",
    "plot_scale_selection",
]

#: Upper end of the error colour map, degrees (larger errors saturate).
ERROR_MAX_DEG = 60.0
#: Colour map of the angle errors.
ERROR_CMAP = "viridis"
#: Points drawn per picture at most.
MAX_POINTS = 5000
#: Points drawn by `cloud_picture` at most (a random subset of a larger cloud).
CLOUD_MAX_POINTS = 200_000
_DPI = 72
#: (first axis, second axis, label) of the two orthographic views: top (x-y), front (x-z).
_VIEWS = ((0, 1, "top (x, y)"), (0, 2, "front (x, z)"))
_PLANE_COLOURS = ListedColormap(["#d62728", "#1f77b4"])  # 0 off-plane red, 1 on-plane blue


def _subsample(n: int, max_points: int, seed: int) -> np.ndarray:
    """Sorted indices of a reproducible random subset of at most max_points of range(n)."""
    if n <= max_points:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, size=max_points, replace=False))


def _check_points(points, values, what: str) -> tuple[np.ndarray, np.ndarray]:
    pts = np.asarray(points, dtype=np.float64)
    val = np.asarray(values)
    if pts.ndim != 2 or pts.shape[1] != 3 or val.shape[:1] != pts.shape[:1]:
        raise InputError(f"points must be (M, 3) and {what} (M,), got {pts.shape} and "
                         f"{val.shape}")
    return pts, val


def _save(fig: Figure, path: str | os.PathLike) -> str:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=_DPI)
    return os.fspath(path)


def _marker_size(n: int) -> float:
    """Marker area (points^2) that keeps sparse and dense pictures readable."""
    return float(np.clip(12000.0 / max(n, 1), 1.5, 16.0))


def _two_views(fig: Figure, axes, pts: np.ndarray, colour, *, cmap, norm):
    """Scatter the points in the two orthographic views; returns the last artist."""
    art = None
    size = _marker_size(pts.shape[0])
    order = np.argsort(pts[:, 2])  # draw far points first in the top view
    for ax, (a, b, label) in zip(axes, _VIEWS, strict=True):
        o = order if b == 1 else np.argsort(-pts[:, 1])
        art = ax.scatter(pts[o, a], pts[o, b], c=np.asarray(colour)[o], cmap=cmap, norm=norm,
                         s=size, linewidths=0, rasterized=True)
        ax.set_aspect("equal")
        ax.set_title(label, fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
    return art


def plot_error_cloud(points, errors_deg, path: str | os.PathLike, *, title: str,
                     rmse: float | None = None, max_points: int = MAX_POINTS,
                     seed: int = 0) -> str:
    """Evaluated points coloured by angle error, two orthographic views.

    Args:
      points: (M, 3) float coordinates of the evaluated points (any unit).
      errors_deg: (M,) float unoriented angle errors, degrees; coloured on 0..60
        (``ERROR_MAX_DEG``), larger values saturate.
      path: the PNG to write (folders created).
      title: the figure title (e.g. method and cloud name).
      rmse: the cloud's RMSE in degrees, appended to the title; None = computed from
        ``errors_deg``.
      max_points: draw at most this many points (a random subset, reproducible from seed).
      seed: seed of the subset.

    Returns:
      The path written, as a str.
    """
    pts, err = _check_points(points, errors_deg, "errors_deg")
    if rmse is None:
        rmse = float(np.sqrt(np.mean(np.square(err, dtype=np.float64)))) if err.size else 0.0
    keep = _subsample(pts.shape[0], max_points, seed)
    fig = Figure(figsize=(6.4, 3.4))
    axes = fig.subplots(1, 2)
    art = _two_views(fig, axes, pts[keep], err[keep], cmap=colormaps[ERROR_CMAP],
                     norm=Normalize(0.0, ERROR_MAX_DEG))
    fig.subplots_adjust(left=0.02, right=0.86, bottom=0.03, top=0.8, wspace=0.08)
    bar = fig.colorbar(art, cax=fig.add_axes((0.89, 0.12, 0.025, 0.62)), extend="max")
    bar.set_label("angle error (degrees)", fontsize=8)
    fig.suptitle(f"{title}\nRMSE {rmse:.2f} degrees", fontsize=9)
    return _save(fig, path)


def plot_scale_selection(points, selected_scale, path: str | os.PathLike, *,
                         scales: Sequence[float], title: str, max_points: int = MAX_POINTS,
                         seed: int = 0) -> str:
    """The scale chosen by the gate at each evaluated point, and the histogram of choices.

    Args:
      points: (M, 3) float coordinates of the evaluated points.
      selected_scale: (M,) int index into ``scales`` of each point's selected scale.
      path: the PNG to write.
      scales: the S patch radii (fractions of the bounding-box diagonal), for labels.
      title: the figure title.
      max_points: draw at most this many points in the views (the histogram uses all).
      seed: seed of the subset.

    Returns:
      The path written, as a str.

    Raises:
      InputError: shapes that do not match, or indices outside [0, S).
    """
    pts, sel = _check_points(points, selected_scale, "selected_scale")
    s = len(scales)
    sel = sel.astype(np.int64)
    if sel.size and (sel.min() < 0 or sel.max() >= s):
        raise InputError(f"selected_scale must lie in [0, {s}), got {sel.min()}..{sel.max()}")
    colours = colormaps["tab10"].resampled(10)
    cmap = ListedColormap([colours(i % 10) for i in range(s)])
    norm = BoundaryNorm(np.arange(s + 1) - 0.5, s)
    keep = _subsample(pts.shape[0], max_points, seed)
    fig = Figure(figsize=(8.4, 3.0))
    axes = fig.subplots(1, 3, gridspec_kw={"width_ratios": [1, 1, 0.8]})
    _two_views(fig, axes[:2], pts[keep], sel[keep], cmap=cmap, norm=norm)
    counts = np.bincount(sel, minlength=s)
    share = 100.0 * counts / max(int(counts.sum()), 1)
    labels = [f"{r:g}" for r in scales]
    axes[2].bar(np.arange(s), share, color=[cmap(i) for i in range(s)])
    axes[2].set_xticks(np.arange(s), labels, fontsize=7)
    axes[2].set_xlabel("patch radius (fraction of diagonal)", fontsize=7)
    axes[2].set_ylabel("% of points", fontsize=7)
    axes[2].tick_params(labelsize=7)
    fig.suptitle(title, fontsize=9)
    fig.subplots_adjust(left=0.02, right=0.98, bottom=0.18, top=0.8, wspace=0.25)
    return _save(fig, path)


def plot_plane_patches(patches, predicted, labels, path: str | os.PathLike, *, title: str,
                       radius: float | None = None) -> str:
    """Main-plane classification of a few patches: predicted labels beside the true ones.

    One row per patch; left the points coloured by the classifier's decision
    (``logit > 0``, blue = on the main plane, red = off), right by the LPFC label; the
    row title gives the share of points classified correctly.

    Args:
      patches: (P, K, 3) float patch points (normalised coordinates, unit ball).
      predicted: (P, K) bool / {0, 1} predicted main-plane membership.
      labels: (P, K) bool / {0, 1} LPFC labels.
      path: the PNG to write.
      title: the figure title.
      radius: the patches' radius as a fraction of the diagonal, shown in the title.

    Returns:
      The path written, as a str.
    """
    pts = np.asarray(patches, dtype=np.float64)
    pred = np.asarray(predicted) > 0.5
    true = np.asarray(labels) > 0.5
    if pts.ndim != 3 or pts.shape[2] != 3 or pred.shape != pts.shape[:2] or \
            true.shape != pts.shape[:2] or pts.shape[0] == 0:
        raise InputError(f"patches must be (P, K, 3) with P >= 1 and labels (P, K), got "
                         f"{pts.shape}, {pred.shape}, {true.shape}")
    p = pts.shape[0]
    fig = Figure(figsize=(5.0, 2.4 * p))
    norm = Normalize(0.0, 1.0)
    for i in range(p):
        acc = 100.0 * float(np.mean(pred[i] == true[i]))
        for j, (lab, what) in enumerate(((pred[i], "predicted"), (true[i], "LPFC label"))):
            ax = fig.add_subplot(p, 2, 2 * i + j + 1, projection="3d")
            ax.scatter(pts[i, :, 0], pts[i, :, 1], pts[i, :, 2], c=lab.astype(float),
                       cmap=_PLANE_COLOURS, norm=norm, s=3, linewidths=0, depthshade=False)
            ax.set_xlim(-1, 1)
            ax.set_ylim(-1, 1)
            ax.set_zlim(-1, 1)
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_zticks([])
            ax.set_title(f"patch {i + 1}: {what}" + (f" ({acc:.0f}% right)" if j == 0 else ""),
                         fontsize=7)
    extra = "" if radius is None else f" (radius {radius:g})"
    fig.suptitle(f"{title}{extra}\nblue: on the main plane, red: off", fontsize=8)
    fig.subplots_adjust(left=0.0, right=1.0, bottom=0.02, top=1 - 0.35 / p, wspace=0.0)
    return _save(fig, path)


# The cloud picture's two cameras: (azimuth, elevation) in degrees, orthographic, looking at
# the cloud from the front-left and from the back-right, both a little from above.
_CAMERAS = ((-60.0, 25.0, "front"), (120.0, 25.0, "back"))
#: The cloud picture's light, in camera coordinates (right, up, towards the viewer).
_LIGHT = np.array([-0.35, 0.45, 0.82])
#: Each panel of the cloud picture: its side in pixels, and in inches at the picture's dpi.
_PANEL_PIXELS = 480
_PANEL_INCHES = 4.8
#: Rows checked (finite values) or counted (sources) at a time.
_CHECK_ROWS = 1 << 20
#: The widest square a point covers: (2 * _MAX_SPLAT + 1) pixels on a side.
_MAX_SPLAT = 12
#: Pixels written per panel at most, all points' squares together.
_SPLAT_BUDGET = 2_000_000
_SOURCE_COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b",
                   "#e377c2", "#7f7f7f", "#bcbd22", "#17becf")


def _camera(azimuth: float, elevation: float) -> np.ndarray:
    """(3, 3) rows: the camera's right, up and towards-the-viewer axes in cloud coordinates
    (z up), for a viewer at `azimuth` degrees about z and `elevation` degrees above."""
    a, e = np.radians(azimuth), np.radians(elevation)
    towards = np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
    right = np.array([-np.sin(a), np.cos(a), 0.0])
    return np.stack([right, np.cross(towards, right), towards])


def _spacing(points: np.ndarray) -> float:
    """The typical spacing of (M, 3) points: the median distance from up to 2,000 of them to
    their nearest neighbour (0 for a single point)."""
    if points.shape[0] < 2:
        return 0.0
    probe = points[_subsample(points.shape[0], 2000, 0)]
    return float(np.median(cKDTree(points).query(probe, k=2)[0][:, 1]))


def _render(view: np.ndarray, colour: np.ndarray, *, spacing: float) -> np.ndarray:
    """(P, P, 3) float RGB image of points seen by an orthographic camera, white background.

    Args:
      view: (M, 3) camera coordinates (right, up, towards the viewer) of the points.
      colour: (M, 3) RGB in [0, 1] of each point.
      spacing: the points' typical spacing (`_spacing`), in the units of `view`.

    Each point covers a square of pixels three times as wide as `spacing`, so a surface
    shows no holes at any density (within _MAX_SPLAT and _SPLAT_BUDGET); where points
    overlap, the nearest one to the viewer is shown (a z-buffer).
    """
    size = _PANEL_PIXELS
    low, high = view[:, :2].min(axis=0), view[:, :2].max(axis=0)
    extent = max(float((high - low).max()), 1e-30)
    scale = (size - 8) / extent
    centre = (low + high) / 2
    col = np.clip(np.rint((view[:, 0] - centre[0]) * scale + size / 2), 0, size - 1)
    row = np.clip(np.rint((centre[1] - view[:, 1]) * scale + size / 2), 0, size - 1)
    col, row = col.astype(np.int64), row.astype(np.int64)
    widest = (np.sqrt(_SPLAT_BUDGET / view.shape[0]) - 1) / 2   # bounds time and memory
    radius = int(np.clip(np.rint(1.5 * spacing * scale), 0, max(0.0, min(_MAX_SPLAT, widest))))
    offsets = np.arange(-radius, radius + 1)
    dx, dy = (d.ravel() for d in np.meshgrid(offsets, offsets))
    pixel = (np.clip(row[None] + dy[:, None], 0, size - 1) * size
             + np.clip(col[None] + dx[:, None], 0, size - 1)).ravel()
    # Each point's rank from the viewer (0 = nearest); every pixel keeps the smallest rank
    # of the points covering it.
    nearest_first = np.argsort(-view[:, 2], kind="stable")
    rank = np.empty(view.shape[0], np.int64)
    rank[nearest_first] = np.arange(view.shape[0])
    best = np.full(size * size, view.shape[0], np.int64)
    np.minimum.at(best, pixel, np.tile(rank, dx.size))
    covered = best < view.shape[0]
    image = np.ones((size * size, 3))
    image[covered] = colour[nearest_first[best[covered]]]
    return image.reshape(size, size, 3)


def _check_cloud_picture(points, normals, sources, source_names, max_points, seed):
    """The inputs of `cloud_picture` as arrays, or an InputError that says which is wrong."""
    pts, nrm = np.asarray(points), np.asarray(normals)
    if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] == 0:
        raise InputError(f"points must be (N, 3) with N >= 1, got shape {pts.shape}")
    if nrm.shape != pts.shape:
        raise InputError(f"normals must have the points' shape {pts.shape}, got {nrm.shape}")
    for name, arr in (("points", pts), ("normals", nrm)):
        if not np.issubdtype(arr.dtype, np.number) or np.iscomplexobj(arr):
            raise InputError(f"{name} must be real numbers, got dtype {arr.dtype}")
        for start in range(0, arr.shape[0], _CHECK_ROWS):   # bounded memory on any cloud
            bad = ~np.isfinite(arr[start:start + _CHECK_ROWS]).all(axis=1)
            if bad.any():
                raise InputError(f"{name} row {start + int(np.argmax(bad))} is not finite")
    if not isinstance(max_points, int | np.integer) or isinstance(max_points, bool) or \
            max_points < 1:
        raise InputError(f"max_points must be an integer >= 1, got {max_points!r}")
    if not isinstance(seed, int | np.integer) or isinstance(seed, bool):
        raise InputError(f"seed must be an integer, got {seed!r}")
    if sources is None:
        return pts, nrm, None, ()
    src = np.asarray(sources)
    if src.shape != pts.shape[:1]:
        raise InputError(f"sources must be ({pts.shape[0]},), one per point, got {src.shape}")
    if not np.issubdtype(src.dtype, np.integer):
        raise InputError(f"sources must be integers indexing source_names, got dtype "
                         f"{src.dtype}")
    if source_names is None or isinstance(source_names, str) or len(source_names) == 0:
        raise InputError("sources need source_names: a sequence of names, one per source "
                         "index, e.g. ('network', 'shared', 'flat PCA')")
    names = tuple(str(n) for n in source_names)
    low, high = int(src.min()), int(src.max())
    if low < 0 or high >= len(names):
        raise InputError(f"sources must lie in [0, {len(names)}) to index source_names "
                         f"{names}, got {low}..{high}")
    return pts, nrm, src, names


def cloud_picture(path: str | os.PathLike, points, normals, *, sources=None,
                  source_names: Sequence[str] | None = None,
                  max_points: int = CLOUD_MAX_POINTS, seed: int = 0) -> Path:
    """A PNG of a cloud and its normals: two views shaded by the normals, and one coloured by
    where each normal came from.

    The first two panels look at the cloud from two opposite sides (orthographic, a little
    from above, z up); each point is drawn in grey, as bright as its normal faces the light
    (``|n . light|``: unoriented normals shade as oriented ones do), so smooth surfaces look
    smooth and wrong normals show as speckle. With `sources`, a third panel shows the first
    view coloured by source, with a legend that gives the share of all points of each
    source present.
    A cloud of more than `max_points` points is drawn as a reproducible random subset of
    that many (from `seed`), so time and memory stay bounded on any cloud; the shares in the
    legend count every point.

    Args:
      path: the PNG to write (parent folders created; written atomically: a temporary file,
        then a rename, so no half-written picture is ever left).
      points: (N, 3) real coordinates, any unit and offset.
      normals: (N, 3) real normals (unit length or not: only their direction is used).
      sources: (N,) integers indexing `source_names`: where each point's normal came from;
        None (default) draws the two shaded views only.
      source_names: the names of the sources, e.g. ``("network", "shared", "flat PCA")``;
        required with `sources`.
      max_points: at most this many points drawn (>= 1).
      seed: the seed of the subset.

    Returns:
      The path written.

    Raises:
      InputError: shapes that do not match, non-finite or non-numeric values, sources
        outside ``[0, len(source_names))``, or a file that cannot be written.
    """
    pts, nrm, src, names = _check_cloud_picture(points, normals, sources, source_names,
                                                max_points, seed)
    n = pts.shape[0]
    keep = _subsample(n, int(max_points), int(seed))
    drawn = pts[keep].astype(np.float64)
    drawn -= drawn.mean(axis=0)      # a scan at a large offset keeps its precision
    unit = nrm[keep].astype(np.float64)
    unit /= np.maximum(np.linalg.norm(unit, axis=1, keepdims=True), 1e-30)
    light = _LIGHT / np.linalg.norm(_LIGHT)
    spacing = _spacing(drawn)
    panels = [(_CAMERAS[0], None), (_CAMERAS[1], None)]
    if src is not None:
        palette = np.array([to_rgb(_SOURCE_COLOURS[i % 10]) for i in range(len(names))])
        panels.append((_CAMERAS[0], palette[src[keep]]))
    fig = Figure(figsize=(_PANEL_INCHES * len(panels), _PANEL_INCHES + 0.45))
    axes = fig.subplots(1, len(panels))
    for ax, ((azimuth, elevation, side), colour) in zip(axes, panels, strict=True):
        frame = _camera(azimuth, elevation)
        if colour is None:   # grey, as bright as the normal faces the light
            shade = 0.1 + 0.78 * np.abs(unit @ (light @ frame))
            colour = np.repeat(shade[:, None], 3, axis=1)
            ax.set_title(f"shaded by the normals ({side})", fontsize=9)
        else:
            counts = sum(np.bincount(src[i:i + _CHECK_ROWS], minlength=len(names))
                         for i in range(0, n, _CHECK_ROWS))   # bounded memory
            handles = [Line2D([], [], marker="s", linestyle="", color=palette[i],
                              label=f"{name} {100.0 * counts[i] / n:.0f}%")
                       for i, name in enumerate(names) if counts[i]]   # those present
            ax.legend(handles=handles, loc="lower right", fontsize=8, framealpha=0.8,
                      handletextpad=0.2, borderpad=0.3)
            ax.set_title("where the normals came from", fontsize=9)
        ax.imshow(_render(drawn @ frame.T, colour, spacing=spacing), interpolation="nearest")
        ax.set_axis_off()
    shown = f"{n:,} points" + (f", a random {keep.size:,} drawn" if keep.size < n else "")
    fig.suptitle(shown, fontsize=9)
    fig.subplots_adjust(left=0.01, right=0.99, bottom=0.01, top=0.86, wspace=0.03)
    FigureCanvasAgg(fig)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=100)
    atomic_write(path, buffer.getvalue(), make_parents=True)
    return Path(path)
