"""The shared input checks: one rule, one message, whichever entry point gets the input."""

import numpy as np
import pytest

from jaxnormals import baselines, orientation
from jaxnormals.checks import check_cloud, check_indices, check_int
from jaxnormals.errors import InputError
from jaxnormals.sampling import PatchSampler


def _message(fn) -> str:
    with pytest.raises(InputError) as info:
        fn()
    return str(info.value)


def test_a_bad_cloud_gets_the_same_message_everywhere():
    pts = np.random.default_rng(0).normal(size=(20, 3))
    pts[7, 2] = np.inf
    good = np.ones((20, 3))
    messages = {
        "check": _message(lambda: check_cloud(pts, name="c.xyz")),
        "sampler": _message(lambda: PatchSampler(pts, scales=[0.1], name="c.xyz")),
        "pca": _message(lambda: baselines.pca_normals(pts, None, k=5, source="c.xyz")),
        "orient": _message(lambda: orientation.orient_mst(pts, good)),
    }
    assert messages["check"] == "c.xyz: 1 points have NaN or infinite coordinates (first: " \
                                "point 7, 0-based); they must be finite"
    assert messages["sampler"] == messages["pca"] == messages["check"]
    assert messages["orient"] == messages["check"].removeprefix("c.xyz: ")


def test_checked_clouds_are_c_ordered():
    # A Fortran-ordered cloud (pandas' to_numpy, column selection) made every np.take of
    # the sampler copy the whole cloud first: much slower sampling on large clouds.
    pts = np.asfortranarray(np.random.default_rng(0).normal(size=(50, 3)))
    nrm = np.asfortranarray(np.tile([0, 0, 1.0], (50, 1)))
    checked, checked_normals = check_cloud(pts, nrm)
    assert checked.flags.c_contiguous and checked_normals.flags.c_contiguous
    np.testing.assert_array_equal(checked, pts)
    assert PatchSampler(pts, scales=[0.1]).points.flags.c_contiguous
    # A cloud already float64 and C-ordered is not copied (the fast path checks its cloud
    # once per piece: a copy each time cost 240 MB and page faults on 10M points).
    assert check_cloud(checked)[0] is checked


def test_levels_of_the_cloud_check():
    line = np.outer(np.linspace(0, 1, 10), [1.0, 2, 3])
    pts, nrm = check_cloud(line.astype(np.float32), np.ones((10, 3)))  # a line has patches
    assert pts.dtype == np.float64 and nrm.dtype == np.float32
    with pytest.raises(InputError, match="one line"):
        check_cloud(line, plane=True)
    with pytest.raises(InputError, match="at least 3 points to estimate normals, got 2"):
        check_cloud(line[:2], plane=True)
    with pytest.raises(InputError, match="at least 1 point to cut patches, got 0.*empty"):
        check_cloud(np.zeros((0, 3)))
    assert check_cloud(np.zeros((0, 3)), extent=False)[0].shape == (0, 3)
    with pytest.raises(InputError, match="zero extent"):
        check_cloud(np.ones((4, 3)))
    with pytest.raises(InputError, match="real numbers"):
        check_cloud(np.ones((4, 3), dtype=complex))
    with pytest.raises(InputError, match="2 normals for 3 points"):
        check_cloud(np.eye(3), np.eye(3)[:2])


def test_indices_and_integers():
    np.testing.assert_array_equal(check_indices([2, 0], 3), [2, 0])
    assert check_indices(np.zeros(0, np.int32), 3).dtype == np.int64
    for bad, match in [([3], "out of range"), ([-1], "out of range"), ([0.5], "integers"),
                       (np.zeros((2, 2), np.int64), "1-D")]:
        with pytest.raises(InputError, match=match):
            check_indices(bad, 3, what="center_indices")
    with pytest.raises(InputError, match="query_indices must be a non-empty 1-D"):
        check_indices([], 3, what="query_indices", allow_empty=False)
    assert check_int(4.0, "k", 1) == 4
    for bad in (0, 1.5, True):
        with pytest.raises(InputError, match="k must be an integer >= 1"):
            check_int(bad, "k", 1)


def test_patch_overrides_and_orientation_arguments_have_one_rule_each():
    from jaxnormals.checks import check_patch_overrides
    from jaxnormals.orientation import check_orientation_args

    check_patch_overrides()
    check_patch_overrides(radius=0.5, neighbours=np.int64(3))
    for kwargs, match in [({"radius": 0.0}, "radius must be a finite number > 0"),
                          ({"radius": float("inf")}, "radius must be a finite number > 0"),
                          ({"neighbours": 2}, "neighbours must be an integer >= 3")]:
        with pytest.raises(InputError, match=match):
            check_patch_overrides(**kwargs)
        # The sampler refuses the same values with the same message.
        from tests.conftest import unit_sphere

        with pytest.raises(InputError, match=match):
            PatchSampler.for_model(_tiny_config(), unit_sphere(50), **kwargs)
    np.testing.assert_array_equal(check_orientation_args(viewpoint=(0, 0, 1)), [0, 0, 1])
    for kwargs in ({"k": 0}, {"k": 2.5}, {"viewpoint": (1, 2)}):
        with pytest.raises(InputError, match="k must be a positive integer|viewpoint must be"):
            check_orientation_args(**kwargs)
    with pytest.raises(InputError, match="viewpoint must be 3 finite numbers"):
        orientation.orient_towards(np.eye(3), np.eye(3), (0, np.nan, 1))


def _tiny_config():
    from jaxnormals.config import Config
    from tests.conftest import tiny_model_config

    return Config(model=tiny_model_config())
