"""Tests of jaxnormals.datasets: analytic shapes, the built-in benchmark, the mesh converter."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
import trimesh
from scipy import stats
from scipy.spatial import ConvexHull

from jaxnormals.datasets import builtin, pcpnet, shapes
from jaxnormals.datasets.__main__ import main as cli_main
from jaxnormals.datasets.merge import merge_datasets
from jaxnormals.datasets.meshes import convert_meshes, crop_mesh, load_mesh
from jaxnormals.errors import ConfigError, InputError
from jaxnormals.io import read_pcpnet_cloud, read_shape_list

N = 4000


def _sample(name, n=N, seed=0):
    p, q = shapes.sample_shape(name, n, np.random.default_rng(seed))
    return p.astype(np.float64), q.astype(np.float64)


def _fd_gradient(f, p, h=1e-5):
    """Central finite-difference gradient of a scalar field f: (M, 3) -> (M,)."""
    return np.stack([(f(p + h * e) - f(p - h * e)) / (2 * h) for e in np.eye(3)], axis=1)


# --- shapes ---------------------------------------------------------------------------------

def test_registry_and_split():
    assert len(shapes.SHAPES) >= 16
    train, val, test = map(set, (shapes.TRAIN_SHAPES, shapes.VALIDATION_SHAPES,
                                 shapes.TEST_SHAPES))
    assert not (train & val or train & test or val & test)
    assert train | val | test == set(shapes.SHAPES)
    assert len(train) == 8 and len(val) == 3 and len(test) >= 6
    for part in (train, val, test):
        assert {shapes.SHAPES[s].kind for s in part} == {"smooth", "sharp"}
    with pytest.raises(ConfigError, match="unknown shape"):
        shapes.sample_shape("teapot", 10, np.random.default_rng(0))


@pytest.mark.parametrize("name", sorted(shapes.SHAPES))
def test_every_shape_sampled_exactly_deterministic_unit(name):
    p, q = shapes.sample_shape(name, 1000, np.random.default_rng(3))
    assert p.shape == q.shape == (1000, 3) and p.dtype == q.dtype == np.float32
    assert np.isfinite(p).all()
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1, atol=1e-5)
    p2, q2 = shapes.sample_shape(name, 1000, np.random.default_rng(3))
    np.testing.assert_array_equal(p, p2)
    np.testing.assert_array_equal(q, q2)
    assert not np.array_equal(p, shapes.sample_shape(name, 1000, np.random.default_rng(4))[0])


def _torus_f(R, r):
    return lambda p: (np.hypot(p[:, 0], p[:, 1]) - R) ** 2 + p[:, 2] ** 2 - r**2


def _capsule_f(r, h):
    return lambda p: np.sqrt(p[:, 0] ** 2 + p[:, 1] ** 2
                             + np.maximum(np.abs(p[:, 2]) - h, 0) ** 2) - r


def _elbow_f(R, r):
    """Distance to the centre line (quarter circle + two straight legs) minus r."""
    def f(p):
        x, y, z = p.T
        arc = np.where((x >= 0) & (y >= 0), np.hypot(np.hypot(x, y) - R, z), np.inf)
        leg1 = np.where(y <= 0, np.hypot(x - R, z), np.inf)  # along -y from (R, 0, 0)
        leg2 = np.where(x <= 0, np.hypot(y - R, z), np.inf)  # along -x from (0, R, 0)
        return np.minimum(np.minimum(arc, leg1), leg2) - r
    return f


def _implicit(name):
    prm = shapes.SHAPES[name].params
    if name == "sphere":
        return lambda p: np.linalg.norm(p, axis=1) - prm["radius"]
    if name == "ellipsoid":
        ax = np.array(prm["axes"])
        return lambda p: np.sum((p / ax) ** 2, axis=1) - 1
    if name == "torus":
        return _torus_f(prm["major"], prm["minor"])
    if name == "wavy_sheet":
        a, b, c = prm["amplitude"], prm["bx"], prm["cy"]
        return lambda p: p[:, 2] - a * np.sin(b * p[:, 0]) * np.cos(c * p[:, 1])
    if name == "paraboloid_cap":
        return lambda p: p[:, 2] - prm["k"] * (p[:, 0] ** 2 + p[:, 1] ** 2)
    if name == "capsule":
        return _capsule_f(prm["radius"], prm["half_length"])
    if name == "pipe_elbow":
        return _elbow_f(prm["major"], prm["minor"])
    raise KeyError(name)


@pytest.mark.parametrize("name", ["sphere", "ellipsoid", "torus", "wavy_sheet",
                                  "paraboloid_cap", "capsule", "pipe_elbow"])
def test_smooth_points_on_surface_normals_match_implicit_gradient(name):
    f = _implicit(name)
    p, q = _sample(name)
    assert np.abs(f(p)).max() < 1e-5
    g = _fd_gradient(f, p)
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    dots = np.sum(g * q, axis=1)
    if name in ("wavy_sheet", "paraboloid_cap"):
        dots = np.abs(dots)  # open sheets: either orientation is valid
    assert dots.min() > 1 - 1e-5, name


def test_sphere_and_torus_area_uniform():
    p, _ = _sample("sphere", 20000)
    # Archimedes: z is uniform on [-1, 1] for area-uniform points on the unit sphere.
    assert stats.kstest(p[:, 2], stats.uniform(-1, 2).cdf).pvalue > 1e-3
    prm = shapes.SHAPES["torus"].params
    big, small = prm["major"], prm["minor"]
    p, _ = _sample("torus", 20000)
    outer = np.mean(np.hypot(p[:, 0], p[:, 1]) > big)
    assert outer == pytest.approx((math.pi * big + 2 * small) / (2 * math.pi * big), abs=0.015)


def test_capsule_area_split():
    prm = shapes.SHAPES["capsule"].params
    r, h = prm["radius"], prm["half_length"]
    p, _ = _sample("capsule", 20000)
    side = np.mean(np.abs(p[:, 2]) < h)
    assert side == pytest.approx(4 * math.pi * r * h / (4 * math.pi * r * h + 4 * math.pi * r**2),
                                 abs=0.015)


def test_cone_and_cylinder_pieces():
    prm = shapes.SHAPES["cone"].params
    radius, height = prm["radius"], prm["height"]
    p, q = _sample("cone")
    base = np.abs(p[:, 2]) < 1e-6
    assert np.allclose(q[base], [0, 0, -1])
    assert (np.hypot(p[base, 0], p[base, 1]) <= radius + 1e-6).all()
    lat = ~base
    rho = np.hypot(p[lat, 0], p[lat, 1])
    np.testing.assert_allclose(rho, radius * (1 - p[lat, 2] / height), atol=1e-5)
    g = _fd_gradient(lambda x: np.hypot(x[:, 0], x[:, 1]) - radius * (1 - x[:, 2] / height),
                     p[lat])
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    assert np.sum(g * q[lat], axis=1).min() > 1 - 1e-5
    slant = math.hypot(radius, height)
    assert base.mean() == pytest.approx(radius / (radius + slant), abs=0.02)
    prm = shapes.SHAPES["capped_cylinder"].params
    p, q = _sample("capped_cylinder")
    cap = np.isclose(np.abs(p[:, 2]), prm["z1"], atol=1e-6)
    np.testing.assert_allclose(q[cap], np.c_[0 * p[cap, :2], np.sign(p[cap, 2])], atol=1e-6)
    np.testing.assert_allclose(np.hypot(p[~cap, 0], p[~cap, 1]), prm["radius"], atol=1e-5)
    np.testing.assert_allclose(q[~cap, :2] * prm["radius"], p[~cap, :2], atol=1e-5)


@pytest.mark.parametrize("name", ["cube", "icosahedron", "tetrahedron", "octahedron"])
def test_convex_polyhedra_points_on_face_planes(name):
    verts = (np.array([[x, y, z] for x in (-.5, .5) for y in (-.5, .5) for z in (-.5, .5)])
             if name == "cube" else np.array(shapes.SHAPES[name].params["vertices"]))
    hull = ConvexHull(verts)
    p, q = _sample(name)
    s = p @ hull.equations[:, :3].T + hull.equations[:, 3]
    assert s.max() < 1e-5  # inside or on every face plane
    face = np.argmax(s, axis=1)
    assert np.abs(s[np.arange(len(p)), face]).max() < 1e-5  # on a face plane
    np.testing.assert_allclose(q, hull.equations[face, :3], atol=1e-5)
    if name == "cube":
        counts = np.bincount(np.argmax(np.abs(q), axis=1) * 2 + (q.sum(1) > 0), minlength=6)
        assert stats.chisquare(counts).pvalue > 1e-3


def _on_box_faces(p, q, boxes, tol=1e-6):
    """(M,) bool: the point lies on a face of some box with that face's outward normal."""
    ok = np.zeros(len(p), bool)
    for lo, hi in boxes:
        lo, hi = np.array(lo), np.array(hi)
        within = ((p >= lo - tol) & (p <= hi + tol)).all(axis=1)
        for axis in range(3):
            for sign, value in ((-1, lo[axis]), (1, hi[axis])):
                n = np.zeros(3)
                n[axis] = sign
                ok |= within & (np.abs(p[:, axis] - value) < tol) & (np.abs(q - n).max(1) < 1e-6)
    return ok


def _strictly_inside_box(p, lo, hi, tol=1e-6):
    return ((p > np.array(lo) + tol) & (p < np.array(hi) - tol)).all(axis=1)


def test_box_union_outer_surface_only():
    boxes = shapes.SHAPES["box_union"].params["boxes"]
    p, q = _sample("box_union")
    assert _on_box_faces(p, q, boxes).all()
    for lo, hi in boxes:
        assert not _strictly_inside_box(p, lo, hi).any()


def test_l_bracket_coplanar_faces_sampled_once_and_hole_concave():
    prm = shapes.SHAPES["l_bracket"].params
    plate, upright = prm["boxes"]
    p, q = _sample("l_bracket", 40000)
    hole = prm["hole"]
    radial = np.hypot(p[:, 0] - hole["x"], p[:, 2] - hole["z"])
    in_hole = np.abs(radial - hole["radius"]) < 1e-5
    assert in_hole.any()
    assert ((p[in_hole, 1] >= plate[0][1] - 1e-6) & (p[in_hole, 1] <= plate[1][1] + 1e-6)).all()
    expected = -np.c_[p[in_hole, 0] - hole["x"], 0 * radial[in_hole],
                      p[in_hole, 2] - hole["z"]] / hole["radius"]
    np.testing.assert_allclose(q[in_hole], expected, atol=1e-5)  # normals point into the hole
    assert _on_box_faces(p[~in_hole], q[~in_hole], prm["boxes"]).all()
    assert not (radial < hole["radius"] - 1e-5).any()  # a through hole: nothing inside
    # Face x = -0.5 (area 1.0 x 0.6, shared by both boxes) vs the upright's top y = 0.5
    # (0.3 x 0.6): a double-sampled overlap would raise the ratio from 3.33 to 4.33.
    back = np.sum(np.isclose(p[:, 0], -0.5, atol=1e-6) & np.isclose(q[:, 0], -1))
    top = np.sum(np.isclose(p[:, 1], 0.5, atol=1e-6) & np.isclose(q[:, 1], 1))
    assert back / top == pytest.approx(0.6 / 0.18, rel=0.1)


def test_fandisk_groove_and_hex_nut_hole_are_concave():
    prm = shapes.SHAPES["fandisk_like"].params
    g = prm["groove"]
    p, q = _sample("fandisk_like")
    radial = np.hypot(p[:, 0] - g["x"], p[:, 2] - g["z"])
    assert (radial > g["radius"] - 1e-5).all()  # nothing inside the cut
    on = np.abs(radial - g["radius"]) < 1e-5
    assert on.sum() > 50
    np.testing.assert_allclose(q[on, 0], -(p[on, 0] - g["x"]) / g["radius"], atol=1e-5)
    base_lo, base_hi = np.array(prm["base"][0]), np.array(prm["base"][1])
    assert ((p[on] >= base_lo - 1e-6) & (p[on] <= base_hi + 1e-6)).all()
    wedge = ConvexHull(np.array(prm["wedge"]))
    s = p[~on] @ wedge.equations[:, :3].T + wedge.equations[:, 3]
    on_wedge = (s.max(1) < 1e-5) & (np.abs(s).min(1) < 1e-5)
    on_base = _on_box_faces(p[~on], q[~on], [prm["base"]])
    assert (on_wedge | on_base).all()
    p, q = _sample("hex_nut")
    r = shapes.SHAPES["hex_nut"].params["hole_radius"]
    rho = np.hypot(p[:, 0], p[:, 1])
    assert (rho > r - 1e-5).all()
    hole = rho < r + 1e-5
    np.testing.assert_allclose(q[hole, :2], -p[hole, :2] / r, atol=1e-5)
    assert (np.abs(p[hole, 2]) <= 0.25 + 1e-6).all()


def test_star_prism_on_edges_or_caps():
    prm = shapes.SHAPES["star7_prism"].params
    k = 2 * prm["points"]
    ang = np.arange(k) * math.pi / prm["points"]
    rad = np.where(np.arange(k) % 2 == 0, prm["outer"], prm["inner"])
    ring = np.c_[rad * np.cos(ang), rad * np.sin(ang)]
    p, q = _sample("star7_prism")
    h = prm["height"] / 2
    cap = np.isclose(np.abs(p[:, 2]), h, atol=1e-6)
    np.testing.assert_allclose(q[cap], np.c_[0 * p[cap, :2], np.sign(p[cap, 2])], atol=1e-6)
    side = p[~cap, :2]
    a, b = ring, np.roll(ring, -1, axis=0)
    t = np.clip(np.einsum("mkd,kd->mk", side[:, None] - a, b - a) / np.sum((b - a) ** 2, 1), 0, 1)
    dist = np.linalg.norm(side[:, None] - (a + t[..., None] * (b - a)), axis=2)
    edge = np.argmin(dist, axis=1)
    assert dist[np.arange(len(side)), edge].max() < 1e-5
    tangent = (b - a)[edge]
    assert np.abs(np.sum(q[~cap, :2] * tangent, 1)).max() < 1e-5
    assert np.abs(q[~cap, 2]).max() < 1e-6


# --- the built-in dataset -------------------------------------------------------------------

@pytest.fixture
def small_builtin(builtin_data):
    """The session's built-in dataset (conftest): 2,000 points and 100 indices per cloud."""
    return builtin_data


def test_builtin_lists_follow_pcpnet(small_builtin):
    root = small_builtin
    train = read_shape_list(root / pcpnet.TRAINING_LIST)
    assert len(train) == 32
    assert train[:4] == ["sphere100k", "sphere100k_noise_white_1.00e-02",
                         "sphere100k_noise_white_5.00e-02", "sphere100k_noise_white_1.00e-01"]
    assert len(read_shape_list(root / pcpnet.VALIDATION_LIST)) == 12
    assert [c for c, _ in pcpnet.categories_present(root)] == [
        "No noise", "Low", "Med", "High", "Gradient", "Stripes"]
    every = []
    for (_, list_file), suffix in zip(pcpnet.TEST_CATEGORIES, pcpnet.CATEGORY_SUFFIXES,
                                      strict=True):
        names = read_shape_list(root / list_file)
        assert len(names) == len(shapes.TEST_SHAPES)
        assert [n.removesuffix(suffix) for n in names] == [s + "100k" for s in shapes.TEST_SHAPES]
        every += names
    assert read_shape_list(root / pcpnet.TEST_ALL_LIST) == every
    assert set(train).isdisjoint(every)
    clouds = pcpnet.load_split(root, "testset_vardensity_striped.txt")
    assert all(c.points.shape == (2000, 3) and c.pidx.shape == (100,) for c in clouds)
    assert all(np.allclose(np.linalg.norm(c.normals, axis=1), 1, atol=1e-5) for c in clouds)
    # each cloud fits a unit bounding box (fresh samples may poke out by a hair)
    assert all(np.abs(c.points).max() < 0.51 for c in clouds)
    clean = pcpnet.load_split(root, "testset_no_noise.txt")
    assert all(np.abs(c.points).max() == pytest.approx(0.5, abs=1e-6) for c in clean)


def test_builtin_noise_sigma_measured_back(small_builtin):
    clean = read_pcpnet_cloud(small_builtin, "sphere100k")
    pts = clean.points.astype(np.float64)
    # Least-squares sphere fit: |p|^2 = 2 c.p + (R^2 - |c|^2).
    sol = np.linalg.lstsq(np.c_[2 * pts, np.ones(len(pts))], np.sum(pts**2, 1), rcond=None)[0]
    centre = sol[:3]
    radius = math.sqrt(sol[3] + centre @ centre)
    np.testing.assert_allclose(np.linalg.norm(pts - centre, axis=1), radius, atol=2e-6)
    diag = np.linalg.norm(pts.max(0) - pts.min(0))
    for suffix, level in pcpnet.NOISE_LEVELS[1:]:
        noisy = read_pcpnet_cloud(small_builtin, "sphere100k" + suffix)
        residual = np.linalg.norm(noisy.points.astype(np.float64) - centre, axis=1) - radius
        assert residual.std() == pytest.approx(level * diag, rel=0.1), suffix
        np.testing.assert_array_equal(noisy.normals, clean.normals)  # clean-surface normals
        np.testing.assert_array_equal(noisy.pidx, clean.pidx)


def test_density_variants(tmp_path):
    n = 20000
    names = builtin.write_variants(tmp_path, "ball100k",
                                   lambda m, g: shapes.sample_shape("sphere", m, g),
                                   np.random.default_rng(0), num_points=n, num_pidx=100,
                                   density=True)
    assert set(names) == set(pcpnet.CATEGORY_SUFFIXES)
    clean = read_pcpnet_cloud(tmp_path, "ball100k").points
    grad = read_pcpnet_cloud(tmp_path, "ball100k_ddist_minmax").points
    stripes = read_pcpnet_cloud(tmp_path, "ball100k_ddist_minmax_layers").points
    assert grad.shape == stripes.shape == (n, 3)
    np.testing.assert_allclose(np.linalg.norm(grad, axis=1), 0.5, atol=1e-4)  # on the surface
    # Density relative to area rises linearly along x from 0.05 to 1: importance weights
    # on the (area-uniform) clean cloud predict the fraction in the low-x half.
    t = (clean[:, 0] + 0.5)
    w = 0.05 + 0.95 * t
    assert np.mean(grad[:, 0] < 0) == pytest.approx(w[t < 0.5].sum() / w.sum(), abs=0.015)
    assert np.mean(grad[:, 0] < -0.4) < 0.3 * np.mean(clean[:, 0] < -0.4)
    band = np.floor(np.clip(stripes[:, 1] + 0.5, 0, 1 - 1e-9) * 10) % 2
    cband = np.floor(np.clip(clean[:, 1] + 0.5, 0, 1 - 1e-9) * 10) % 2
    dense, sparse = np.mean(cband == 0), np.mean(cband == 1)
    assert np.mean(band == 1) == pytest.approx(0.1 * sparse / (dense + 0.1 * sparse), abs=0.01)


def test_builtin_deterministic_from_seed(tmp_path):
    a = builtin.generate_builtin(tmp_path / "a", seed=5, num_points=300, num_pidx=20,
                                 progress=False)
    b = builtin.generate_builtin(tmp_path / "b", seed=5, num_points=300, num_pidx=20,
                                 progress=False)
    c = builtin.generate_builtin(tmp_path / "c", seed=6, num_points=300, num_pidx=20,
                                 progress=False)
    files = sorted(f for f in os.listdir(a) if f != builtin.MARKER)
    assert files == sorted(f for f in os.listdir(b) if f != builtin.MARKER)
    assert len(files) == (8 * 4 + 3 * 4 + 8 * 6) * 3 + 9
    assert all((a / f).read_bytes() == (b / f).read_bytes() for f in files)
    assert (a / "cube100k.xyz").read_bytes() != (c / "cube100k.xyz").read_bytes()


def test_ensure_builtin(tmp_path, monkeypatch):
    root = tmp_path / "data"
    monkeypatch.setenv("JAXNORMALS_DATA", str(root))
    assert builtin.default_root() == root
    real = builtin.generate_builtin

    def interrupted(folder, **kw):
        real(folder, **kw)
        raise KeyboardInterrupt

    monkeypatch.setattr(builtin, "generate_builtin", interrupted)
    with pytest.raises(KeyboardInterrupt):
        builtin.ensure_builtin(num_points=200, num_pidx=10, progress=False)
    assert not root.exists() and os.listdir(tmp_path) == []  # nothing half-written left
    monkeypatch.setattr(builtin, "generate_builtin", real)
    got = builtin.ensure_builtin(num_points=200, num_pidx=10, progress=False)
    assert got == root and (root / builtin.MARKER).is_file()
    assert len(read_shape_list(root / pcpnet.TEST_ALL_LIST)) == 48

    def fail(*a, **k):
        raise AssertionError("regenerated")

    monkeypatch.setattr(builtin, "generate_builtin", fail)
    assert builtin.ensure_builtin(num_points=200, num_pidx=10, progress=False) == root
    with pytest.raises(ConfigError, match="made with"):
        builtin.ensure_builtin(num_points=300, num_pidx=10, progress=False)
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "mine.txt").write_text("x")
    with pytest.raises(ConfigError, match="not a finished"):
        builtin.ensure_builtin(tmp_path / "other", num_points=200, num_pidx=10)


def test_load_split_errors(tmp_path, small_builtin):
    with pytest.raises(InputError, match=r"nolist\.txt: file not found"):
        pcpnet.load_split(tmp_path, "nolist.txt")
    (tmp_path / "empty.txt").write_text("\n")
    with pytest.raises(InputError, match=r"empty\.txt: empty list"):
        pcpnet.load_split(tmp_path, "empty.txt")
    (tmp_path / "x.txt").write_text("ghost100k\n")
    with pytest.raises(InputError, match=r"x\.txt:1: shape 'ghost100k'"):
        pcpnet.load_split(tmp_path, "x.txt")
    (tmp_path / "a.xyz").write_text("0 0 0\n")
    (tmp_path / "y.txt").write_text("a\n")
    with pytest.raises(InputError, match=r"a\.normals: file not found.*'a' listed in .*y\.txt"):
        pcpnet.load_split(tmp_path, "y.txt")
    assert pcpnet.categories_present(tmp_path) == []


# --- meshes ---------------------------------------------------------------------------------

def test_convert_meshes_and_merge(tmp_path, small_builtin):
    src = tmp_path / "meshes"
    src.mkdir()
    trimesh.creation.box(extents=(2.0, 1.0, 1.0)).export(src / "slab.ply")
    trimesh.creation.box(extents=(1.0, 1.0, 1.0)).export(src / "block.stl")
    trimesh.creation.icosphere(subdivisions=3, radius=3.0).export(src / "ball.off")
    out = convert_meshes(sorted(src.iterdir()), tmp_path / "ds",
                         split={"slab": "train", "block": "validation", "ball": "test"},
                         num_points=1500, num_pidx=100, progress=False)
    assert read_shape_list(out / pcpnet.TRAINING_LIST) == [
        "slab100k" + s for s in pcpnet.NOISE_SUFFIXES]
    assert read_shape_list(out / pcpnet.VALIDATION_LIST)[0] == "block100k"
    assert read_shape_list(out / "testset_vardensity_gradient.txt") == ["ball100k_ddist_minmax"]
    slab = read_pcpnet_cloud(out, "slab100k", require_normals=True)
    assert slab.points.shape == (1500, 3) and slab.pidx.shape == (100,)
    # Normalised to a unit box: 2 x 1 x 1 becomes 1 x 0.5 x 0.5; every point on the face
    # its axis-aligned normal names.
    half = np.array([0.5, 0.25, 0.25])
    axis = np.argmax(np.abs(slab.normals), axis=1)
    np.testing.assert_allclose(np.abs(slab.normals).max(1), 1, atol=1e-6)
    rows = np.arange(len(axis))
    np.testing.assert_allclose(slab.points[rows, axis],
                               np.sign(slab.normals[rows, axis]) * half[axis], atol=1e-6)
    # Area-uniform: the 1 x 0.5 faces hold 2 x 4 x 0.5 / (2 x 0.25 + 4 x 0.5) = 80 %.
    assert np.mean(axis != 0) == pytest.approx(0.8, abs=0.03)
    ball = read_pcpnet_cloud(out, "ball100k")
    assert np.sum(ball.normals * ball.points, axis=1).min() > 0  # outward face normals
    merged = merge_datasets(tmp_path / "merged", small_builtin, out)
    train = read_shape_list(merged / pcpnet.TRAINING_LIST)
    assert train == (read_shape_list(small_builtin / pcpnet.TRAINING_LIST)
                     + read_shape_list(out / pcpnet.TRAINING_LIST))
    clouds = pcpnet.load_split(merged, pcpnet.TEST_ALL_LIST)
    assert len(clouds) == 6 * (len(shapes.TEST_SHAPES) + 1)


def test_crops_are_pieces_of_the_training_meshes(tmp_path):
    src = tmp_path / "meshes"
    src.mkdir()
    trimesh.creation.icosphere(subdivisions=4).export(src / "ball.ply")
    trimesh.creation.box().export(src / "cube.ply")
    mesh = load_mesh(src / "ball.ply")
    piece = crop_mesh(mesh, np.random.default_rng(0), size=0.5)
    inside = np.abs(piece.triangles_center - piece.triangles_center.mean(0)) <= 0.5
    assert inside.all() and 0.05 * mesh.area <= piece.area < 0.5 * mesh.area
    with pytest.raises(InputError, match="crop"):  # a 0.1 cube holds 1 of the 12 triangles
        crop_mesh(load_mesh(src / "cube.ply"), np.random.default_rng(0), size=0.1,
                  min_area_fraction=0.2)
    out = convert_meshes([src / "ball.ply"], tmp_path / "ds", split={"ball": "train"},
                         num_points=2000, num_pidx=50, crops=2, progress=False)
    train = read_shape_list(out / pcpnet.TRAINING_LIST)
    assert train == [f"ball{c}100k{s}" for c in ("", "_crop0", "_crop1")
                     for s in pcpnet.NOISE_SUFFIXES]
    crop = read_pcpnet_cloud(out, "ball_crop0100k", require_normals=True)
    # A spherical cap renormalised to a unit box: points still on a sphere (through its
    # centre of curvature), now of radius > 0.5, with the normals radial.
    lstsq = np.linalg.lstsq(np.c_[2 * crop.points, np.ones(len(crop.points))],
                            np.sum(crop.points ** 2, 1), rcond=None)[0]
    centre, radius = lstsq[:3], np.sqrt(lstsq[3] + lstsq[:3] @ lstsq[:3])
    assert radius > 0.6 and np.ptp(crop.points, axis=0).max() == pytest.approx(1.0)
    np.testing.assert_allclose(np.linalg.norm(crop.points - centre, axis=1), radius, rtol=0.02)
    radial = (crop.points - centre) / radius
    assert np.abs(np.sum(radial * crop.normals, axis=1)).min() > 0.99
    with pytest.raises(ConfigError, match="crop_size"):
        convert_meshes([src / "ball.ply"], tmp_path / "bad", split={"ball": "train"}, crops=1,
                       crop_size=0.0)


def test_mesh_errors(tmp_path):
    (tmp_path / "junk.off").write_text("not a mesh at all\n")
    with pytest.raises(InputError, match=r"junk\.off"):
        load_mesh(tmp_path / "junk.off")
    with pytest.raises(InputError, match=r"a\.fbx.*unsupported"):
        load_mesh(tmp_path / "a.fbx")
    with pytest.raises(InputError, match=r"gone\.ply: file not found"):
        load_mesh(tmp_path / "gone.ply")
    trimesh.creation.box().export(tmp_path / "box.stl")
    with pytest.raises(ConfigError, match="'box' has split None"):
        convert_meshes([tmp_path / "box.stl"], tmp_path / "o", split={}, num_points=10)


def test_cli(tmp_path):
    assert cli_main(["builtin", "--out", str(tmp_path / "b"), "--num-points", "200",
                     "--num-pidx", "10"]) == 0
    assert len(read_shape_list(tmp_path / "b" / pcpnet.TRAINING_LIST)) == 32
    (tmp_path / "m").mkdir()
    trimesh.creation.box().export(tmp_path / "m" / "crate.ply")
    assert cli_main(["meshes", "--meshes", str(tmp_path / "m"), "--out", str(tmp_path / "d"),
                     "--num-points", "200", "--num-pidx", "10", "--test", "crate"]) == 0
    assert read_shape_list(tmp_path / "d" / pcpnet.TEST_ALL_LIST)[0] == "crate100k"
    assert cli_main(["meshes", "--meshes", str(tmp_path / "m"), "--out", str(tmp_path / "e"),
                     "--num-points", "200"]) == 2  # crate is not in the default split
    # --size-tag names the clouds by their size, --splits converts only those splits
    assert cli_main(["meshes", "--meshes", str(tmp_path / "m"), "--out", str(tmp_path / "f"),
                     "--num-points", "200", "--num-pidx", "10", "--test", "crate",
                     "--size-tag", "0.2k", "--splits", "test"]) == 0
    assert read_shape_list(tmp_path / "f" / pcpnet.TEST_ALL_LIST)[0] == "crate0.2k"
    assert cli_main(["meshes", "--meshes", str(tmp_path / "m"), "--out", str(tmp_path / "g"),
                     "--num-points", "200", "--test", "crate", "--splits", "train"]) == 2
