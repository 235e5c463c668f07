"""Shared fixtures: the compilation cache, tiny model configs and models, the built-in data,
synthetic clouds and patch batches.

Everything compiled or generated once serves the whole session: the tiny models are
session-scoped, and JAX's persistent compilation cache (see `pytest_configure`) lets each
`jax.jit` built afresh (one per `train_and_evaluate`, one per `nets.init`) and each child
process a test starts load the executables compiled before instead of compiling again.
"""

import contextlib
import dataclasses
import os
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

from jaxnormals.config import ModelConfig

CONFIGS = Path(__file__).resolve().parents[1] / "configs"

TINY_WIDTHS = dict(stn_point_widths=(16, 32), stn_fc_widths=(32,), point_widths_1=(16, 16),
                   point_widths_2=(32, 64), classifier_widths=(32, 16), head_widths=(32,),
                   gate_widths=(32,))

# The persistent compilation cache, for this process and (through the environment) for every
# child process a test starts. On CPU JAX caches only programs that took >= 1 s to compile
# by default; the tiny models' programs (and the op-by-op ones of un-jitted code) take less,
# so both thresholds are lifted. A cached executable is the one XLA compiled for the same
# program, options and machine: it changes no result, only when the compiling happens.
# JAX's own size limit is not used: its least-recently-used bookkeeping locks and stamps a
# file on every read (it needs `filelock`), which made a cold run twice as slow here; the
# folder is trimmed to CACHE_KEEP_BYTES instead, oldest first, when a session starts.
_CACHE_ENV = {"JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
              "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "-1"}
CACHE_LIMIT_BYTES = 2**30
CACHE_KEEP_BYTES = 2**29
_TEMPORARY_CACHE: list[str] = []


def trim_cache(folder: Path, limit: int = CACHE_LIMIT_BYTES, keep: int = CACHE_KEEP_BYTES):
    """Removes the least recently modified files of `folder` until at most `keep` bytes are
    left, when it holds more than `limit` bytes; returns the number of files removed."""
    files = []
    for f in folder.iterdir():
        with contextlib.suppress(OSError):  # a file another process removed meanwhile
            stat = f.stat()
            files.append((stat.st_mtime, stat.st_size, f))
    total = sum(size for _, size, _ in files)
    removed = 0
    if total <= limit:
        return removed
    for _, size, f in sorted(files):
        if total <= keep:
            break
        f.unlink(missing_ok=True)
        total -= size
        removed += 1
    return removed


def pytest_configure(config):
    """Points JAX_COMPILATION_CACHE_DIR at a cache (one the caller set is kept): pytest's
    own cache folder (``.pytest_cache/d/jax-compilation-cache``, reused by the next run)
    or, with ``-p no:cacheprovider``, a temporary folder removed at the end."""
    folder = os.environ.get("JAX_COMPILATION_CACHE_DIR")
    if not folder:
        cache = getattr(config, "cache", None)
        if cache is not None:
            folder = str(cache.mkdir("jax-compilation-cache"))
        else:
            folder = tempfile.mkdtemp(prefix="jaxnormals-tests-jax-cache-")
            _TEMPORARY_CACHE.append(folder)
    os.environ["JAX_COMPILATION_CACHE_DIR"] = folder
    if not hasattr(config, "workerinput"):  # the controller trims, not each xdist worker
        trim_cache(Path(folder))
    for key, value in _CACHE_ENV.items():
        os.environ.setdefault(key, value)
    if "jax" in sys.modules:  # imported already (by a plugin): its flags were read then
        import jax

        jax.config.update("jax_compilation_cache_dir", folder)
        jax.config.update("jax_persistent_cache_min_compile_time_secs",
                          float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))
        jax.config.update("jax_persistent_cache_min_entry_size_bytes",
                          int(os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"]))


def pytest_unconfigure(config):
    for folder in _TEMPORARY_CACHE:
        shutil.rmtree(folder, ignore_errors=True)


# --- tiny models ---------------------------------------------------------------------------


def tiny_model_config(**overrides) -> ModelConfig:
    """A model small enough to compile and train in seconds on a CPU."""
    return dataclasses.replace(ModelConfig(num_points=64, **TINY_WIDTHS), **overrides)


@pytest.fixture
def tiny_config():
    return tiny_model_config


@pytest.fixture(scope="session")
def tiny():
    """An untrained model of configs/tiny.py (one scale 0.05, K = 64)."""
    from jaxnormals.config import load_preset
    from jaxnormals.inference import random_model

    return random_model(load_preset(CONFIGS / "tiny.py"), seed=0)


@pytest.fixture(scope="session")
def tiny_knn(tiny):
    """`tiny` with knn patches of 48 neighbours (a patch depends on its centre alone)."""
    from jaxnormals.inference import Model

    mc = dataclasses.replace(tiny.config.model, neighbourhood="knn", neighbours=(48,))
    return Model(dataclasses.replace(tiny.config, model=mc), tiny.variables, "knn")


@pytest.fixture(scope="session")
def exported(tiny, tmp_path_factory):
    """`tiny` exported to a model folder (a Path)."""
    from jaxnormals.inference import export_model

    return export_model(tiny, tmp_path_factory.mktemp("model") / "tiny")


# Both flat-PCA tiers off (with the shared tier off too, as on tiny models: the network at
# every point), as ``inference.FIELD=VALUE`` settings.
NO_TIERS = ("inference.fast_variation=0.0", "inference.wide_variation=0.0")


def predict_with(model, points, query=None, *settings: str, progress: bool = False,
                 **options):
    """`inference.cloud_normals` at `query` (None: every point) with
    ``PredictOptions(settings=settings, **options)`` (settings: ``inference.FIELD=VALUE``);
    returns its `CloudNormals` (.normals, .sources, .summary)."""
    from jaxnormals.inference import cloud_normals
    from jaxnormals.options import PredictOptions

    return cloud_normals(model, points, PredictOptions(settings=settings, **options),
                         query_indices=query, progress=progress)


# --- data: the built-in benchmark, small -----------------------------------------------------


@pytest.fixture(scope="session")
def builtin_data(tmp_path_factory) -> Path:
    """The built-in dataset at 2,000 points per cloud and 100 evaluated indices (a folder).
    Shared: tests that change a list write their own folder (see `small_data`)."""
    from jaxnormals.datasets.builtin import generate_builtin

    return generate_builtin(tmp_path_factory.mktemp("builtin"), num_points=2000, num_pidx=100,
                            progress=False)


@pytest.fixture(scope="session")
def small_data(builtin_data, tmp_path_factory) -> Path:
    """`builtin_data`'s first 4 training shapes (train.txt) and first validation shape
    (val.txt), linked into a folder of their own: 8 steps per epoch of the tiny preset."""
    out = tmp_path_factory.mktemp("small")
    train = (builtin_data / "trainingset_whitenoise.txt").read_text().split()[:4]
    val = (builtin_data / "validationset_whitenoise.txt").read_text().split()[:1]
    for name in train + val:
        for ext in (".xyz", ".normals", ".pidx"):
            if (builtin_data / (name + ext)).exists():
                os.symlink(builtin_data / (name + ext), out / (name + ext))
    (out / "train.txt").write_text("\n".join(train) + "\n")
    (out / "val.txt").write_text("\n".join(val) + "\n")
    return out


# --- clouds and patches ----------------------------------------------------------------------


def unit_sphere(n: int, seed: int = 0, dtype=np.float32) -> np.ndarray:
    """(n, 3) points uniform on the unit sphere (each is its own outward normal): normalised
    Gaussian draws of ``default_rng(seed)``, computed in float64, returned as `dtype`."""
    p = np.random.default_rng(seed).normal(size=(n, 3))
    return (p / np.linalg.norm(p, axis=1, keepdims=True)).astype(dtype)


def plane_cloud(n: int, seed: int = 0) -> np.ndarray:
    """(n, 3) float64 points on a tilted noisy plane in the unit cube (noise 0.01)."""
    rng = np.random.default_rng(seed)
    uv = rng.uniform(-1, 1, (n, 2))
    return np.stack([uv[:, 0], uv[:, 1], 0.3 * uv[:, 0] - 0.2 * uv[:, 1]
                     + 0.01 * rng.normal(size=n)], axis=1)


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
