"""MST and viewpoint orientation against analytic surfaces and a hand-written traversal."""

import numpy as np
import pytest
from scipy.sparse import csgraph, csr_matrix

from jaxnormals.errors import InputError
from jaxnormals.orientation import _tree_signs, orient_mst, orient_towards


def _sphere(rng, n, centre=(0, 0, 0), radius=1.0):
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.asarray(centre) + radius * d, d


def _torus(rng, n, big=1.0, small=0.4):
    u, v = rng.uniform(0, 2 * np.pi, size=(2, n))
    ring = np.stack([np.cos(u), np.sin(u), np.zeros(n)], axis=1)
    normal = np.cos(v)[:, None] * ring + np.sin(v)[:, None] * np.array([0, 0, 1.0])
    return big * ring + small * normal, normal


def _flip(rng, normals):
    return normals * rng.choice([-1.0, 1.0], size=(len(normals), 1))


def test_sphere_becomes_outward():
    rng = np.random.default_rng(0)
    points, truth = _sphere(rng, 4000)
    out = orient_mst(points, _flip(rng, truth), k=10)
    np.testing.assert_allclose(np.abs(out), np.abs(truth), atol=1e-6)  # only signs change
    assert (np.sum(out * truth, axis=1) > 0).all()


def test_torus_non_convex_becomes_outward():
    rng = np.random.default_rng(1)
    points, truth = _torus(rng, 8000)
    # Noisy unoriented normals (a few degrees), as a network would give.
    noisy = truth + 0.05 * rng.normal(size=truth.shape)
    noisy /= np.linalg.norm(noisy, axis=1, keepdims=True)
    out = orient_mst(points, _flip(rng, noisy), k=10)
    assert (np.sum(out * truth, axis=1) > 0).mean() == 1.0


def test_each_component_seeded_outward():
    rng = np.random.default_rng(2)
    a, na = _sphere(rng, 2000)
    b, nb = _sphere(rng, 2000, centre=(10, 0, 0), radius=0.5)
    out = orient_mst(np.concatenate([a, b]), _flip(rng, np.concatenate([na, nb])))
    assert (np.sum(out * np.concatenate([na, nb]), axis=1) > 0).all()


def test_tree_signs_match_a_sequential_bfs():
    rng = np.random.default_rng(3)
    n = 300
    parent = np.array([-1] + [int(rng.integers(0, i)) for i in range(1, n)])  # random tree
    rel = rng.choice([-1.0, 1.0], size=n)
    want = np.ones(n)
    for v in range(1, n):  # parents precede children: a plain sequential propagation
        want[v] = want[parent[v]] * rel[v]
    np.testing.assert_array_equal(_tree_signs(parent, rel, 0), want)
    # And the scipy BFS over the same tree gives the same predecessors.
    g = csr_matrix((np.ones(n - 1), (np.arange(1, n), parent[1:])), shape=(n, n))
    _, pred = csgraph.breadth_first_order(g, 0, directed=False, return_predecessors=True)
    np.testing.assert_array_equal(pred[1:], parent[1:])


def test_orient_towards_viewpoint():
    points = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    normals = np.array([[0.0, 0, -1], [0, 0, 1], [1, 0, 0]])
    out = orient_towards(points, normals, (0, 0, 5))
    # Hand-computed: viewpoint - p has z = 5 for all; the third is perpendicular (kept).
    np.testing.assert_array_equal(out, [[0, 0, 1], [0, 0, 1], [1, 0, 0]])
    rng = np.random.default_rng(4)
    p, truth = _sphere(rng, 500)
    out = orient_towards(p, _flip(rng, truth), np.zeros(3))  # centre: all inward
    assert (np.sum(out * truth, axis=1) < 0).all()


def test_bad_inputs():
    with pytest.raises(InputError, match="shape"):
        orient_mst(np.zeros((5, 3)), np.zeros((4, 3)))
    with pytest.raises(InputError, match="finite"):
        orient_mst(np.full((5, 3), np.nan), np.ones((5, 3)))
    with pytest.raises(InputError, match="k must"):
        orient_mst(np.zeros((5, 3)), np.ones((5, 3)), k=0)
    with pytest.raises(InputError, match="viewpoint"):
        orient_towards(np.zeros((5, 3)), np.ones((5, 3)), (1, 2))


def test_duplicates_and_tiny_clouds_do_not_crash():
    rng = np.random.default_rng(5)
    p, truth = _sphere(rng, 500)
    p = np.concatenate([p, p])  # every point twice
    out = orient_mst(p, _flip(rng, np.concatenate([truth, truth])))
    assert (np.sum(out * np.concatenate([truth, truth]), axis=1) > 0).all()
    one = orient_mst(np.zeros((1, 3)), np.array([[0, 0, -1.0]]))
    assert one.shape == (1, 3)


def test_orient_towards_sensors_faces_each_points_own_station():
    from jaxnormals.orientation import orient_towards_sensors

    rng = np.random.default_rng(4)
    # A wall at x = 0 seen from two stations on either side: each point's normal must face
    # the station that scanned it, whatever the sign it came with.
    points = np.column_stack([np.zeros(200), rng.uniform(-1, 1, (200, 2))])
    normals = np.tile([1.0, 0.0, 0.0], (200, 1)) * rng.choice([-1.0, 1.0], (200, 1))
    sensors = np.array([[-5.0, 0.0, 0.0], [5.0, 0.0, 0.0]])
    index = (np.arange(200) % 2).astype(np.int32)
    out = orient_towards_sensors(points, normals, sensors, index)
    assert out.dtype == np.float32
    np.testing.assert_array_equal(out[:, 0], np.where(index == 0, -1.0, 1.0))
    # No index: every point belongs to sensors[0].
    np.testing.assert_array_equal(orient_towards_sensors(points, normals, sensors)[:, 0], -1.0)
    for bad_sensors, bad_index, match in [
            (np.zeros((0, 3)), None, "sensors must be"), (sensors[:, :2], None, "sensors must be"),
            (sensors, index[:10], "sensor_index must be"),
            (sensors, index + 1, r"sensor_index must lie in \[0, 2\)")]:
        with pytest.raises(InputError, match=match):
            orient_towards_sensors(points, normals, bad_sensors, bad_index)


def test_orient_normals_sensor_uses_the_files_sensors_or_says_there_are_none():
    from jaxnormals import predict

    points = np.array([[0.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    normals = np.tile([1.0, 0.0, 0.0], (3, 1))
    out = predict.orient_normals(points, normals, "sensor", sensors=np.array([[-1.0, 0, 0],
                                                                               [1.0, 0, 0]]),
                                 sensor_index=np.array([0, 1, 0], np.int32))
    np.testing.assert_array_equal(out[:, 0], [-1.0, 1.0, -1.0])
    with pytest.raises(InputError, match="scan.e57: --orient sensor: the file records no"):
        predict.orient_normals(points, normals, "sensor", name="scan.e57")
