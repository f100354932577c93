"""Depth refinement (grasp_env.refine): fitting the category prior to an instance's visible points
shrinks a perturbed estimate's translation and size errors; it never makes the fit worse than
the estimate; hidden point removal keeps the camera-facing side; bad input is handled."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from grasp_env.refine import refine_pose, visible_points
from simdata import shapes
from simdata.prior import instance_points, load_prior

Y_UP = Rotation.from_euler("x", 90, degrees=True).as_matrix()  # NOCS y -> world z
CAMERA = np.array([0.6, -0.4, 0.55])  # above the table, looking at the origin


def _observed(category, seed, R, t, noise_m=0.001):
    inst = shapes.generate(category, seed, split="test")
    pts = instance_points(inst, 3000, seed=0) * inst.scale_m  # NOCS frame (mugs body-centred), metres
    world = pts @ R.T + t
    vis = visible_points(world, CAMERA)
    rng = np.random.default_rng(seed)
    return inst, world[vis] + rng.normal(0, noise_m, (len(vis), 3))


def _box_half_height(inst):
    return inst.size_m[1] / 2


@pytest.mark.parametrize("category,seed", [("can", 7), ("bottle", 0), ("bowl", 0)])
def test_refine_reduces_translation_and_size_error(category, seed):
    R = Y_UP
    inst = shapes.generate(category, seed, split="test")
    t = np.array([0.0, 0.0, _box_half_height(inst)])  # standing on the table (z = 0)
    _, obs = _observed(category, seed, R, t)
    prior = load_prior()[inst.class_id - 1]
    t_est = t + np.array([0.012, -0.008, 0.015])
    size_est = inst.size_m * np.array([1.3, 0.85, 1.3])
    res = refine_pose(category, R, t_est, size_est, obs, prior, support_z=0.0, viewpoint=CAMERA)
    assert res.accepted and res.cost < res.cost_initial
    err_t0, err_t1 = np.linalg.norm(t_est - t), np.linalg.norm(res.t - t)
    err_s0 = np.abs(size_est / inst.size_m - 1).mean()
    err_s1 = np.abs(res.size / inst.size_m - 1).mean()
    print(f"{category}: translation {100 * err_t0:.2f} -> {100 * err_t1:.2f} cm, size {err_s0:.2f} -> {err_s1:.2f}")
    assert err_t1 < 0.5 * err_t0
    assert err_s1 < 0.6 * err_s0
    # y-symmetric: x and z scales move together
    assert res.size[0] / res.size[2] == pytest.approx(size_est[0] / size_est[2])
    assert np.allclose(res.R.T @ res.R, np.eye(3), atol=1e-9) and np.linalg.det(res.R) > 0


def test_refine_keeps_a_good_estimate_and_rejects_too_few_points():
    inst = shapes.generate("can", 7, split="test")
    t = np.array([0.0, 0.0, _box_half_height(inst)])
    _, obs = _observed("can", 7, Y_UP, t, noise_m=0.0)
    prior = load_prior()[inst.class_id - 1]
    res = refine_pose("can", Y_UP, t, inst.size_m, obs, prior, support_z=0.0, viewpoint=CAMERA)
    assert res.cost <= res.cost_initial
    assert np.linalg.norm(res.t - t) < 0.006
    few = refine_pose("can", Y_UP, t, inst.size_m, obs[:10], prior)
    assert not few.accepted and np.array_equal(few.t, t) and np.array_equal(few.size, inst.size_m)
    nan = refine_pose("can", Y_UP, t, inst.size_m, np.full((100, 3), np.nan), prior)
    assert not nan.accepted


def test_visible_points_keep_the_camera_facing_side():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(2000, 3))
    sphere = 0.05 * d / np.linalg.norm(d, axis=1, keepdims=True)
    vis = visible_points(sphere, CAMERA)
    towards = sphere @ (CAMERA / np.linalg.norm(CAMERA)) / 0.05
    assert 0.3 * len(sphere) < len(vis) < 0.6 * len(sphere)
    assert towards[vis].min() > -0.1  # nothing from the far side
    assert (towards > 0.3).sum() <= len(vis)


def test_refine_unknown_category():
    with pytest.raises(ValueError):
        refine_pose("teapot", np.eye(3), np.zeros(3), np.ones(3) * 0.1, np.zeros((50, 3)), np.zeros((10, 3)))
