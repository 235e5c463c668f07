"""The PCPNet benchmark layout: list-file names, noise and density suffixes, split loading."""

from __future__ import annotations

import os
from pathlib import Path

from jaxnormals.errors import InputError
from jaxnormals.io import PCPNetShape, read_pcpnet_cloud, read_shape_list

TRAINING_LIST = "trainingset_whitenoise.txt"
VALIDATION_LIST = "validationset_whitenoise.txt"
TEST_ALL_LIST = "testset_all.txt"

#: (category, list file) of the six test categories, in the benchmark's table order.
TEST_CATEGORIES: tuple[tuple[str, str], ...] = (
    ("No noise", "testset_no_noise.txt"),
    ("Low", "testset_low_noise.txt"),
    ("Med", "testset_med_noise.txt"),
    ("High", "testset_high_noise.txt"),
    ("Gradient", "testset_vardensity_gradient.txt"),
    ("Stripes", "testset_vardensity_striped.txt"),
)

#: (name suffix, Gaussian sigma as a fraction of the bounding-box diagonal) of the four noise
#: levels. The real dataset's suffixes read 1e-2/5e-2/1e-1 but the published sigmas are these.
NOISE_LEVELS: tuple[tuple[str, float], ...] = (
    ("", 0.0),
    ("_noise_white_1.00e-02", 0.00125),
    ("_noise_white_5.00e-02", 0.0065),
    ("_noise_white_1.00e-01", 0.012),
)
NOISE_SUFFIXES: tuple[str, ...] = tuple(s for s, _ in NOISE_LEVELS)

GRADIENT_SUFFIX = "_ddist_minmax"
STRIPES_SUFFIX = "_ddist_minmax_layers"
DENSITY_SUFFIXES: tuple[str, ...] = (GRADIENT_SUFFIX, STRIPES_SUFFIX)

#: The name suffix of each test category's clouds (same order as TEST_CATEGORIES).
CATEGORY_SUFFIXES: tuple[str, ...] = (*NOISE_SUFFIXES, *DENSITY_SUFFIXES)

#: Shape names in the benchmark carry this tag before the suffix, e.g. ``fandisk100k``.
SIZE_TAG = "100k"


def size_tag(num_points: int) -> str:
    """The size tag of a cloud of `num_points` points: 100000 -> "100k", 2500 -> "2.5k"."""
    if num_points >= 1000:
        return f"{num_points / 1000:g}k"
    return str(num_points)


def load_split(folder: str | os.PathLike, list_file: str, *, require_normals: bool = True,
               cache: bool = True) -> list[PCPNetShape]:
    """Loads every cloud named in one list file of a PCPNet-layout folder.

    Args:
      folder: the dataset folder (holding the list and the cloud files).
      list_file: the list's file name, e.g. ``TRAINING_LIST`` or ``"testset_low_noise.txt"``.
      require_normals: raise if a cloud has no ``.normals`` file.
      cache: reuse parsed-array caches (see ``read_pcpnet_cloud``).

    Returns:
      The PointClouds in list order (points (N, 3) float32, normals (N, 3) float32 unit, ...).

    Raises:
      InputError: a missing or empty list file, or a listed shape that is absent or malformed
        (the message names the list file and the shape).
    """
    list_path = Path(folder) / list_file
    names = read_shape_list(list_path, check_exists=True)
    clouds = []
    for name in names:
        try:
            clouds.append(read_pcpnet_cloud(folder, name, cache=cache,
                                            require_normals=require_normals))
        except InputError as exc:
            raise InputError(f"{exc.problem} (shape {name!r} listed in {list_path})",
                             path=exc.path, line=exc.line) from None
    return clouds


def categories_present(folder: str | os.PathLike) -> list[tuple[str, str]]:
    """The (category, list file) pairs of TEST_CATEGORIES whose list file exists in `folder`."""
    folder = Path(folder)
    return [(cat, lst) for cat, lst in TEST_CATEGORIES if (folder / lst).is_file()]
