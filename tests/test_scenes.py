"""Scene-like clouds and the stray-point copies of the dataset tools."""

import numpy as np
import pytest
import trimesh

from jaxnormals.datasets import pcpnet
from jaxnormals.datasets.__main__ import main as cli_main
from jaxnormals.datasets.meshes import add_strays
from jaxnormals.datasets.scenes import FALLOFF_DISTANCE, compose_room, scan, write_scenes
from jaxnormals.errors import ConfigError
from jaxnormals.io import PCPNetShape, read_pcpnet_cloud, read_shape_list, write_pcpnet_cloud


@pytest.fixture
def mesh_files(tmp_path):
    trimesh.creation.box().export(tmp_path / "box.ply")
    trimesh.creation.icosphere(subdivisions=2).export(tmp_path / "ball.ply")
    return [tmp_path / "box.ply", tmp_path / "ball.ply"]


def test_a_room_is_a_box_of_metres_with_objects_on_its_floor(mesh_files):
    from jaxnormals.datasets.meshes import load_mesh

    rng = np.random.default_rng(0)
    scene, sensor = compose_room([load_mesh(p) for p in mesh_files], rng, objects=3)
    lo, hi = scene.bounds
    assert np.allclose(lo, 0, atol=1e-9)                        # floor at z = 0, walls at 0
    assert 3 <= hi[0] <= 8 and 3 <= hi[1] <= 6 and 2.4 <= hi[2] <= 3.0
    pts, normals = scan(scene, sensor, 20_000, rng)
    assert pts.shape == normals.shape == (20_000, 3)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1, atol=1e-6)
    floor = pts[:, 2] < 1e-9                                     # floor points face up
    assert floor.mean() > 0.05 and np.allclose(np.abs(normals[floor, 2]), 1)
    # scanner fall-off: the floor is denser near the sensor than far from it
    d = np.linalg.norm(pts[floor, :2] - sensor[:2], axis=1)
    near = (d < FALLOFF_DISTANCE).sum() / (np.pi * FALLOFF_DISTANCE ** 2)
    ring = ((d > 2 * FALLOFF_DISTANCE) & (d < 2.5 * FALLOFF_DISTANCE)).sum() / (
        np.pi * (2.5 ** 2 - 2 ** 2) * FALLOFF_DISTANCE ** 2)
    assert near > 2 * ring


def test_write_scenes_lists_four_noise_levels_per_room(tmp_path, mesh_files):
    out = write_scenes(mesh_files, tmp_path / "s", split="test", count=2, num_points=3000,
                       num_pidx=100, objects=2, progress=False)
    every = read_shape_list(out / pcpnet.TEST_ALL_LIST)
    assert len(every) == 8 and every[0] == "testroom0_3k"
    assert read_shape_list(out / "testset_med_noise.txt") == [
        "testroom0_3k_noise_white_5.00e-02", "testroom1_3k_noise_white_5.00e-02"]
    clean = read_pcpnet_cloud(out, "testroom0_3k")
    noisy = read_pcpnet_cloud(out, "testroom0_3k_noise_white_1.00e-01")
    sigma = np.std(noisy.points - clean.points)                  # 12 mm: the 1 m reference
    assert 0.010 < sigma < 0.014
    np.testing.assert_array_equal(clean.pidx, noisy.pidx)
    with pytest.raises(ConfigError, match="split must be"):
        write_scenes(mesh_files, tmp_path / "x", split="dev", count=1)


def test_add_strays_appends_far_points_and_keeps_the_evaluated_indices(tmp_path):
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.5, 0.5, (500, 3)).astype(np.float32)
    nrm = np.tile(np.float32([0, 0, 1]), (500, 1))
    write_pcpnet_cloud(tmp_path / "d", PCPNetShape("a100k", pts, nrm, None, np.arange(10)))
    (tmp_path / "d" / pcpnet.TEST_ALL_LIST).write_text("a100k\n")
    (tmp_path / "d" / "testset_no_noise.txt").write_text("a100k\n")
    assert cli_main(["strays", "--data", str(tmp_path / "d"), "--out", str(tmp_path / "o"),
                     "--count", "20"]) == 0
    out = read_pcpnet_cloud(tmp_path / "o", "a100k")
    assert out.points.shape == (520, 3)
    np.testing.assert_allclose(out.points[:500], pts, atol=1e-6)
    diag = np.linalg.norm(pts.max(0) - pts.min(0))
    assert (np.linalg.norm(out.points[500:], axis=1) > 1.9 * diag).all()
    np.testing.assert_array_equal(out.pidx, np.arange(10))
    assert read_shape_list(tmp_path / "o" / "testset_no_noise.txt") == ["a100k"]
    with pytest.raises(ConfigError, match="count must be >= 1"):
        add_strays(tmp_path / "d", tmp_path / "p", count=0)
