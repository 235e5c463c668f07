"""The cloud picture of a prediction (`jaxnormals.plots.cloud_picture`)."""

import numpy as np
import pytest
from matplotlib import image as mpimg

from jaxnormals import plots
from jaxnormals.errors import InputError

from .conftest import unit_sphere

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
NAMES = ("network", "shared", "flat PCA")


def _sphere(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) points on a sphere of radius 2 around (5, -3, 1e5), and their unit normals."""
    v = unit_sphere(n, seed, dtype=np.float64)
    return 2.0 * v + [5.0, -3.0, 1e5], v


def test_writes_a_png_with_three_panels_and_returns_its_path(tmp_path):
    points, normals = _sphere(4000)
    sources = (np.arange(4000) % 3).astype(np.int8)
    out = plots.cloud_picture(tmp_path / "new" / "pic.png", points, normals, sources=sources,
                              source_names=NAMES)
    assert out == tmp_path / "new" / "pic.png"
    data = out.read_bytes()
    assert data[:8] == PNG_SIGNATURE
    assert 5_000 < len(data) < 3_000_000
    pixels = mpimg.imread(out)
    assert pixels.shape[:2] == (525, 1440)   # three 480-pixel panels, a title row
    assert [p.name for p in out.parent.iterdir()] == ["pic.png"]   # no temporary file left


def test_without_sources_it_draws_the_two_shaded_views(tmp_path):
    points, normals = _sphere(500)
    out = plots.cloud_picture(tmp_path / "two.png", points.astype(np.float32), normals)
    assert mpimg.imread(out).shape[:2] == (525, 960)


def test_at_most_max_points_are_drawn_and_the_subset_is_reproducible(tmp_path, monkeypatch):
    drawn = []
    render = plots._render
    monkeypatch.setattr(plots, "_render", lambda view, colour, **kw: (
        drawn.append((view.shape[0], colour.shape[0])) or render(view, colour, **kw)))
    points, normals = _sphere(30_000)
    sources = np.zeros(30_000, np.int64)
    a = plots.cloud_picture(tmp_path / "a.png", points, normals, sources=sources,
                            source_names=NAMES, max_points=2_000, seed=3)
    assert drawn == [(2_000, 2_000)] * 3
    b = plots.cloud_picture(tmp_path / "b.png", points, normals, sources=sources,
                            source_names=NAMES, max_points=2_000, seed=3)
    c = plots.cloud_picture(tmp_path / "c.png", points, normals, sources=sources,
                            source_names=NAMES, max_points=2_000, seed=4)
    assert a.read_bytes() == b.read_bytes() != c.read_bytes()
    drawn.clear()
    plots.cloud_picture(tmp_path / "d.png", points[:700], normals[:700], max_points=2_000)
    assert drawn == [(700, 700)] * 2


def test_the_nearest_point_hides_those_behind_it():
    # Three points on one line of sight (camera axis z towards the viewer) and one apart.
    view = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 3.0], [0.0, 0.0, 1.0], [4.0, 4.0, 0.0]])
    colour = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [0.5, 0.5, 0.5]])
    image = plots._render(view, colour, spacing=0.0)
    assert image.shape == (plots._PANEL_PIXELS, plots._PANEL_PIXELS, 3)
    painted = image.reshape(-1, 3)[(image.reshape(-1, 3) != 1.0).any(axis=1)]
    assert sorted(map(tuple, painted)) == [(0.0, 1.0, 0.0), (0.5, 0.5, 0.5)]   # the nearest


def test_the_shading_follows_the_normals(tmp_path):
    # A flat square seen from above: facing the light it is brighter than edge-on normals.
    g = np.linspace(-1.0, 1.0, 60)
    points = np.stack([*np.meshgrid(g, g), np.zeros((60, 60))], axis=-1).reshape(-1, 3)
    up = np.tile([0.0, 0.0, 1.0], (points.shape[0], 1))
    frame = plots._camera(*plots._CAMERAS[0][:2])
    light = plots._LIGHT / np.linalg.norm(plots._LIGHT) @ frame
    edge_on = np.tile(np.cross(light, [0.0, 0.0, 1.0]), (points.shape[0], 1))
    bright = mpimg.imread(plots.cloud_picture(tmp_path / "up.png", points, up))
    dark = mpimg.imread(plots.cloud_picture(tmp_path / "edge.png", points, edge_on))
    flipped = mpimg.imread(plots.cloud_picture(tmp_path / "down.png", points, -up))
    panel = (slice(60, 520), slice(0, 480), slice(0, 3))
    lit = lambda im: im[panel][(im[panel] < 0.999).any(axis=-1)].mean()  # noqa: E731
    assert lit(bright) > lit(dark) + 0.3
    np.testing.assert_array_equal(bright, flipped)   # unoriented normals shade the same


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"points": np.zeros((10, 2))}, r"points must be \(N, 3\)"),
    ({"points": np.zeros((0, 3)), "normals": np.zeros((0, 3))}, r"N >= 1"),
    ({"normals": np.zeros((9, 3))}, r"normals must have the points' shape \(10, 3\)"),
    ({"normals": np.full((10, 3), "a")}, r"normals must be real numbers"),
    ({"points": np.where(np.arange(30).reshape(10, 3) == 13, np.nan, 1.0)},
     r"points row 4 is not finite"),
    ({"sources": np.zeros(9, int)}, r"sources must be \(10,\)"),
    ({"sources": np.zeros(10)}, r"sources must be integers"),
    ({"sources": np.full(10, 3)}, r"sources must lie in \[0, 3\)"),
    ({"sources": np.full(10, -1)}, r"sources must lie in \[0, 3\)"),
    ({"sources": np.zeros(10, int), "source_names": None}, r"sources need source_names"),
    ({"max_points": 0}, r"max_points must be an integer >= 1"),
    ({"max_points": 2.5}, r"max_points must be an integer >= 1"),
])
def test_bad_inputs_are_refused_with_what_is_wrong(tmp_path, kwargs, message):
    args = {"points": np.zeros((10, 3)), "normals": np.ones((10, 3)), "sources": None,
            "source_names": NAMES, **kwargs}
    with pytest.raises(InputError, match=message):
        plots.cloud_picture(tmp_path / "bad.png", args.pop("points"), args.pop("normals"),
                            **args)
    assert not (tmp_path / "bad.png").exists()


def test_a_path_that_cannot_be_written_is_an_input_error_naming_it(tmp_path):
    (tmp_path / "file").write_text("")
    points, normals = _sphere(50)
    with pytest.raises(InputError, match="file"):
        plots.cloud_picture(tmp_path / "file" / "pic.png", points, normals)
