"""Shared fixtures: tiny model configs and models, synthetic clouds and patch batches."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from jaxnormals.config import ModelConfig

CONFIGS = Path(__file__).resolve().parents[1] / "configs"

TINY_WIDTHS = dict(stn_point_widths=(16, 32), stn_fc_widths=(32,), point_widths_1=(16, 16),
                   point_widths_2=(32, 64), classifier_widths=(32, 16), head_widths=(32,),
                   gate_widths=(32,))


def tiny_model_config(**overrides) -> ModelConfig:
    """A model small enough to compile and train in seconds on a CPU."""
    return dataclasses.replace(ModelConfig(num_points=64, **TINY_WIDTHS), **overrides)


@pytest.fixture
def tiny_config():
    return tiny_model_config


def plane_patches(rng: np.random.Generator, batch: int, scales: int, points: int):
    """Patches of random tilted planes with slight noise, and their normals.

    Returns: patches (B, S, K, 3) float32 in the unit ball, normals (B, 3) float32.
    """
    normals = rng.normal(size=(batch, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    helper = np.where(np.abs(normals[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]])
    u = np.cross(normals, helper)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = np.cross(normals, u)
    ab = rng.uniform(-0.7, 0.7, size=(batch, scales, points, 2))
    patches = ab[..., :1] * u[:, None, None] + ab[..., 1:] * v[:, None, None]
    patches += 0.01 * rng.normal(size=patches.shape)
    return patches.astype(np.float32), normals.astype(np.float32)


@pytest.fixture(scope="module")
def tiny():
    """An untrained model of configs/tiny.py (one scale 0.05, K = 64)."""
    from jaxnormals.config import load_preset
    from jaxnormals.inference import random_model

    return random_model(load_preset(CONFIGS / "tiny.py"), seed=0)


@pytest.fixture(scope="module")
def tiny_knn(tiny):
    """`tiny` with knn patches of 48 neighbours (a patch depends on its centre alone)."""
    from jaxnormals.inference import Model

    mc = dataclasses.replace(tiny.config.model, neighbourhood="knn", neighbours=(48,))
    return Model(dataclasses.replace(tiny.config, model=mc), tiny.variables, "knn")


@pytest.fixture(scope="module")
def exported(tiny, tmp_path_factory):
    """`tiny` exported to a model folder (a Path)."""
    from jaxnormals.inference import export_model

    return export_model(tiny, tmp_path_factory.mktemp("model") / "tiny")


def unit_sphere(n: int, seed: int = 0) -> np.ndarray:
    """(n, 3) float32 points uniform on the unit sphere (each is its own outward normal)."""
    p = np.random.default_rng(seed).normal(size=(n, 3))
    return (p / np.linalg.norm(p, axis=1, keepdims=True)).astype(np.float32)
