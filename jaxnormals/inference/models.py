"""A trained model and its life: load, export, the shipped weights, averages, other radii.

    model = load_model("runs/cpu-0.05")        # a run folder or an exported model folder
    model = resolve_model(None)                 # the shipped weights (load_default_model)
    export_model(average_models([a, b]), "runs/soup")
    sampler = model.sampler(points, normals)    # the model's PatchSampler of a cloud
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from importlib import resources
from pathlib import Path
from typing import Any

import jax
import numpy as np

from jaxnormals import checkpoints, nets
from jaxnormals.config import Config, same_parameters, validate
from jaxnormals.errors import CheckpointError, InputError
from jaxnormals.sampling import PatchSampler


@dataclasses.dataclass(frozen=True)
class Model:
    """A model ready to use: its resolved config and its variables pytree."""

    config: Config
    variables: dict[str, Any]
    name: str = "model"

    @property
    def scales(self) -> tuple[float, ...]:
        return self.config.model.scales

    def sampler(self, points: np.ndarray, normals: np.ndarray | None = None, *,
                radius: float | None = None, neighbours: int | None = None,
                name: str | os.PathLike | None = None, checked: bool = False) -> PatchSampler:
        """This model's `PatchSampler` of a cloud: its scales, K, LPFC thresholds and
        neighbourhood rule, or the rule that `radius` or `neighbours` give the first scale
        (see `PatchSampler.for_model`). With `checked`, `points` and `normals` are already
        those returned by `checks.check_cloud` and are not checked again."""
        return PatchSampler.for_model(self.config, points, normals, radius=radius,
                                      neighbours=neighbours, name=name, checked=checked)


def random_model(config: Config, *, seed: int = 0, name: str = "random") -> Model:
    """An untrained model (for tests and benchmarks)."""
    return Model(config, nets.init(jax.random.key(seed), config.model), name)


def at_radii(model: Model, scales: Sequence[float]) -> Model:
    """The same networks run at other patch radii, a diagnostic: patches are in radius units,
    so subnetwork s can run at any radius; which radii suit a trained model can be measured
    (``evaluate.py --radii``) and then trained at (``train.py --init-from``).

    Args:
      model: a loaded model.
      scales: one radius per subnetwork, as fractions of the bounding-box diagonal.
    Returns:
      A Model with the same variables, config.model.scales replaced, named ``name@r1,r2``.
    Raises:
      InputError: not one radius per subnetwork.
      ConfigError: radii that `config.validate` refuses (outside (0, 1), duplicates).
    """
    radii = tuple(float(s) for s in scales)
    if len(radii) != len(model.scales):
        raise InputError(f"model {model.name!r} has {len(model.scales)} scales "
                         f"{model.scales}; got {len(radii)} radii {radii}")
    config = validate(dataclasses.replace(
        model.config, model=dataclasses.replace(model.config.model, scales=radii)))
    return Model(config, model.variables, f"{model.name}@{','.join(f'{r:g}' for r in radii)}")


def average_models(models: Sequence[Model], *, name: str = "average") -> Model:
    """The uniform weight average of models of one architecture (a "model soup",
    Wortsman et al. 2022): every parameter and BatchNorm statistic is the mean of the
    models' values.

    Meant for models fine-tuned from one another (one lineage, so one loss basin); the
    average of unrelated models is a valid model that predicts badly. The config is the
    last model's.

    Args:
      models: one or more models whose configs describe the same parameters and patch
        radii (`config.same_parameters`).
      name: the result's name.
    Raises:
      InputError: no models, or models of other architectures or radii.
    """
    models = list(models)
    if not models:
        raise InputError("average_models needs at least one model")
    last = models[-1]
    for m in models[:-1]:
        if not same_parameters(m.config.model, last.config.model):  # radii included
            raise InputError(f"cannot average model {m.name!r} with {last.name!r}: their "
                             "architectures or patch radii differ")

    def mean(*leaves):
        total = sum(np.asarray(leaf, np.float64) for leaf in leaves)
        return (total / len(leaves)).astype(np.asarray(leaves[0]).dtype)

    return Model(last.config, jax.tree.map(mean, *[m.variables for m in models]), name)


def load_model(path: str | os.PathLike, *, which: str = "best") -> Model:
    """Loads a run folder written by training (or an exported model folder).

    Args:
      path: the folder holding ``config.json`` and ``checkpoints/``.
      which: "best" (lowest validation RMSE; falls back to "last") or "last".
    Raises:
      CheckpointError: the folder is missing, incomplete or from another model version.
    """
    config = checkpoints.read_run_config(path)
    like = jax.eval_shape(lambda: nets.init(jax.random.key(0), config.model))
    variables, _ = checkpoints.restore_variables(path, like, which=which)
    return Model(config, variables, os.path.basename(os.path.normpath(path)))


def export_model(model: Model, out_dir: str | os.PathLike) -> Path:
    """Writes a model folder that `load_model` reads: config.json, model_info.json and
    the variables only (no optimizer state) as checkpoint step 0 under checkpoints/best.

    Args:
      model: the model to export.
      out_dir: the destination folder (created; an earlier export there is replaced).
    Returns:
      the folder, as a Path.
    """
    out = Path(out_dir)
    checkpoints.write_run_header(out, model.config)
    mgr = checkpoints.manager(checkpoints.RunPaths(out).best, max_to_keep=1)
    checkpoints.save(mgr, 0, {"variables": model.variables}, {"exported": True})
    mgr.close()
    return out


def default_model_path() -> Path:
    """The folder of the shipped weights: ``jaxnormals/weights/default`` (may be absent)."""
    return Path(str(resources.files("jaxnormals"))) / "weights" / "default"


def load_default_model() -> Model:
    """Loads the shipped model.

    Raises:
      CheckpointError: this install has no shipped weights.
    """
    path = default_model_path()
    if not (path / checkpoints.CONFIG_FILE).is_file():
        raise CheckpointError(f"no shipped weights in this install (looked in {path}); "
                              f"pass --ckpt RUN (a run folder written by train.py)")
    return dataclasses.replace(load_model(path), name="default")


# The model name of the shipped weights, in every command (--ckpt, --init-from).
DEFAULT_MODEL = "default"


def resolve_model(model: Model | str | os.PathLike | None) -> Model:
    """A `Model` from a Model, a run-folder path, or ``"default"``/None (the shipped weights;
    a folder named default is ``./default``)."""
    if model is None or (isinstance(model, str) and model == DEFAULT_MODEL):
        return load_default_model()
    if isinstance(model, Model):
        return model
    if isinstance(model, str | os.PathLike):
        return load_model(model)
    raise TypeError(f"model must be a Model, a run-folder path or None, got {type(model)}")
