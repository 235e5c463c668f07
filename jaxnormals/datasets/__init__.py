"""Datasets in the PCPNet layout: the benchmark's conventions, the built-in analytic-shape
benchmark, the mesh converter and merging."""

from jaxnormals.datasets.builtin import MARKER, default_root, ensure_builtin, generate_builtin
from jaxnormals.datasets.merge import merge_datasets
from jaxnormals.datasets.meshes import DEFAULT_MESH_SPLIT, convert_meshes, load_mesh
from jaxnormals.datasets.pcpnet import (
    CATEGORY_SUFFIXES,
    DENSITY_SUFFIXES,
    GRADIENT_SUFFIX,
    NOISE_LEVELS,
    NOISE_SUFFIXES,
    SIZE_TAG,
    STRIPES_SUFFIX,
    TEST_ALL_LIST,
    TEST_CATEGORIES,
    TRAINING_LIST,
    VALIDATION_LIST,
    categories_present,
    load_split,
)
from jaxnormals.datasets.shapes import (
    SHAPES,
    TEST_SHAPES,
    TRAIN_SHAPES,
    VALIDATION_SHAPES,
    ShapeSpec,
    sample_shape,
)

__all__ = [
    "CATEGORY_SUFFIXES", "DEFAULT_MESH_SPLIT", "DENSITY_SUFFIXES", "GRADIENT_SUFFIX", "MARKER",
    "NOISE_LEVELS", "NOISE_SUFFIXES", "SHAPES", "SIZE_TAG", "STRIPES_SUFFIX", "TEST_ALL_LIST",
    "TEST_CATEGORIES", "TEST_SHAPES", "TRAINING_LIST", "TRAIN_SHAPES", "VALIDATION_LIST",
    "VALIDATION_SHAPES", "ShapeSpec", "categories_present", "convert_meshes", "default_root",
    "ensure_builtin", "generate_builtin", "load_mesh", "load_split", "merge_datasets",
    "sample_shape",
]
