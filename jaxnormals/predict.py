"""Normals for whole clouds: the library entry point and the file command.

    normals = estimate_normals(points)                          # shipped weights, unoriented
    normals = estimate_normals(points, orient="consistent")     # + MST orientation
    normals, sources, names = estimate_normals(points, preset="exact", return_sources=True)
    report = write_normals(["a.laz", "scans/"], "out/", PredictOptions(orient="sensor"))

Both take one `options.PredictOptions` (the neighbourhood, the preset, the orientation, the
dtype, the batch size, the seed and the expert ``inference.*`` settings), under the names of
the command's options. The prediction itself is `inference.cloud_normals`; this module
orients the result, and reads and writes the files.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

from jaxnormals import distributed, io, orientation
from jaxnormals.errors import InputError, JaxNormalsError
from jaxnormals.inference import (
    DEFAULT_MODEL,
    Model,
    cloud_normals,
    default_model_path,
    export_model,
    load_default_model,
    resolve_model,
)
from jaxnormals.options import DEFAULT_BATCH_SIZE, Orient, Orientation, PredictOptions

__all__ = [
    "DEFAULT_MODEL",
    "FilesReport",
    "default_model_path",
    "estimate_normals",
    "export_model",
    "load_default_model",
    "orient_normals",
    "resolve_model",
    "write_normals",
]


def estimate_normals(points: np.ndarray, *, model: Model | str | os.PathLike | None = None,
                     neighbourhood: Any = None, preset: Any = "balanced", orient: Any = None,
                     dtype: str | None = None, batch_size: int = DEFAULT_BATCH_SIZE,
                     seed: int = 0, settings: Sequence[str] = (), progress: bool = False,
                     return_sources: bool = False):
    """Normals of every point of a cloud (the library entry point; the command's choices).

    Args:
      points: (N, 3) float coordinates, N >= 3, not all on one line.
      model: a `Model`, a run-folder path, or ``"default"``/None for the shipped weights.
      neighbourhood: "model" / None (the model's rule), "knn:K" or "radius:R" (the cloud's
        units), or an `options.Neighbourhood`.
      preset: "exact" (the network at every point), "balanced" (the model's settings) or
        "fast" (the wide flat-PCA tier too).
      orient: None / "none", "consistent" (MST propagation, outward on closed surfaces; True
        also), or a point (x, y, z) to face. ("sensor" needs a file's sensors:
        `write_normals`.)
      dtype: the network's compute dtype ("model", "auto", "float32", "bfloat16"), or None
        for the model's.
      batch_size: patches per network call (does not change the result).
      seed: seed of the random patch subsets.
      settings: expert settings, ``inference.FIELD=VALUE`` (config.InferenceConfig).
      progress: show a progress bar.
      return_sources: also return where each normal came from.
    Warns:
      UserWarning: the summary's warnings (a cloud too small or too sparse for the patches).
    Returns:
      (N, 3) float32 unit normals, unoriented unless `orient` says otherwise; with
      `return_sources`, (normals, (N,) int8 sources, the tuple of source names they index).
    Raises:
      InputError: bad points or choices (checked before the model loads).
      CheckpointError: no such model.
    """
    options = PredictOptions(neighbourhood=neighbourhood, preset=preset, orient=orient,
                             dtype=dtype, batch_size=batch_size, seed=seed,
                             settings=tuple(settings))
    if options.orient.kind is Orient.SENSOR:
        raise InputError("orient='sensor' needs the sensor positions a file records: use "
                         "write_normals on the file, or orient=(x, y, z)")
    m = resolve_model(model)
    result = cloud_normals(m, points, options, progress=progress)
    for warning in result.summary["warnings"]:
        warnings.warn(warning, UserWarning, stacklevel=2)
    normals = orient_normals(points, result.normals, options.orient,
                             k=options.inference(m.config.inference).orient_neighbours)
    if return_sources:
        return normals, result.sources, result.source_names
    return normals


def orient_normals(points: np.ndarray, normals: np.ndarray, orient: Any = None, *,
                   k: int = 10, sensors: np.ndarray | None = None,
                   sensor_index: np.ndarray | None = None,
                   name: str | os.PathLike | None = None) -> np.ndarray:
    """Applies an orientation (`options.Orientation.parse` reads `orient`).

    Args:
      points: (N, 3) float coordinates.
      normals: (N, 3) float normals.
      orient: none, consistent, a point (x, y, z) or sensor.
      k: neighbours of the MST graph (consistent).
      sensors, sensor_index: the file's sensors (`io.Cloud.sensors`, `.sensor_index`), for
        sensor.
      name: the file, for messages.
    Returns:
      (N, 3) float32 normals.
    Raises:
      InputError: sensor orientation of a cloud whose file records no sensor.
    """
    orient = Orientation.parse(orient)
    if orient.kind is Orient.TOWARDS:
        return orientation.orient_towards(points, normals, np.asarray(orient.point))
    if orient.kind is Orient.CONSISTENT:
        return orientation.orient_mst(points, normals, k=k)
    if orient.kind is Orient.SENSOR:
        if sensors is None:
            raise _no_sensor(name)
        try:
            return orientation.orient_towards_sensors(points, normals, sensors, sensor_index)
        except InputError as exc:
            raise InputError(f"--orient sensor: {exc}", path=name) from None
    return np.asarray(normals, dtype=np.float32)


def _no_sensor(name: str | os.PathLike | None) -> InputError:
    return InputError("--orient sensor: the file records no sensor position (E57 scan poses, "
                      "a PCD VIEWPOINT); use --orient X,Y,Z or consistent", path=name)


@dataclasses.dataclass
class FilesReport:
    """What `write_normals` did, in input order.

    Attributes:
      written: one summary dict per cloud written: input, output, points, model, scales,
        seconds, points_per_second, holes (the file's points without coordinates,
        `io.holes`) and holes_kept (written back with NaN normals: a PCD output; else left
        out), picture (a path or None), neighbourhood (the
        `inference.CloudNormals` summary: patches, sources_text, stages, warnings, ...).
      skipped: (path, reason) of the files of a folder that are not point clouds.
      failed: (path, reason) of the clouds that could not be read, predicted or written.
    """

    written: list[dict[str, Any]] = dataclasses.field(default_factory=list)
    skipped: list[tuple[str, str]] = dataclasses.field(default_factory=list)
    failed: list[tuple[str, str]] = dataclasses.field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.failed


def _expand(inputs: Sequence[str | os.PathLike], report: FilesReport) -> tuple[list[Path], bool]:
    """The files to predict (a folder: its files, sorted, those that are not point clouds,
    `io.not_a_cloud`, skipped into `report`); and whether a folder was given."""
    files: list[Path] = []
    folder_given = False
    for item in inputs:
        path = Path(item)
        if not path.is_dir():
            files.append(path)  # checked by io.plan_outputs
            continue
        folder_given = True
        found = sorted(p for p in path.iterdir() if p.is_file() and not p.name.startswith("."))
        reasons = [io.not_a_cloud(p) for p in found]
        clouds = [p for p, why in zip(found, reasons, strict=True) if why is None]
        report.skipped += [(str(p), why) for p, why in zip(found, reasons, strict=True)
                           if why is not None]
        if not clouds:
            seen = "".join(f"; {p.name}: {why}"
                           for p, why in list(zip(found, reasons, strict=True))[:3])
            raise InputError(f"no point cloud file in this folder (looked for "
                             f"{', '.join(io.CLOUD_EXTENSIONS)}){seen}", path=path)
        files += clouds
    return files, folder_given


def _picture_path(picture: str | os.PathLike | bool | None, dst: Path,
                  many: bool) -> Path | None:
    """Where a cloud's picture goes: None (none); True: beside its output (``.png``); a
    path: that file (one cloud), or that folder (several)."""
    if picture is None or picture is False:
        return None
    if picture is True:
        return dst.with_suffix(".png")
    path = Path(picture)
    return path / (dst.stem + ".png") if many or path.is_dir() else path


def write_normals(inputs: Sequence[str | os.PathLike], output: str | os.PathLike,
                  options: PredictOptions | None = None, *,
                  model: Model | str | os.PathLike | None = None,
                  columns: Sequence[str] | None = None,
                  picture: str | os.PathLike | bool | None = None, progress: bool = False,
                  report: Callable[[str, dict[str, Any] | str], None] | None = None
                  ) -> FilesReport:
    """The file command: predicts the normals of many clouds with one model and writes each
    as input + normals (`io.save_cloud`: every field kept; atomic, so a failure leaves no
    file).

    Every path and choice is checked first (`io.plan_outputs`: inputs exist and are
    readable formats, outputs writable and never an input), then the model is loaded once,
    then each cloud is read, predicted, oriented and written in turn. The files of a folder
    that are not point clouds (by extension, or text with no row of coordinates:
    `io.not_a_cloud`) are skipped; a cloud that fails (unreadable, invalid, unwritable) is
    reported and the others go on.

    Several processes (`distributed.initialize` first; every process calls this with the
    same arguments): with at least as many clouds as processes, the clouds are shared out
    (`distributed.assign_files`, by size) and each process predicts and writes its own;
    otherwise each cloud is split over every process and process 0 writes it. `report` is
    process 0's and the returned report is every process's.

    Args:
      inputs: cloud files, or folders of them.
      output: the output file (one input) or folder; see `io.plan_outputs`.
      options: the prediction's choices (None: the defaults).
      model: a `Model`, a run-folder path, ``"default"`` or None for the shipped weights.
      columns: the name of every column of text/``.npy`` inputs (see `io.read_cloud`).
      picture: also draw each result (`plots.cloud_picture`): True beside the output, or a
        file (one cloud) or folder.
      progress: show a progress bar.
      report: called as each cloud is done: ``report("written", summary)``,
        ``report("skipped", (path, reason))`` or ``report("failed", (path, reason))``.
    Returns:
      a `FilesReport`.
    Raises:
      InputError: a bad path or choice (before any work). CheckpointError: no such model.
    """
    options = PredictOptions() if options is None else options
    result = FilesReport()
    files, folder_given = _expand(inputs, result)
    target = os.path.join(os.fspath(output), "") if folder_given else output
    jobs = io.plan_outputs(files, target)
    if columns is not None:
        columns = io.check_column_names(columns, source="--columns")
        other = next((src for src, _ in jobs
                      if src.suffix.lower() not in io.COLUMN_EXTENSIONS), None)
        if other is not None:
            raise InputError(f"--columns names the columns of text and .npy files, not of "
                             f"{other.suffix} files", path=other)
    main = distributed.is_main()
    if report is not None and main:
        for skipped in result.skipped:
            report("skipped", skipped)
    m = resolve_model(model)
    settings = options.inference(m.config.inference, m.config.model)
    here, processes = jax.process_index(), jax.process_count()
    split_files = processes > 1 and len(jobs) >= processes
    owners = (distributed.assign_files([os.path.getsize(src) for src, _ in jobs])
              if split_files else [here] * len(jobs))
    across = processes > 1 and not split_files
    outcomes: list[dict[str, Any] | str | None] = [None] * len(jobs)
    for j, (src, dst) in enumerate(jobs):
        if owners[j] != here:
            continue
        try:
            outcomes[j] = _one_cloud(m, src, dst, options, settings, columns=columns,
                                     picture=_picture_path(picture, dst, len(jobs) > 1),
                                     progress=progress and main, across_processes=across,
                                     write=main or split_files)
        except (JaxNormalsError, OSError) as exc:
            outcomes[j] = str(exc) if isinstance(exc, JaxNormalsError) else f"{src}: {exc}"
        if across and distributed.agree_max([isinstance(outcomes[j], str)])[0] and \
                not isinstance(outcomes[j], str):
            outcomes[j] = f"{src}: another process failed on it (process 0 reports why)"
        if report is not None and main and not split_files:
            _report(report, src, outcomes[j])
    if split_files:
        outcomes = _share_outcomes(outcomes)
        if report is not None and main:
            for (src, _), outcome in zip(jobs, outcomes, strict=True):
                _report(report, src, outcome)
    for (src, _), outcome in zip(jobs, outcomes, strict=True):
        if isinstance(outcome, str):
            result.failed.append((str(src), outcome))
        else:
            result.written.append(outcome)
    return result


def _report(report: Callable, src: Path, outcome: dict[str, Any] | str) -> None:
    if isinstance(outcome, str):
        report("failed", (str(src), outcome))
    else:
        report("written", outcome)


def _one_cloud(m: Model, src: Path, dst: Path, options: PredictOptions, settings, *,
               columns, picture: Path | None, progress: bool, across_processes: bool,
               write: bool) -> dict[str, Any]:
    """Reads, predicts, orients and (when `write`) writes one cloud; returns its summary."""
    # The file's normals are about to be replaced: NaN, zero or missing ones are no error.
    cloud = io.read_cloud(src, columns=columns, normals="replace")
    sensors = cloud.sensors
    if options.orient.kind is Orient.SENSOR and sensors is None:
        raise _no_sensor(src)  # before the prediction
    start = time.perf_counter()
    result = cloud_normals(m, cloud.points, options, progress=progress, name=src,
                           across_processes=across_processes)
    normals = result.normals
    if write:  # a process that does not write skips the orientation too
        normals = orient_normals(cloud.points, normals, options.orient,
                                 k=settings.orient_neighbours, sensors=sensors,
                                 sensor_index=cloud.sensor_index, name=src)
    seconds = time.perf_counter() - start
    drawn = None
    if write:
        io.save_cloud(dst, io.with_normals(cloud, normals), make_parents=True)
        if picture is not None:
            from jaxnormals import plots  # imports matplotlib: only when asked

            drawn = str(plots.cloud_picture(picture, cloud.points, normals,
                                            sources=result.sources,
                                            source_names=result.source_names))
    n = cloud.points.shape[0]
    mc = m.config.model
    return {"input": str(src), "output": str(dst), "points": n, "model": m.name,
            "scales": list(m.scales), "seconds": seconds,
            "neighbours": list(mc.neighbours) if mc.neighbourhood == "knn" else [],
            "points_per_second": n / seconds if seconds > 0 else float("inf"),
            "holes": io.holes(cloud), "holes_kept": dst.suffix.lower() in io.PCD_EXTENSIONS,
            "picture": drawn, "neighbourhood": result.summary}


def _share_outcomes(outcomes: list[dict[str, Any] | str | None]
                    ) -> list[dict[str, Any] | str]:
    """Every process's outcomes (summaries or failure messages) on every process, in job
    order."""
    mine = {j: o for j, o in enumerate(outcomes) if o is not None}
    raw = np.frombuffer(json.dumps(mine).encode(), np.uint8)
    parts = distributed.gather_rows(np.array([raw.size], np.int64))
    every = distributed.gather_rows(raw)
    shared: dict[int, dict[str, Any] | str] = {}
    for p, stop in enumerate(np.cumsum(parts)):
        piece = json.loads(every[stop - parts[p]:stop].tobytes())
        shared.update({int(j): o for j, o in piece.items()})
    return [shared[j] for j in range(len(outcomes))]
