"""Turning triangle meshes (obj/ply/off/stl) into a PCPNet-layout dataset, and stray points.

Each mesh is normalised into a unit bounding box and sampled uniformly by area
(``trimesh.sample.sample_surface``); the ground-truth normals are the sampled faces' normals.
The noise and density variants and the list files are those of the built-in dataset.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np
import trimesh
from tqdm import tqdm

from jaxnormals.datasets import pcpnet
from jaxnormals.datasets.builtin import write_lists, write_marker, write_variants
from jaxnormals.datasets.merge import list_files
from jaxnormals.errors import ConfigError, InputError
from jaxnormals.io import (
    PCPNetShape,
    read_pcpnet_cloud,
    read_shape_list,
    write_pcpnet_cloud,
    write_shape_list,
)

MESH_EXTENSIONS = (".obj", ".ply", ".off", ".stl")
SPLITS = ("train", "validation", "test")

#: A split of the 33 meshes in shared/meshes/train/ (by file stem): the test set holds back
#: two CAD parts with sharp features and one organic shape; validation two of each (spot and
#: abc8 from the first 14, skull and angle_block from the 19 added later); the rest train.
DEFAULT_MESH_SPLIT: Mapping[str, str] = {
    "abc4_00000008": "train", "bunny": "train", "blub_fish": "train", "cheburashka": "train",
    "fandisk": "train", "homer": "train", "horse": "train", "idler_riser": "train",
    "plate_holes": "train",
    "boot": "train", "box": "train", "cat": "train", "console_table": "train",
    "counter": "train", "cycloidal": "train", "demosthenes": "train", "fixed_top": "train",
    "hammer": "train", "hand": "train", "human_man": "train", "koala": "train",
    "mountain": "train", "pins": "train", "round": "train", "sword": "train",
    "wingnut": "train",
    "spot": "validation", "abc8_00000007": "validation", "skull": "validation",
    "angle_block": "validation",
    "armadillo": "test", "featuretype": "test", "rocker_arm": "test",
}


def load_mesh(path: str | os.PathLike) -> trimesh.Trimesh:
    """Loads one mesh file as a single Trimesh, normalised to a unit bounding box (largest side
    1, centred at the origin).

    Raises:
      InputError: unsupported extension, unreadable file, or a mesh with no area.
    """
    path = Path(path)
    if path.suffix.lower() not in MESH_EXTENSIONS:
        raise InputError(f"unsupported mesh extension {path.suffix!r}; supported: "
                         f"{', '.join(MESH_EXTENSIONS)}", path=path)
    if not path.is_file():
        raise InputError("file not found", path=path)
    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types for malformed files
        raise InputError(f"cannot read mesh ({type(exc).__name__}: {exc})", path=path) from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0 or mesh.area <= 0:
        raise InputError("not a triangle mesh with positive area", path=path)
    if not np.isfinite(mesh.vertices).all():
        raise InputError("mesh has NaN or infinite vertices", path=path)
    lo, hi = mesh.bounds
    mesh = trimesh.Trimesh(vertices=(mesh.vertices - (lo + hi) / 2) / float((hi - lo).max()),
                           faces=mesh.faces, process=False)
    return mesh


def _draw_mesh(mesh: trimesh.Trimesh):
    normals = np.asarray(mesh.face_normals, dtype=np.float64)

    def draw(m: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        pts, face = trimesh.sample.sample_surface(mesh, m, seed=rng)
        return np.asarray(pts, np.float64), normals[face]

    return draw


def crop_mesh(mesh: trimesh.Trimesh, rng: np.random.Generator, *, size: float = 0.5,
              min_area_fraction: float = 0.05, tries: int = 50) -> trimesh.Trimesh:
    """A piece of `mesh` for training at finer relative detail: the faces whose centroids lie in
    an axis-aligned cube of side `size` (in `mesh`'s units; load_mesh's unit box) centred on an
    area-uniform random surface point. Once normalised like any cloud, the piece's features are
    about 1/size times larger relative to its bounding box (and to the patch radii).

    Raises:
      InputError: no cube out of `tries` keeps `min_area_fraction` of the mesh's area.
    """
    centroids = mesh.triangles_center
    for _ in range(tries):
        centre = trimesh.sample.sample_surface(mesh, 1, seed=rng)[0][0]
        keep = np.all(np.abs(centroids - centre) <= size / 2, axis=1)
        if mesh.area_faces[keep].sum() >= min_area_fraction * mesh.area:
            return trimesh.Trimesh(vertices=mesh.vertices, faces=mesh.faces[keep], process=False)
    raise InputError(f"no {size}-wide crop out of {tries} keeps {min_area_fraction:.0%} of the "
                     f"mesh's area (the mesh's faces are too large for cropping)")


def convert_meshes(mesh_paths: Iterable[str | os.PathLike], out_dir: str | os.PathLike, *,
                   split: Mapping[str, str] | None = None, seed: int = 0,
                   num_points: int = 100_000, num_pidx: int = 5000, crops: int = 0,
                   crop_size: float = 0.5, size_tag: str = pcpnet.SIZE_TAG,
                   progress: bool = True) -> Path:
    """Writes a PCPNet-layout dataset sampled from meshes.

    Each mesh ``<stem>.<ext>`` becomes clouds ``<stem>100k<suffix>``: the four noise levels for
    every split, plus the two density variants for test meshes; the list files follow PCPNet.
    With `crops`, each training mesh also gives that many pieces (crop_mesh), clouds
    ``<stem>_crop<i>100k<suffix>`` in the training list, each normalised as a whole cloud.

    Args:
      mesh_paths: obj/ply/off/stl files.
      out_dir: destination folder (created).
      split: {file stem: "train" | "validation" | "test"}; default DEFAULT_MESH_SPLIT. Every
        mesh must be assigned.
      seed: random seed (each mesh gets its own stream from its position and seed).
      num_points: points per cloud N.
      num_pidx: evaluated indices per cloud.
      crops: pieces per training mesh (0: none).
      crop_size: the pieces' cube side, as a fraction of the mesh's largest side.
      size_tag: the tag between a cloud's stem and its suffix (PCPNet's "100k"; see
        pcpnet.size_tag for other sizes).
      progress: show a tqdm bar.

    Returns:
      The output folder.

    Raises:
      ConfigError: a mesh without a split or a bad split name; InputError: a bad mesh file.
    """
    split = DEFAULT_MESH_SPLIT if split is None else split
    paths = [Path(p) for p in mesh_paths]
    if not paths:
        raise ConfigError("no mesh files given")
    stems = [p.stem for p in paths]
    if len(set(stems)) != len(stems):
        raise ConfigError(f"mesh file stems must be unique, got {stems}")
    for stem in stems:
        if split.get(stem) not in SPLITS:
            raise ConfigError(f"mesh {stem!r} has split {split.get(stem)!r}; give it one of "
                              f"{SPLITS} in `split`")
    if crops < 0 or not 0 < crop_size <= 1:
        raise ConfigError(f"crops must be >= 0 and crop_size in (0, 1], got {crops}, {crop_size}")
    if any(" " in s for s in stems):
        raise ConfigError(f"mesh file stems may not contain spaces: {stems}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    written: dict[str, list[dict[str, str]]] = {s: [] for s in SPLITS}
    for k, path in enumerate(tqdm(paths, desc="meshes", disable=not progress)):
        which = split[path.stem]
        rng = np.random.default_rng([seed, k])
        mesh = load_mesh(path)
        written[which].append(write_variants(
            out, path.stem + size_tag, _draw_mesh(mesh), rng,
            num_points=num_points, num_pidx=num_pidx, density=which == "test"))
        for i in range(crops if which == "train" else 0):
            try:
                piece = crop_mesh(mesh, np.random.default_rng([seed, k, 1 + i]), size=crop_size)
            except InputError as exc:
                raise InputError(exc.problem, path=path) from None
            written["train"].append(write_variants(
                out, f"{path.stem}_crop{i}{size_tag}", _draw_mesh(piece),
                np.random.default_rng([seed, k, 1 + i, 1]), num_points=num_points,
                num_pidx=num_pidx, density=False))
    write_lists(out, written["train"], written["validation"], written["test"])
    write_marker(out, {"kind": "meshes", "seed": seed, "num_points": num_points,
                       "num_pidx": num_pidx, "meshes": sorted(stems), "crops": crops,
                       "crop_size": crop_size,
                       "seconds": round(time.perf_counter() - start, 2)})
    return out


def far_points(points: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """(count, 3) float64 stray points 2-5 bounding-box diagonals from the centre of the
    (N, 3) `points`' box, in random directions (`add_strays`' rule)."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    direction = rng.standard_normal((count, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    return (lo + hi) / 2 + direction * rng.uniform(2, 5, (count, 1)) * np.linalg.norm(hi - lo)


def add_strays(source: str | os.PathLike, out_dir: str | os.PathLike, *, count: int = 20,
               seed: int = 0, list_file: str = pcpnet.TEST_ALL_LIST) -> Path:
    """Copies the clouds of a list with `count` far stray points appended to each.

    The strays lie at 2-5 bounding-box diagonals from the cloud's centre in random
    directions (`far_points`), with a placeholder normal (0, 0, 1); the ``.pidx`` is
    unchanged (strays are never evaluated), and every list file of `source` naming these
    clouds is copied, so a table of `out_dir` compares point for point with one of `source`.

    Raises:
      ConfigError: count < 1. InputError: a missing list or cloud.
    """
    if count < 1:
        raise ConfigError(f"count must be >= 1, got {count}")
    source, out = Path(source), Path(out_dir)
    names = read_shape_list(source / list_file, check_exists=True)
    out.mkdir(parents=True, exist_ok=True)
    for k, name in enumerate(names):
        cloud = read_pcpnet_cloud(source, name, require_normals=False)
        pts = cloud.points.astype(np.float64)
        far = far_points(pts, count, np.random.default_rng([seed, k]))
        normals = None if cloud.normals is None else np.concatenate(
            [cloud.normals, np.tile(np.float32([0, 0, 1]), (count, 1))])
        write_pcpnet_cloud(out, PCPNetShape(name, np.concatenate([pts, far]).astype(np.float32),
                                           normals, None, cloud.pidx))
    for lst in list_files():
        if (source / lst).is_file():
            kept = [n for n in read_shape_list(source / lst, allow_empty=True) if n in names]
            if kept:
                write_shape_list(out / lst, kept)
    write_marker(out, {"kind": "strays", "source": str(source.resolve()), "count": count,
                       "seed": seed})
    return out
