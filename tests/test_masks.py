"""Tests for ssp_pose.data.masks: detector-like degradation of perfect instance masks."""
import numpy as np
import pytest
from scipy import ndimage

from ssp_pose.data.masks import MaskPerturbConfig, perturb_mask

H, W = 120, 160


def test_config_from_dict_round_trip_and_bad_pair():
    mcfg = MaskPerturbConfig.from_dict({"dilate_radius_px": [1, 4]})
    assert mcfg.dilate_radius_px == (1, 4) and MaskPerturbConfig.from_dict(mcfg.to_dict()) == mcfg
    with pytest.raises(ValueError, match="dilate_radius_px"):
        MaskPerturbConfig(dilate_radius_px=(5, 2))



def _disc_mask(radius=20, shape=(H, W), centre=(60, 80)):
    v, u = np.mgrid[0 : shape[0], 0 : shape[1]]
    return (v - centre[0]) ** 2 + (u - centre[1]) ** 2 <= radius**2


OFF = dict(lowres_prob=0.0, dilate_prob=0.0, erode_prob=0.0, shift_prob=0.0)


def test_dilation_only_adds_outside_pixels_within_the_radius():
    mask = _disc_mask()
    mask[55:65, 100:115] = True  # a "handle"
    dist_out = ndimage.distance_transform_edt(~mask)
    cfg = MaskPerturbConfig(**{**OFF, "dilate_prob": 1.0}, dilate_radius_px=(3.0, 6.0), boundary_irregularity=0.7)
    sizes = []
    for seed in range(5):
        out = perturb_mask(mask, np.random.default_rng(seed), cfg)
        assert out.dtype == bool
        assert np.all(out[mask])  # only adds
        added = out & ~mask
        assert added.any()
        assert dist_out[added].max() <= 6.0
        ring = (dist_out > 0) & (dist_out <= dist_out[added].max())
        assert added.sum() < ring.sum()  # irregular: part of the ring only
        sizes.append(added.sum())
    assert len(set(sizes)) > 1  # random radius
    # Without irregularity the dilation is a uniform ring of the drawn radius.
    uni = MaskPerturbConfig(**{**OFF, "dilate_prob": 1.0}, dilate_radius_px=(4.0, 4.0), boundary_irregularity=0.0)
    out = perturb_mask(mask, np.random.default_rng(0), uni)
    np.testing.assert_array_equal(out, dist_out <= 4.0)


def test_erosion_only_removes_boundary_pixels():
    mask = _disc_mask()
    dist_in = ndimage.distance_transform_edt(mask)
    cfg = MaskPerturbConfig(**{**OFF, "erode_prob": 1.0}, erode_radius_px=(2.0, 3.0))
    out = perturb_mask(mask, np.random.default_rng(1), cfg)
    removed = mask & ~out
    assert not np.any(out & ~mask)
    assert removed.any() and dist_in[removed].max() <= 3.0


def test_shift_only_translates():
    mask = _disc_mask()
    cfg = MaskPerturbConfig(**{**OFF, "shift_prob": 1.0}, max_shift_px=3)
    shifts = set()
    for seed in range(6):
        out = perturb_mask(mask, np.random.default_rng(seed), cfg)
        found = [
            (dy, dx)
            for dy in range(-3, 4)
            for dx in range(-3, 4)
            if np.array_equal(out, np.roll(np.roll(mask, dy, 0), dx, 1))
        ]
        assert len(found) == 1
        shifts.add(found[0])
    assert len(shifts) > 1


def test_lowres_resampling_changes_only_the_boundary():
    mask = np.zeros((H, W), bool)
    mask[30:90, 40:120] = True
    mask[30:33, 40:43] = False  # a notch finer than a 28 x 28 grid cell over an 80 x 60 box
    cfg = MaskPerturbConfig(**{**OFF, "lowres_prob": 1.0}, lowres_size=28)
    out = perturb_mask(mask, np.random.default_rng(2), cfg)
    diff = out ^ mask
    boundary_dist = np.minimum(ndimage.distance_transform_edt(mask), ndimage.distance_transform_edt(~mask))
    cell = max(80, 60) / 28
    assert diff.any() and boundary_dist[diff].max() <= 2 * cell
    assert (out & mask).sum() / (out | mask).sum() > 0.9


def test_default_perturbation_is_deterministic_and_plausible():
    mask = _disc_mask()
    a = perturb_mask(mask, np.random.default_rng(3))
    b = perturb_mask(mask, np.random.default_rng(3))
    np.testing.assert_array_equal(a, b)
    ious = [
        (m & mask).sum() / (m | mask).sum()
        for m in (perturb_mask(mask, np.random.default_rng(s)) for s in range(20))
    ]
    assert 0.5 < min(ious) and np.mean(ious) < 0.99
    assert not perturb_mask(np.zeros((H, W), bool), np.random.default_rng(0)).any()


def test_bad_mask_input_raises():
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="mask"):
        perturb_mask(np.zeros((4, 4, 2), bool), rng)
    with pytest.raises(ValueError, match="mask"):
        perturb_mask(np.full((4, 4), 0.5), rng)
    with pytest.raises(ValueError, match="rng"):
        perturb_mask(np.zeros((4, 4), bool), 0)
    with pytest.raises(ValueError, match="erode_prob"):
        MaskPerturbConfig(erode_prob=-0.1)
