"""The built-in benchmark: analytic shapes written in the PCPNet layout.

Training and validation shapes get the four noise levels; test shapes get the four noise
levels and the two variable-density versions; the list files carry PCPNet's names. The same
variant writer serves the mesh converter (``jaxnormals.datasets.meshes``).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
from tqdm import tqdm

from jaxnormals.datasets import pcpnet
from jaxnormals.datasets.shapes import TEST_SHAPES, TRAIN_SHAPES, VALIDATION_SHAPES, sample_shape
from jaxnormals.errors import ConfigError
from jaxnormals.io import PCPNetShape, write_pcpnet_cloud, write_shape_list

#: Name of the completion marker written last into a finished dataset folder.
MARKER = ".jaxnormals-dataset.json"
BUILTIN_VERSION = 1
#: (sampling factor, keep-probability floor) of the density gradient along x.
GRADIENT_OVERSAMPLE = 5
GRADIENT_MIN_KEEP = 0.05
#: Stripes along y: number of bands over the extent, keep probability of the sparse bands.
STRIPE_BANDS = 10
STRIPE_SPARSE_KEEP = 0.1

#: draw(m, rng) -> (points (m, 3), unit normals (m, 3)), area-uniform on a clean surface.
Draw = Callable[[int, np.random.Generator], tuple[np.ndarray, np.ndarray]]


def _normaliser(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre and scale that map the bounding box of (N, 3) points into [-0.5, 0.5]³."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    return (lo + hi) / 2, float((hi - lo).max())


def _subsample_by(draw: Draw, rng: np.random.Generator, n: int,
                  keep_prob: Callable[[np.ndarray], np.ndarray], oversample: int
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Exactly n samples with density proportional to keep_prob(points) x area."""
    pts, nrm, have = [], [], 0
    m = oversample * n
    while have < n:
        p, q = draw(m, rng)
        keep = rng.random(len(p)) < keep_prob(p)
        pts.append(p[keep])
        nrm.append(q[keep])
        have += int(keep.sum())
        m = 2 * (n - have) * oversample + 64
    p, q = np.concatenate(pts), np.concatenate(nrm)
    order = rng.permutation(len(p))[:n]
    return p[order], q[order]


def write_variants(out: Path, base: str, draw: Draw, rng: np.random.Generator, *,
                   num_points: int, num_pidx: int, density: bool) -> dict[str, str]:
    """Writes the noise variants (and, if `density`, the two density variants) of one surface.

    The clean surface is normalised into a unit bounding box (max side 1, centred at 0);
    noise is Gaussian with sigma = level x the clean cloud's bounding-box diagonal, the
    normals staying those of the clean surface. Noise variants share one clean sample and one
    ``.pidx``; density variants are fresh samples with their own ``.pidx``.

    Args:
      out: destination folder.
      base: the shape name with its size tag, e.g. ``sphere100k``.
      draw: area-uniform sampler of the raw surface.
      rng: numpy Generator (consumed).
      num_points: points per cloud N.
      num_pidx: evaluated indices per cloud M (clamped to N).
      density: also write ``_ddist_minmax`` and ``_ddist_minmax_layers``.

    Returns:
      {suffix: cloud name} of what was written.
    """
    clean, normals = draw(num_points, rng)
    centre, scale = _normaliser(clean)

    def normalised(m: int, g: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        p, q = draw(m, g)
        return (p - centre) / scale, q

    clean = (clean - centre) / scale
    diag = float(np.linalg.norm(clean.max(axis=0) - clean.min(axis=0)))
    m = min(num_pidx, num_points)
    pidx = np.sort(rng.choice(num_points, size=m, replace=False))
    names = {}
    for suffix, level in pcpnet.NOISE_LEVELS:
        pts = clean if level == 0 else clean + rng.standard_normal(clean.shape) * level * diag
        names[suffix] = base + suffix
        write_pcpnet_cloud(out, PCPNetShape(base + suffix, pts.astype(np.float32),
                                           normals.astype(np.float32), None, pidx))
    if density:
        lo, hi = clean.min(axis=0), clean.max(axis=0)
        span = np.maximum(hi - lo, 1e-12)

        def gradient(p: np.ndarray) -> np.ndarray:
            t = np.clip((p[:, 0] - lo[0]) / span[0], 0, 1)
            return GRADIENT_MIN_KEEP + (1 - GRADIENT_MIN_KEEP) * t

        def stripes(p: np.ndarray) -> np.ndarray:
            band = np.floor(np.clip((p[:, 1] - lo[1]) / span[1], 0, 1 - 1e-9) * STRIPE_BANDS)
            return np.where(band % 2 == 0, 1.0, STRIPE_SPARSE_KEEP)

        for suffix, prob in ((pcpnet.GRADIENT_SUFFIX, gradient), (pcpnet.STRIPES_SUFFIX, stripes)):
            pts, nrm = _subsample_by(normalised, rng, num_points, prob, GRADIENT_OVERSAMPLE)
            idx = np.sort(rng.choice(num_points, size=m, replace=False))
            names[suffix] = base + suffix
            write_pcpnet_cloud(out, PCPNetShape(base + suffix, pts.astype(np.float32),
                                               nrm.astype(np.float32), None, idx))
    return names


def write_lists(out: Path, train: Sequence[dict[str, str]], validation: Sequence[dict[str, str]],
                test: Sequence[dict[str, str]]) -> None:
    """Writes PCPNet's list files from the {suffix: name} maps of each split's shapes."""
    write_shape_list(out / pcpnet.TRAINING_LIST, [n for v in train for n in v.values()])
    write_shape_list(out / pcpnet.VALIDATION_LIST, [n for v in validation for n in v.values()])
    every = []
    for (_, list_file), suffix in zip(pcpnet.TEST_CATEGORIES, pcpnet.CATEGORY_SUFFIXES,
                                      strict=True):
        names = [v[suffix] for v in test if suffix in v]
        every += names
        write_shape_list(out / list_file, names)
    write_shape_list(out / pcpnet.TEST_ALL_LIST, every)


def write_marker(out: Path, info: dict) -> None:
    """Writes the completion marker (JSON of the generation parameters) last."""
    (out / MARKER).write_text(json.dumps(info, indent=1, sort_keys=True) + "\n")


def generate_builtin(root: str | os.PathLike, *, seed: int = 0, num_points: int = 100_000,
                     num_pidx: int = 5000, progress: bool = True) -> Path:
    """Writes the built-in PCPNet-layout dataset of analytic shapes into `root`.

    8 training and 3 validation shapes x 4 noise levels, 8 test shapes x (4 noise levels +
    2 density variants): 92 clouds named ``<shape>100k<suffix>``, each of exactly `num_points`
    points with a ``.pidx`` of `num_pidx` indices, plus every list file. Deterministic from
    `seed` (each shape has its own stream, so shapes do not depend on each other).

    Args:
      root: destination folder (created; existing files of the same names are replaced).
      seed: base random seed.
      num_points: points per cloud.
      num_pidx: evaluated indices per cloud.
      progress: show a tqdm bar.

    Returns:
      The folder path.
    """
    if num_points < 1 or num_pidx < 1:
        raise ConfigError(f"num_points and num_pidx must be >= 1, got {num_points}, {num_pidx}")
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    order = [*TRAIN_SHAPES, *VALIDATION_SHAPES, *TEST_SHAPES]
    written: dict[str, dict[str, str]] = {}
    for k, shape in enumerate(tqdm(order, desc="built-in shapes", disable=not progress)):
        rng = np.random.default_rng([seed, k])
        written[shape] = write_variants(
            root, shape + pcpnet.SIZE_TAG,
            lambda m, g, s=shape: sample_shape(s, m, g), rng,
            num_points=num_points, num_pidx=num_pidx, density=shape in TEST_SHAPES)
    write_lists(root, [written[s] for s in TRAIN_SHAPES], [written[s] for s in VALIDATION_SHAPES],
                [written[s] for s in TEST_SHAPES])
    write_marker(root, {"kind": "builtin", "version": BUILTIN_VERSION, "seed": seed,
                        "num_points": num_points, "num_pidx": num_pidx,
                        "seconds": round(time.perf_counter() - start, 2)})
    return root


def default_root() -> Path:
    """``$JAXNORMALS_DATA`` if set, else ``~/.cache/jaxnormals/builtin-v1``."""
    env = os.environ.get("JAXNORMALS_DATA")
    if env:
        return Path(env)
    return Path.home() / ".cache" / "jaxnormals" / f"builtin-v{BUILTIN_VERSION}"


def ensure_builtin(root: str | os.PathLike | None = None, *, seed: int = 0,
                   num_points: int = 100_000, num_pidx: int = 5000,
                   progress: bool = True) -> Path:
    """Returns a complete built-in dataset folder, generating it first if needed.

    Generation goes to a temporary sibling folder that is renamed into place only when
    finished, so an interrupted run never leaves a half dataset that looks complete.

    Args:
      root: the dataset folder; default ``default_root()``.
      seed, num_points, num_pidx, progress: as for ``generate_builtin``.

    Returns:
      The folder path.

    Raises:
      ConfigError: `root` holds a complete dataset made with other parameters, or is a
        non-empty folder that is not a finished dataset.
    """
    root = Path(root) if root is not None else default_root()
    wanted = {"kind": "builtin", "version": BUILTIN_VERSION, "seed": seed,
              "num_points": num_points, "num_pidx": num_pidx}

    def finished() -> bool:
        marker = root / MARKER
        if not marker.is_file():
            return False
        try:
            info = json.loads(marker.read_text())
        except (OSError, ValueError):
            info = {}
        have = {k: info.get(k) for k in wanted}
        if have != wanted:
            raise ConfigError(f"{root} holds a dataset made with {have}, not {wanted}; "
                              "pass another root or remove that folder")
        return True

    if finished():
        return root
    if root.exists() and any(root.iterdir()):
        raise ConfigError(f"{root} exists but is not a finished built-in dataset (no {MARKER}); "
                          "remove it or pass another root")
    root.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{root.name}.partial-", dir=root.parent))
    try:
        generate_builtin(tmp, seed=seed, num_points=num_points, num_pidx=num_pidx,
                         progress=progress)
        if root.exists():
            root.rmdir()
        os.rename(tmp, root)
    except OSError:
        shutil.rmtree(tmp, ignore_errors=True)
        if finished():  # another process finished first
            return root
        raise
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return root
