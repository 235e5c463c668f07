"""The choices of a prediction, as one value: `PredictOptions`.

`estimate_normals(points, ...)` and ``jaxnormals predict`` take the same choices under the
same names, and both build one `PredictOptions`, checked once when it is made:

    neighbourhood   the patches: the model's rule, the K nearest points, or a ball of radius R
                    in the cloud's units (one value, as Open3D's KDTreeSearchParam): a
                    `Neighbourhood`, or "model", "knn:64", "radius:0.05"
    preset          speed against accuracy (`Preset`): exact (the network at every point),
                    balanced (the model's own settings), fast (the wide flat-PCA tier
                    too, one PCA frame, no neighbour filter)
    orient          none, consistent (MST propagation), a point (x, y, z) to face, or sensor
                    (each point toward its scan's sensor; files that record one)
    dtype           the network's compute dtype (None: the model's inference.dtype)
    batch_size      patches per network call on each device
    seed            seed of the random patch subsets
    settings        expert settings, ``inference.FIELD=VALUE`` (config.InferenceConfig)

`PredictOptions.inference(model_config)` resolves them into the one `InferenceConfig` the
prediction stages read. Importing this module does not import JAX.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from jaxnormals import config as config_lib
from jaxnormals.config import INFERENCE_DTYPES, InferenceConfig
from jaxnormals.errors import ConfigError, InputError

__all__ = ["DEFAULT_BATCH_SIZE", "FAST_WIDE_VARIATION", "Neighbourhood", "Orient", "Orientation",
           "PredictOptions", "Preset", "Rule"]

# Patches per network call (sampled together by the background thread).
DEFAULT_BATCH_SIZE = 64
# The wide tier's threshold that the fast preset turns on when the model ships it off (the
# value docs/NEIGHBOURHOODS.md describes for noisy dense scans).
FAST_WIDE_VARIATION = 0.016


class Rule(enum.Enum):
    """How a patch is cut around its centre."""

    MODEL = "model"    # the model's own rule (its bbox scales, or its knn counts)
    KNN = "knn"        # the K nearest points (the other scales keep their ratio)
    RADIUS = "radius"  # a ball of radius R in the cloud's units (the others keep their ratio)


@dataclasses.dataclass(frozen=True)
class Neighbourhood:
    """The neighbourhood of the first (smallest) scale: one rule and its value.

    Attributes:
      rule: a `Rule`.
      value: K (an integer >= 3) for KNN, R (a finite number > 0, the cloud's units) for
        RADIUS, None for MODEL.
    """

    rule: Rule = Rule.MODEL
    value: int | float | None = None

    def __post_init__(self):
        rule = self.rule if isinstance(self.rule, Rule) else _enum(Rule, self.rule,
                                                                      "neighbourhood rule")
        object.__setattr__(self, "rule", rule)
        value = self.value
        if rule is Rule.MODEL:
            if value is not None:
                raise InputError(f"the model's neighbourhood takes no value, got {value!r}")
        elif rule is Rule.KNN:
            if (isinstance(value, bool) or not isinstance(value, int | np.integer)
                    or value < 3):
                raise InputError(f"neighbourhood knn:K needs an integer K >= 3 (a plane needs "
                                 f"3 points), got {value!r}")
            object.__setattr__(self, "value", int(value))
        else:
            if (isinstance(value, bool) or not isinstance(value, int | float | np.number)
                    or not 0 < float(value) < math.inf):
                raise InputError(f"neighbourhood radius:R needs a finite R > 0 (the cloud's "
                                 f"units), got {value!r}")
            object.__setattr__(self, "value", float(value))

    @classmethod
    def parse(cls, text: Any) -> Neighbourhood:
        """A `Neighbourhood` from itself, or from "model", "knn:K" or "radius:R"
        (``=`` works as well as ``:``)."""
        if isinstance(text, Neighbourhood):
            return text
        if text is None:
            return cls()
        if not isinstance(text, str):
            raise InputError(f"neighbourhood must be 'model', 'knn:K' or 'radius:R' (or a "
                             f"Neighbourhood), got {text!r}")
        head, sep, tail = text.strip().replace("=", ":").partition(":")
        rule = _enum(Rule, head.strip(), "neighbourhood rule")
        if rule is Rule.MODEL:
            if sep:
                raise InputError(f"neighbourhood 'model' takes no value, got {text!r}")
            return cls()
        try:
            value = int(tail) if rule is Rule.KNN else float(tail)
        except ValueError:
            raise InputError(f"neighbourhood {text!r}: expected {rule.value}:"
                             f"{'K (an integer)' if rule is Rule.KNN else 'R (a number)'}"
                             ) from None
        return cls(rule, value)

    def __str__(self) -> str:
        if self.rule is Rule.MODEL:
            return "model"
        return f"{self.rule.value}:{self.value:g}"

    @property
    def radius(self) -> float | None:
        """The first scale's radius (RADIUS), else None."""
        return float(self.value) if self.rule is Rule.RADIUS else None

    @property
    def neighbours(self) -> int | None:
        """The first scale's neighbour count (KNN), else None."""
        return int(self.value) if self.rule is Rule.KNN else None


class Preset(enum.Enum):
    """Speed against accuracy: which of the model's classical stages run."""

    EXACT = "exact"        # the network at every point
    BALANCED = "balanced"  # the model's inference settings (flat PCA, the shared tier)
    FAST = "fast"          # balanced, the wide flat-PCA tier on, one PCA frame, no filter,
    #                        no denoised view


class Orient(enum.Enum):
    """How the signs of the normals are chosen."""

    NONE = "none"              # as predicted (the network's normals have no sign)
    CONSISTENT = "consistent"  # MST propagation: consistent, outward on closed surfaces
    TOWARDS = "towards"        # every normal faces one point
    SENSOR = "sensor"          # every normal faces the sensor of its point's scan


@dataclasses.dataclass(frozen=True)
class Orientation:
    """An orientation and its point.

    Attributes:
      kind: an `Orient`.
      point: (3,) the point faced, for TOWARDS only.
    """

    kind: Orient = Orient.NONE
    point: tuple[float, float, float] | None = None

    def __post_init__(self):
        kind = self.kind if isinstance(self.kind, Orient) else _enum(Orient, self.kind,
                                                                        "orientation")
        object.__setattr__(self, "kind", kind)
        if kind is Orient.TOWARDS:
            try:
                point = np.asarray(self.point, dtype=np.float64).reshape(-1)
            except (TypeError, ValueError):
                point = np.zeros(0)
            if point.shape != (3,) or not np.isfinite(point).all():
                raise InputError(f"orient: a point to face must be 3 finite numbers x, y, z, "
                                 f"got {self.point!r}")
            object.__setattr__(self, "point", tuple(float(c) for c in point))
        elif self.point is not None:
            raise InputError(f"orient {kind.value!r} takes no point, got {self.point!r}")

    @classmethod
    def parse(cls, value: Any) -> Orientation:
        """An `Orientation` from itself, an `Orient`, a name ("none", "consistent",
        "sensor"), "x,y,z" or 3 numbers (a point to face), or a bool (True: consistent)."""
        if isinstance(value, Orientation):
            return value
        if value is None or value is False:
            return cls()
        if value is True:
            return cls(Orient.CONSISTENT)
        if isinstance(value, Orient):
            return cls(value)
        if isinstance(value, str):
            text = value.strip()
            if "," not in text:
                return cls(_enum(Orient, text, "orientation"))
            try:
                value = [float(part) for part in text.split(",")]
            except ValueError:
                raise InputError(f"orient: expected none, consistent, sensor or x,y,z, got "
                                 f"{text!r}") from None
        return cls(Orient.TOWARDS, value)

    def __str__(self) -> str:
        if self.kind is Orient.TOWARDS:
            return ",".join(f"{c:g}" for c in self.point)
        return self.kind.value


@dataclasses.dataclass(frozen=True)
class PredictOptions:
    """Every choice of a prediction, checked when made (strings are accepted for the enums,
    see `Neighbourhood.parse` and `Orientation.parse`).

    Attributes:
      neighbourhood: a `Neighbourhood`.
      preset: a `Preset`.
      orient: an `Orientation`.
      dtype: the network's compute dtype, one of config.INFERENCE_DTYPES, or None for the
        model's ``inference.dtype``.
      batch_size: patches per network call on each device (>= 1; does not change the
        result).
      seed: seed of the random patch subsets (>= 0).
      settings: expert settings, ``inference.FIELD=VALUE`` strings (config.InferenceConfig),
        applied after the preset.
    Raises:
      InputError: the first choice out of its range, named.
    """

    neighbourhood: Neighbourhood = Neighbourhood()
    preset: Preset = Preset.BALANCED
    orient: Orientation = Orientation()
    dtype: str | None = None
    batch_size: int = DEFAULT_BATCH_SIZE
    seed: int = 0
    settings: tuple[str, ...] = ()

    def __post_init__(self):
        object.__setattr__(self, "neighbourhood", Neighbourhood.parse(self.neighbourhood))
        preset = self.preset if isinstance(self.preset, Preset) else _enum(
            Preset, self.preset, "preset")
        object.__setattr__(self, "preset", preset)
        object.__setattr__(self, "orient", Orientation.parse(self.orient))
        if self.dtype is not None and self.dtype not in INFERENCE_DTYPES:
            raise InputError(f"dtype must be one of {INFERENCE_DTYPES}, got {self.dtype!r}")
        for what, least in (("batch_size", 1), ("seed", 0)):
            value = getattr(self, what)
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or \
                    value < least:
                raise InputError(f"{what} must be an integer >= {least}, got {value!r}")
            object.__setattr__(self, what, int(value))
        settings = (self.settings,) if isinstance(self.settings, str) else tuple(self.settings)
        object.__setattr__(self, "settings", settings)
        self.inference(InferenceConfig())  # the settings' names and values, checked now

    def inference(self, model: InferenceConfig,
                  model_config: config_lib.ModelConfig | None = None) -> InferenceConfig:
        """The inference settings the prediction stages read: the model's, changed by the
        preset, then by `settings`, then by `dtype`.

        Args:
          model: the model's ``config.inference``.
          model_config: the model's ``config.model``, to check that the settings fit it
            (config.check_inference_fits); None skips that check.
        Raises:
          InputError: a setting that names no field of InferenceConfig, a value out of
            its range (config.validate_inference), or one the model cannot serve.
        """
        if self.preset is Preset.EXACT:
            resolved = dataclasses.replace(model, fast_variation=0.0, wide_variation=0.0,
                                           share_angle=0.0)
        elif self.preset is Preset.FAST:
            resolved = dataclasses.replace(
                model, filter_neighbours=0, frame_flips=1, denoise_neighbours=0,
                wide_variation=model.wide_variation
                if model.wide_variation > 0 else FAST_WIDE_VARIATION)
        else:
            resolved = model
        try:
            for assignment in self.settings:
                key, sep, raw = assignment.partition("=")
                section, _, field = key.strip().partition(".")
                if not sep or section != "inference" or not field:
                    raise InputError(f"--set {assignment!r}: expected inference.FIELD=VALUE "
                                     f"(fields: {', '.join(_inference_fields())})")
                resolved = config_lib.replace_path(resolved, field, raw.strip())
            if self.dtype is not None:
                resolved = dataclasses.replace(resolved, dtype=self.dtype)
            config_lib.validate_inference(resolved)
            if model_config is not None:
                config_lib.check_inference_fits(resolved, model_config)
            return resolved
        except ConfigError as exc:
            raise InputError(f"--set: {exc}") from None

    def replace(self, **changes: Any) -> PredictOptions:
        """A copy with some choices changed (checked again)."""
        return dataclasses.replace(self, **changes)


def _inference_fields() -> list[str]:
    return [f.name for f in dataclasses.fields(InferenceConfig)]


def _enum(cls: type[enum.Enum], value: Any, what: str):
    """`cls` member of value `value` (case-insensitive), or InputError naming the choices."""
    names = [m.value for m in cls]
    text = value.value if isinstance(value, enum.Enum) else str(value).strip().lower()
    if text not in names:
        raise InputError(f"{what} must be one of {', '.join(names)}, got {value!r}")
    return cls(text)


def options_from(*, neighbourhood: Any = None, preset: Any = Preset.BALANCED,
                 orient: Any = None, dtype: str | None = None,
                 batch_size: int = DEFAULT_BATCH_SIZE, seed: int = 0,
                 settings: Sequence[str] = ()) -> PredictOptions:
    """`PredictOptions` from the keyword arguments `estimate_normals` takes (same names)."""
    return PredictOptions(neighbourhood=neighbourhood, preset=preset, orient=orient,
                          dtype=dtype, batch_size=batch_size, seed=seed,
                          settings=tuple(settings))
