"""Per-cloud records: one method on one cloud, predicted, scored and saved; and resume.

For each (method, cloud) three files are written under ``OUT/per_cloud/<method slug>/``:

    <cloud>.normals  predicted unoriented normals, one row per evaluated point, in .pidx
                     order (PCPNet's prediction format)
    <cloud>.npz      evaluated indices, per-point errors (degrees), selected scales
    <cloud>.json     the record: RMSE, plane accuracy, scale counts, seconds, settings;
                     written last, so its presence marks the cloud as done

A record is reused (:func:`load_record`) only when its settings equal the current ones and
all three files exist.
"""

from __future__ import annotations

import io
import json
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from jaxnormals import metrics
from jaxnormals.errors import InputError
from jaxnormals.evaluation.methods import EvalCloud, Method
from jaxnormals.io import PCPNetShape, atomic_write, read_pcpnet_cloud

#: Version of the per-cloud files; bump when their meaning changes.
FORMAT = 1


def record_path(out_dir: Path, method: Method, cloud: str, ext: str) -> Path:
    """``out_dir/per_cloud/<method slug>/<cloud><ext>``."""
    return out_dir / "per_cloud" / method.slug / (cloud + ext)


def load_record(out_dir: Path, method: Method, cloud: str,
                settings: Mapping[str, Any]) -> dict[str, Any] | None:
    """The saved record of (method, cloud) when complete and made with the same settings."""
    jpath = record_path(out_dir, method, cloud, ".json")
    try:
        rec = json.loads(jpath.read_text())
    except (OSError, ValueError):
        return None
    if rec.get("settings") != json.loads(json.dumps(settings)):
        return None
    if not (record_path(out_dir, method, cloud, ".normals").is_file()
            and record_path(out_dir, method, cloud, ".npz").is_file()):
        return None
    return rec


def run_one(out_dir: Path, method: Method, ec: EvalCloud,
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
    rec = {"format": FORMAT, "cloud": name, "method": method.name, "rmse": rmse,
           "num_points": int(m), "plane_accuracy": acc, "plane_accuracy_per_scale": acc_scales,
           "scale_counts": counts, "seconds": round(seconds, 3), "settings": settings}
    atomic_write(record_path(out_dir, method, name, ".normals"), _normals_text(normals),
                 make_parents=True)
    atomic_write(record_path(out_dir, method, name, ".npz"), _npz_bytes(
        query_indices=ec.query_indices,
        errors_deg=None if errors is None else errors.astype(np.float32),
        selected_scale=None if sel is None else sel.astype(np.int16)), make_parents=True)
    atomic_write(record_path(out_dir, method, name, ".json"),
                 (json.dumps(rec, indent=1) + "\n").encode(), make_parents=True)
    return rec


def query_for(cloud: PCPNetShape, all_points: bool) -> np.ndarray:
    """(M,) int64 evaluated indices: the cloud's .pidx, or every point."""
    if all_points or cloud.pidx is None:
        return np.arange(cloud.points.shape[0], dtype=np.int64)
    return np.asarray(cloud.pidx, dtype=np.int64)


def read_cloud(data_dir: Path, list_path: Path, name: str) -> PCPNetShape:
    """Reads a listed cloud; an error names the list that listed it."""
    try:
        return read_pcpnet_cloud(data_dir, name)
    except InputError as exc:
        raise InputError(f"{exc.problem} (shape {name!r} listed in {list_path})",
                         path=exc.path, line=exc.line) from None


def _normals_text(normals: np.ndarray) -> bytes:
    rows = np.asarray(normals, dtype=np.float64)
    line = "%.6f %.6f %.6f\n"
    return ((line * rows.shape[0]) % tuple(rows.ravel().tolist())).encode("ascii")


def _npz_bytes(**arrays: np.ndarray) -> bytes:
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
