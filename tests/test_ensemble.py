"""ssp_pose.ensemble: averaging an instance's point draws - the medoid's inliers only, the rotation
by its chordal mean (the axis alone for the symmetric categories), the rest by the mean."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from simdata import categories
from ssp_pose.ensemble import INLIER_DEG, average_draws, draw_distances

MUG = categories.get("mug").class_id
BOTTLE = categories.get("bottle").class_id


def _rot(axis: str, deg: float) -> np.ndarray:
    return Rotation.from_euler(axis, deg, degrees=True).as_matrix()


def _draws(Rs, ts=None):
    k = len(Rs)
    ts = np.zeros((k, 3)) if ts is None else np.asarray(ts, dtype=np.float64)
    return {"R": np.stack(Rs), "t": ts, "size": np.ones((k, 3)), "success": np.array([True] * (k - 1) + [False])}


def test_one_draw_is_returned_as_it_is():
    out = _draws([_rot("y", 30)])
    got = average_draws(out, [MUG], 1)
    for key in out:
        np.testing.assert_array_equal(got[key], out[key])


def test_identical_draws_average_to_themselves():
    base = _rot("xyz", [20, -35, 50])
    got = average_draws(_draws([base] * 3, [[0.1, 0.2, 0.5]] * 3), [MUG], 3)
    np.testing.assert_allclose(got["R"][0], base, atol=1e-9)
    np.testing.assert_allclose(got["t"][0], [0.1, 0.2, 0.5], atol=1e-12)


def test_a_non_symmetric_instance_takes_the_mean_of_the_inliers_only():
    # three draws turned -6, 0 and +6 degrees about y, one turned far off (a laptop tipped over): left out
    Rs = [_rot("y", -6), _rot("y", 0), _rot("y", 6), _rot("x", 120)]
    ts = [[0, 0, 1.0], [0, 0, 1.0], [0, 0, 1.0], [0.5, 0, 1.0]]
    got = average_draws(_draws(Rs, ts), [MUG], 4)
    np.testing.assert_allclose(got["R"][0], np.eye(3), atol=1e-9)
    np.testing.assert_allclose(got["t"][0], [0, 0, 1.0], atol=1e-12)  # the outlier's t too is left out
    assert got["success"][0]  # non-float outputs: the medoid's (the draw turned 0 degrees)
    # without the outlier the same three draws still average to the identity: the mean, not the medoid
    got = average_draws(_draws([_rot("y", 0), _rot("y", 2), _rot("y", 7)]), [MUG], 3)
    assert np.degrees(Rotation.from_matrix(got["R"][0]).magnitude()) == pytest.approx(3.0, abs=0.05)


def test_a_symmetric_instance_is_averaged_by_its_axis():
    # turns about y do not count for a bottle, a flipped end does
    tilt = [_rot("x", 4) @ _rot("y", 90), _rot("x", -4) @ _rot("y", -60), _rot("x", 0) @ _rot("y", 10),
            _rot("x", 180)]
    got = average_draws(_draws(tilt), [BOTTLE], 4)
    np.testing.assert_allclose(got["R"][0][:, 1], [0, 1, 0], atol=1e-9)
    R = got["R"][0]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
    assert np.linalg.det(R) == pytest.approx(1.0)
    d = draw_distances(np.stack(tilt), rotational=True)
    assert d[0, 1] == pytest.approx(8.0, abs=1e-6) and d[0, 3] > 170
    assert draw_distances(np.stack(tilt), rotational=False)[0, 2] > 60


def test_instances_are_averaged_apart():
    rows = [_rot("y", 0), _rot("y", 4), _rot("z", 90), _rot("z", 94)]  # instance 0, then instance 1
    got = average_draws(_draws(rows), [MUG, MUG], 2)
    np.testing.assert_allclose(got["R"][0], _rot("y", 2), atol=1e-9)
    np.testing.assert_allclose(got["R"][1], _rot("z", 92), atol=1e-9)
    assert INLIER_DEG >= 4  # the test's pairs are each other's inliers


def test_bad_shapes_name_the_output():
    with pytest.raises(ValueError, match="'t'"):
        average_draws({"R": np.stack([np.eye(3)] * 4), "t": np.zeros((3, 3))}, [MUG, MUG], 2)
    with pytest.raises(ValueError, match="k"):
        average_draws({"R": np.stack([np.eye(3)] * 2)}, [MUG], 0)


def test_a_non_finite_draw_passes_through_and_flags_need_every_kept_draw():
    nan = np.full((3, 3), np.nan)
    got = average_draws(_draws([nan, nan]), [MUG], 2)  # the plain path's NaN pose, not a crash
    assert np.isnan(got["R"][0]).all()
    out = _draws([_rot("y", 0), _rot("y", 2), _rot("y", 4)])  # the last draw's success is False
    assert not average_draws(out, [MUG], 3)["success"][0]
    out["success"][:] = True
    assert average_draws(out, [MUG], 3)["success"][0]


def test_a_non_finite_draw_is_left_out_and_the_medoid_is_the_finite_draws():
    nan = np.full((3, 3), np.nan)
    out = _draws([_rot("y", 0), nan, _rot("y", 4)], ts=np.arange(9.0).reshape(3, 3))
    got = average_draws(out, [MUG], 3)
    np.testing.assert_allclose(got["t"][0], [3.0, 4.0, 5.0])  # draws 0 and 2, never the NaN one
    np.testing.assert_allclose(got["R"][0], _rot("y", 2), atol=1e-9)
    out = _draws([nan, _rot("y", 0), _rot("y", 4)], ts=np.arange(9.0).reshape(3, 3))  # NaN first
    np.testing.assert_allclose(average_draws(out, [MUG], 3)["t"][0], [4.5, 5.5, 6.5])


def test_the_nocs_path_keeps_size_equal_to_scale_times_nocs_size():
    out = _draws([_rot("y", 0), _rot("y", 3), _rot("y", 5)])
    out["scale"] = np.array([1.0, 2.0, 3.0])
    out["nocs_size"] = np.array([[1.0, 1, 1], [2, 2, 2], [3, 3, 3]])
    out["size"] = out["scale"][:, None] * out["nocs_size"]
    got = average_draws(out, [MUG], 3)
    np.testing.assert_allclose(got["size"][0], got["scale"][0] * got["nocs_size"][0])
    assert got["scale"][0] == pytest.approx(2.0)
