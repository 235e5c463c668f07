"""Scene-like clouds in the PCPNet layout: rooms composed of meshes, at metre scale.

A room is a floor and four walls (a box of 3-8 m x 3-6 m, 2.4-3 m high, without a ceiling)
holding several meshes scaled to 0.3-1.6 m and set on the floor, sampled the way a static
scanner sees it: a sensor at 1.5 m height somewhere in the room, point density falling off
as ``min(1, (d0 / d)^2)`` with the distance d to the sensor (d0 = 1.5 m), so near surfaces
are dense and far walls sparse. Points are drawn by area and that fall-off only (no
occlusion). Ground-truth normals are the surfaces' face normals.

Noise: the four noise levels of the benchmark applied to a 1 m reference length (an
object's size in the room: sigma 0, 1.25, 6.5 and 12 mm), not to the room's diagonal, which
would bury every object in centimetres of noise.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import trimesh
from tqdm import tqdm

from jaxnormals.datasets import pcpnet
from jaxnormals.datasets.builtin import write_marker
from jaxnormals.datasets.meshes import load_mesh
from jaxnormals.errors import ConfigError
from jaxnormals.io import PCPNetShape, write_pcpnet_cloud, write_shape_list

#: Noise sigmas of the scene variants, metres (the benchmark's levels x 1 m).
NOISE_REFERENCE_LENGTH = 1.0
#: Distance (metres) within which the scanner density is full.
FALLOFF_DISTANCE = 1.5
SENSOR_HEIGHT = 1.5


def _room_surfaces(size: np.ndarray) -> trimesh.Trimesh:
    """A floor and four walls of an axis-aligned room [0, sx] x [0, sy] x [0, sz], as one
    mesh of ten triangles whose normals point into the room."""
    sx, sy, sz = size
    v = np.array([[0, 0, 0], [sx, 0, 0], [sx, sy, 0], [0, sy, 0],
                  [0, 0, sz], [sx, 0, sz], [sx, sy, sz], [0, sy, sz]], dtype=np.float64)
    faces = np.array([[0, 1, 2], [0, 2, 3],            # floor, normal +z
                      [0, 4, 5], [0, 5, 1],            # wall y = 0, normal +y
                      [1, 5, 6], [1, 6, 2],            # wall x = sx, normal -x
                      [2, 6, 7], [2, 7, 3],            # wall y = sy, normal -y
                      [3, 7, 4], [3, 4, 0]])           # wall x = 0, normal +x
    return trimesh.Trimesh(vertices=v, faces=faces, process=False)


def compose_room(meshes: Sequence[trimesh.Trimesh], rng: np.random.Generator, *,
                 objects: int = 6) -> tuple[trimesh.Trimesh, np.ndarray]:
    """One room with `objects` meshes (drawn from `meshes`, with replacement) on its floor.

    Args:
      meshes: meshes in load_mesh's unit box.
      rng: the generator.
      objects: how many to place.
    Returns:
      the scene as one Trimesh (metres) and the sensor position (3,).
    """
    size = np.array([rng.uniform(3, 8), rng.uniform(3, 6), rng.uniform(2.4, 3.0)])
    parts = [_room_surfaces(size)]
    for _ in range(objects):
        mesh = meshes[int(rng.integers(len(meshes)))].copy()
        rotation = trimesh.transformations.rotation_matrix(rng.uniform(0, 2 * np.pi), [0, 0, 1])
        if rng.random() < 0.5:  # meshes have no agreed up axis: try another side down
            axis = [1, 0, 0] if rng.random() < 0.5 else [0, 1, 0]
            rotation = rotation @ trimesh.transformations.rotation_matrix(np.pi / 2, axis)
        mesh.apply_transform(rotation)
        scale = rng.uniform(0.3, 1.6)
        mesh.apply_scale(scale / float(np.max(mesh.extents)))
        lo, hi = mesh.bounds
        room_xy = size[:2] - (hi - lo)[:2]
        shift = np.array([rng.uniform(0, max(room_xy[0], 1e-3)),
                          rng.uniform(0, max(room_xy[1], 1e-3)), 0.0]) - np.array(
                              [lo[0], lo[1], lo[2]])
        mesh.apply_translation(shift)
        parts.append(mesh)
    sensor = np.array([rng.uniform(0.2, 0.8) * size[0], rng.uniform(0.2, 0.8) * size[1],
                       SENSOR_HEIGHT])
    return trimesh.util.concatenate(parts), sensor


def scan(scene: trimesh.Trimesh, sensor: np.ndarray, num_points: int,
         rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Exactly `num_points` points of `scene` with the scanner's fall-off, and their normals.

    Returns:
      points (N, 3) float64 metres and unit face normals (N, 3) float64.
    """
    normals = np.asarray(scene.face_normals, dtype=np.float64)
    pts, nrm, have = [], [], 0
    draw = 4 * num_points
    while have < num_points:
        p, face = trimesh.sample.sample_surface(scene, draw, seed=rng)
        d = np.linalg.norm(p - sensor, axis=1)
        keep = rng.random(len(p)) < np.minimum(1.0, (FALLOFF_DISTANCE / np.maximum(d, 1e-6)) ** 2)
        pts.append(p[keep])
        nrm.append(normals[face[keep]])
        have += int(keep.sum())
        draw = 8 * (num_points - have) + 1024
    p, q = np.concatenate(pts), np.concatenate(nrm)
    order = rng.permutation(len(p))[:num_points]
    return p[order], q[order]


def write_scenes(mesh_paths: Sequence[str | Path], out_dir: str | Path, *, split: str,
                 count: int, seed: int = 0, num_points: int = 300_000, num_pidx: int = 5000,
                 objects: int = 6, progress: bool = True) -> Path:
    """Writes `count` rooms x 4 noise levels built from the given meshes, in the PCPNet layout.

    Clouds are named ``<split>room<i>_<n>k<noise suffix>`` (e.g.
    ``testroom0_300k_noise_white_1.00e-02``);
    the noise variants of a room share one clean scan and one ``.pidx``. The clouds are listed
    in the split's list file (training or validation list; for "test", ``testset_all.txt`` and
    the per-noise test lists).

    Args:
      mesh_paths: the meshes to furnish the rooms with (for a test split: held-back meshes).
      out_dir: destination folder (created).
      split: "train", "validation" or "test".
      count: rooms.
      seed: random seed.
      num_points: points per cloud.
      num_pidx: evaluated indices per cloud.
      objects: meshes per room.
      progress: show a tqdm bar.
    """
    if split not in ("train", "validation", "test"):
        raise ConfigError(f"split must be train, validation or test, got {split!r}")
    if count < 1 or num_points < 1 or objects < 0:
        raise ConfigError(f"count and num_points must be >= 1 and objects >= 0, got {count}, "
                          f"{num_points}, {objects}")
    paths = [Path(p) for p in mesh_paths]
    if objects and not paths:
        raise ConfigError("no meshes given to furnish the rooms")
    meshes = [load_mesh(p) for p in paths]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    tag = pcpnet.size_tag(num_points)
    names: dict[str, list[str]] = {suffix: [] for suffix, _ in pcpnet.NOISE_LEVELS}
    for i in tqdm(range(count), desc="rooms", disable=not progress):
        rng = np.random.default_rng([seed, i])
        scene, sensor = compose_room(meshes, rng, objects=objects)
        clean, normals = scan(scene, sensor, num_points, rng)
        pidx = np.sort(rng.choice(num_points, size=min(num_pidx, num_points), replace=False))
        for suffix, level in pcpnet.NOISE_LEVELS:
            sigma = level * NOISE_REFERENCE_LENGTH
            pts = clean + rng.standard_normal(clean.shape) * sigma if sigma else clean
            name = f"{split}room{i}_{tag}{suffix}"
            write_pcpnet_cloud(out, PCPNetShape(name, pts.astype(np.float32),
                                               normals.astype(np.float32), None, pidx))
            names[suffix].append(name)
    every = [n for suffix, _ in pcpnet.NOISE_LEVELS for n in names[suffix]]
    if split == "train":
        write_shape_list(out / pcpnet.TRAINING_LIST, every)
    elif split == "validation":
        write_shape_list(out / pcpnet.VALIDATION_LIST, every)
    else:
        for (_, list_file), (suffix, _) in zip(pcpnet.TEST_CATEGORIES, pcpnet.NOISE_LEVELS,
                                               strict=False):
            write_shape_list(out / list_file, names[suffix])
        write_shape_list(out / pcpnet.TEST_ALL_LIST, every)
    write_marker(out, {"kind": "scenes", "split": split, "seed": seed, "count": count,
                       "num_points": num_points, "objects": objects,
                       "meshes": sorted(p.stem for p in paths),
                       "seconds": round(time.perf_counter() - start, 2)})
    return out
