"""Tabletop segmentation from depth alone (ssp_pose.detect): table plane, objects, target pixel."""
import gymnasium as gym
import numpy as np
import pytest

import grasp_env
from ssp_pose.detect import fit_table_plane, mask_at_pixel, segment_tabletop

K = np.array([[100.0, 0, 39.5], [0, 100.0, 29.5], [0, 0, 1]])


def _plane_with_boxes():
    """A table seen head-on at 1 m (80 x 60) with a box 10 cm high and, touching it on the image,
    one 15 cm high: two objects that share a border but not a depth."""
    depth = np.full((60, 80), 1.0)
    depth[20:40, 10:30] = 0.90
    depth[20:40, 30:45] = 0.85
    depth[5:8, 60:63] = 0.97  # 9 pixels: below min_pixels, dropped
    depth[50:55, 70:75] = 0.0  # no measurement
    return depth


def test_boxes_on_a_plane_are_two_objects():
    labels = segment_tabletop(_plane_with_boxes(), K, min_pixels=20)
    assert labels.dtype == np.int32 and labels.shape == (60, 80)
    a, b = mask_at_pixel(labels, (20, 30)), mask_at_pixel(labels, (37, 30))
    truth_a = np.zeros((60, 80), bool)
    truth_a[20:40, 10:30] = True
    truth_b = np.zeros((60, 80), bool)
    truth_b[20:40, 30:45] = True
    for m, t in ((a, truth_a), (b, truth_b)):
        iou = (m & t).sum() / (m | t).sum()
        assert iou > 0.9, iou
    assert not (a & b).any()
    assert set(np.unique(labels)) == {0, 1, 2}  # the table and the 9-pixel speck are background
    assert labels[5, 61] == 0 and labels[52, 72] == 0
    # a pixel just beside an object picks it; one far from every object picks nothing
    assert np.array_equal(mask_at_pixel(labels, (8, 30)), a)
    assert not mask_at_pixel(labels, (70, 10)).any()


def test_plane_fit_recovers_a_tilted_plane():
    rng = np.random.default_rng(0)
    n = np.array([0.0, -0.6, -0.8])  # toward the camera at the origin
    pts = rng.uniform(-0.5, 0.5, (3000, 3))
    pts -= (pts @ n + 0.9)[:, None] * n  # onto n.p + 0.9 = 0
    pts[:300] += rng.uniform(0.02, 0.2, (300, 1)) * n  # 10 % outliers above it
    n_fit, d_fit = fit_table_plane(pts, seed=1)
    assert abs(n_fit @ n) > 0.9999 and abs(d_fit - 0.9) < 1e-3


def test_segmentation_matches_the_simulator_masks():
    """On rendered frames (exact depth), the segment under each visible object's interior pixel
    overlaps the simulator's mask of that object (IoU > 0.7; the bottom few millimetres are the
    table's). Sensor-like depth (the env's default) loses pixels and costs IoU, most at this tiny
    image size."""
    e = gym.make(grasp_env.ENV_ID, categories=("can", "mug", "bowl"), num_objects=(2, 3), image_width=160,
                 image_height=120, shadows=False, depth_noise=False)
    try:
        ious = []
        for seed in range(2):
            obs, _ = e.reset(seed=seed)
            labels = segment_tabletop(obs["depth_mm"] / 1000.0, obs["K"])
            target = mask_at_pixel(labels, obs["target_pixel"])
            gt = obs["mask"] == obs["target_id"]
            assert gt[obs["target_pixel"][1], obs["target_pixel"][0]]  # the pixel lies on the target
            ious.append((target & gt).sum() / (target | gt).sum())
        assert min(ious) > 0.7, ious
    finally:
        e.close()


@pytest.mark.parametrize("depth, match", [
    (np.zeros((4, 4, 3)), "depth_m must be an"),
    (np.full((10, 10), np.inf), "inf"),
    (np.zeros((10, 10)), "valid pixels"),
    (np.array([["a"] * 4] * 4), "numeric"),
])
def test_bad_depth(depth, match):
    with pytest.raises(ValueError, match=match):
        segment_tabletop(depth, K)


def test_bad_pixel_and_labels():
    labels = np.zeros((6, 8), np.int32)
    with pytest.raises(ValueError, match="outside"):
        mask_at_pixel(labels, (8, 0))
    with pytest.raises(ValueError, match="pixel_uv"):
        mask_at_pixel(labels, (np.nan, 0))
    with pytest.raises(ValueError, match="labels"):
        mask_at_pixel(labels.astype(float), (1, 1))
    with pytest.raises(ValueError, match="K"):
        segment_tabletop(np.ones((6, 8)), np.eye(4))
